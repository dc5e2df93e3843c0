"""The policy server on loopback: openpi's wire format (and openpi_client itself) against a
tiny debug checkpoint, and the server's survival of malformed msgpack, refused dtypes, wrong
shapes, oversized messages, clients leaving mid-request and a flood of clients, with a fake
policy where the model does not matter."""

from __future__ import annotations

import dataclasses
import http.client
import re
import threading
import time

import jax
import jax.numpy as jnp
import msgpack
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from psi0_jax.configs.registry import get_train_config
from psi0_jax.pipeline import wire
from psi0_jax.pipeline.serve import (
    HEALTH_PATH,
    PolicyServer,
    Psi0Policy,
    RequestError,
    ServeConfig,
    rtc_weights_for_prefix,
)
from psi0_jax.system1.inference import load_action_expert
from psi0_jax.system1.trainer import train

DIM = 36


# ------------------------------------------------------------------ wire format


def test_wire_round_trip_and_openpi_encoding():
    message = {"state": np.arange(6, dtype=np.float32).reshape(2, 3), "flag": np.bool_(True),
               "count": np.int64(7), "ids": np.array([1, 2], np.uint8), "prompt": "pick",
               "nested": {"x": np.float16(0.5)}}
    decoded = wire.unpackb(wire.packb(message))
    np.testing.assert_array_equal(decoded["state"], message["state"])
    assert decoded["state"].dtype == np.float32 and decoded["state"].flags.writeable
    assert decoded["flag"] is np.bool_(True) or decoded["flag"] == np.bool_(True)
    assert decoded["count"] == 7 and decoded["count"].dtype == np.int64
    assert decoded["prompt"] == "pick" and decoded["nested"]["x"] == np.float16(0.5)
    raw = msgpack.unpackb(wire.packb({"a": np.zeros(2, np.float32)}), raw=False)
    assert raw["a"] == {b"__ndarray__": True, b"data": bytes(8), b"dtype": "<f4",
                        b"shape": [2]}


def test_wire_interoperates_with_openpi_client():
    from openpi_client import msgpack_numpy
    array = np.random.default_rng(0).normal(size=(4, DIM)).astype(np.float32)
    theirs = msgpack_numpy.unpackb(wire.packb({"actions": array, "n": np.int32(3)}))
    np.testing.assert_array_equal(theirs["actions"], array)
    ours = wire.unpackb(msgpack_numpy.packb({"state": array[0], "n": np.float64(2.5)}))
    np.testing.assert_array_equal(ours["state"], array[0])
    assert ours["n"] == 2.5


def _array_map(dtype: str, shape, data: bytes):
    return msgpack.packb({"x": {b"__ndarray__": True, b"data": data, b"dtype": dtype,
                                b"shape": shape}}, use_bin_type=True)


@pytest.mark.parametrize("dtype", ["|O", "<c8", "|V8", "<U4", "<M8[s]", "i4,f8"])
def test_wire_refuses_dtype_kinds_other_than_b_i_u_f(dtype):
    with pytest.raises(wire.WireError, match="refused|unknown dtype|short numpy dtype"):
        wire.unpackb(_array_map(dtype, [1], bytes(16)))


@pytest.mark.parametrize("shape, size, match", [
    ([3], 8, "needs 12 bytes, the message has 8"),
    ([2, 2], 20, "needs 16 bytes"),
    ([1 << 40], 4, "needs"),  # a huge shape is refused before anything is allocated
    ([-1], 4, "non-negative"),
    ("3", 12, "list of at most"),
    ([1] * 9, 4, "list of at most"),
])
def test_wire_checks_the_byte_count_and_shape(shape, size, match):
    with pytest.raises(wire.WireError, match=match):
        wire.unpackb(_array_map("<f4", shape, bytes(size)))


@pytest.mark.parametrize("data", [b"\xc1", b"\x92\x01", b"", b"\x81\xa1x\xd9\xff",
                                  msgpack.packb([1]) + b"extra"])
def test_wire_turns_malformed_msgpack_into_wire_errors(data):
    with pytest.raises(wire.WireError, match="malformed msgpack"):
        wire.unpackb(data)


def test_wire_refuses_oversized_and_text_messages():
    with pytest.raises(wire.WireError, match="exceeds the limit"):
        wire.unpackb(bytes(100), max_bytes=10)
    with pytest.raises(wire.WireError, match="binary frame"):
        wire.unpackb("text")


# ------------------------------------------------------------------ a fake policy's server


class SlowEchoPolicy:
    """Answers {"actions": state repeated} after `delay_s`, as a model would take time."""

    metadata = {"server": "fake", "chunk_len": 4}

    def __init__(self, delay_s: float = 0.01):
        self.delay_s = delay_s

    def infer(self, obs):
        if not isinstance(obs, dict) or not isinstance(obs.get("state"), np.ndarray):
            raise RequestError("observation needs a 'state' array")
        time.sleep(self.delay_s)
        return {"actions": np.repeat(obs["state"][None].astype(np.float32), 4, axis=0)}


@pytest.fixture()
def fake_server():
    server = PolicyServer(SlowEchoPolicy(), ServeConfig(port=0, max_connections=8,
                                                        max_message_bytes=4096,
                                                        warmup=False)).start()
    yield server
    server.stop()


def _url(server):
    return f"ws://127.0.0.1:{server.port}"


def _ask(ws, state):
    ws.send(wire.packb({"state": state}))
    reply = ws.recv(timeout=30)
    assert isinstance(reply, bytes), reply
    return wire.unpackb(reply)


def _expect_error_and_1011(ws):
    text = ws.recv(timeout=30)
    assert isinstance(text, str)
    with pytest.raises(ConnectionClosed) as closed:
        ws.recv(timeout=30)
    assert closed.value.rcvd.code == 1011
    return text


def test_metadata_first_then_answers(fake_server):
    with connect(_url(fake_server), compression=None) as ws:
        assert wire.unpackb(ws.recv(timeout=10)) == SlowEchoPolicy.metadata
        for value in (1.0, 2.0):
            reply = _ask(ws, np.full(3, value, np.float32))
            np.testing.assert_array_equal(reply["actions"], np.full((4, 3), value))


def test_health_endpoint(fake_server):
    conn = http.client.HTTPConnection("127.0.0.1", fake_server.port, timeout=10)
    conn.request("GET", HEALTH_PATH)
    response = conn.getresponse()
    assert response.status == 200 and response.read() == b"ok\n"


@pytest.mark.parametrize("payload", [
    b"\xc1\x00garbage",  # malformed msgpack
    _array_map("|O", [1], bytes(8)),  # object dtype
    _array_map("<f4", [4], bytes(3)),  # byte count off
    msgpack.packb({"nostate": 1}),  # the policy's own refusal
    "a text frame",
])
def test_bad_requests_get_an_error_frame_and_1011_and_the_server_goes_on(fake_server, payload):
    with connect(_url(fake_server), compression=None) as ws:
        ws.recv(timeout=10)
        ws.send(payload)
        assert "bad request" in _expect_error_and_1011(ws)
    with connect(_url(fake_server), compression=None) as ws:
        ws.recv(timeout=10)
        np.testing.assert_array_equal(_ask(ws, np.ones(2, np.float32))["actions"],
                                      np.ones((4, 2)))


def test_oversized_message_is_dropped(fake_server):
    with connect(_url(fake_server), compression=None, max_size=None) as ws:
        ws.recv(timeout=10)
        ws.send(wire.packb({"state": np.zeros(5000, np.float32)}))  # 20 kB > 4096
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=30)
        assert closed.value.rcvd is None or closed.value.rcvd.code == 1009
    with connect(_url(fake_server), compression=None) as ws:
        ws.recv(timeout=10)
        assert _ask(ws, np.ones(2, np.float32))["actions"].shape == (4, 2)


def test_client_leaving_mid_request_is_forgotten(fake_server):
    fake_server.policy.delay_s = 0.3
    with connect(_url(fake_server), compression=None) as ws:
        ws.recv(timeout=10)
        ws.send(wire.packb({"state": np.ones(2, np.float32)}))
        ws.close()  # before the answer
    fake_server.policy.delay_s = 0.01
    with connect(_url(fake_server), compression=None) as ws:
        ws.recv(timeout=10)
        assert _ask(ws, np.ones(2, np.float32))["actions"].shape == (4, 2)
    deadline = time.time() + 10
    while fake_server._active and time.time() < deadline:
        time.sleep(0.05)
    assert fake_server._active == 0


def test_a_flood_of_clients_does_not_starve_a_well_behaved_one(fake_server):
    """100 clients connect and flood (valid requests, garbage, huge frames) while one client
    that connected first keeps asking: it keeps getting its answers, every flooder gets an
    answer, an error or is refused, and the connection cap holds."""
    with connect(_url(fake_server), compression=None) as good:
        _flood_while_asking(fake_server, good)


def _flood_while_asking(fake_server, good):
    good.recv(timeout=10)
    outcomes: dict[str, int] = {"answered": 0, "error": 0, "refused": 0, "dropped": 0}
    lock = threading.Lock()
    peak = [0]

    def flooder(i):
        try:
            with connect(_url(fake_server), compression=None, max_size=None,
                         open_timeout=30) as ws:
                ws.recv(timeout=30)
                with lock:
                    peak[0] = max(peak[0], fake_server._active)
                kind = i % 3
                for _ in range(5):
                    if kind == 0:
                        ws.send(wire.packb({"state": np.ones(2, np.float32)}))
                    elif kind == 1:
                        ws.send(b"\xc1garbage")
                    else:
                        ws.send(bytes(10_000))
                    reply = ws.recv(timeout=60)
                    if isinstance(reply, str):
                        outcome = "error"
                        break
                    outcome = "answered"
        except ConnectionClosed:
            outcome = "dropped"
        except Exception:  # the handshake refused (503) or timed out under the cap
            outcome = "refused"
        with lock:
            outcomes[outcome] += 1

    threads = [threading.Thread(target=flooder, args=(i,)) for i in range(100)]
    for thread in threads:
        thread.start()
    latencies = []
    for value in range(10):
        start = time.perf_counter()
        reply = _ask(good, np.full(2, float(value), np.float32))
        latencies.append(time.perf_counter() - start)
        np.testing.assert_array_equal(reply["actions"], np.full((4, 2), float(value)))
    for thread in threads:
        thread.join(timeout=120)
    assert sum(outcomes.values()) == 100, outcomes
    assert outcomes["refused"] > 0 and outcomes["error"] + outcomes["dropped"] > 0, outcomes
    assert peak[0] <= fake_server.config.max_connections
    # Fair queueing: each answer waits for at most one request per connection.
    assert max(latencies) < 10.0


# ------------------------------------------------------------------ the real policy


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    """posttrain_debug (g1_36, chunk 16) trained from scratch for two steps."""
    tmp = tmp_path_factory.mktemp("serve")
    base = get_train_config("posttrain_debug")
    config = dataclasses.replace(
        base, run_dir=str(tmp / "system1"), init_from="", num_steps=2, log_every=2,
        checkpoint_every=2, tensorboard=False,
        optim=dataclasses.replace(base.optim, warmup_steps=0),
        data=dataclasses.replace(base.data, path=str(tmp / "data")))
    return train(config).run_dir


@pytest.fixture(scope="module")
def policy_server(tiny_checkpoint):
    policy = Psi0Policy(load_action_expert(tiny_checkpoint), num_sample_steps=3)
    policy.warmup()
    server = PolicyServer(policy, ServeConfig(port=0, warmup=False)).start()
    yield server
    server.stop()


def _obs(**extra):
    return {"state": np.linspace(-0.5, 0.5, DIM).astype(np.float32), "prompt": "reach", **extra}


@pytest.mark.slow  # trains and compiles a tiny checkpoint once per module
def test_real_policy_round_trip_and_rtc_fields(policy_server):
    chunk_len = policy_server.policy.system1.chunk_len
    with connect(_url(policy_server), compression=None) as ws:
        metadata = wire.unpackb(ws.recv(timeout=10))
        assert metadata["action_layout"] == "g1_36" and metadata["chunk_len"] == chunk_len
        ws.send(wire.packb(_obs()))
        reply = wire.unpackb(ws.recv(timeout=60))
        actions = reply["actions"]
        assert actions.shape == (chunk_len, DIM) and actions.dtype == np.float32
        assert np.isfinite(actions).all() and reply["server_timing"]["infer_ms"] > 0
        # RTC: the executed rows come back as given (Jacobian-free inpainting pins them).
        prefix = actions[4:]
        ws.send(wire.packb(_obs(prefix_actions=prefix, delay=np.int64(3))))
        inpainted = wire.unpackb(ws.recv(timeout=60))["actions"]
        np.testing.assert_allclose(inpainted[:3], prefix[:3], rtol=1e-4, atol=1e-4)


@pytest.mark.slow  # trains and compiles a tiny checkpoint once per module
@pytest.mark.parametrize("obs, match", [
    (_obs(state=np.zeros(35, np.float32)), r"'state'.*shape \[35\].*expected .*\[36\]"),
    (_obs(state=np.full(DIM, np.nan, np.float32)), "non-finite"),
    ({"state": np.zeros(DIM, np.float32)}, "prompt"),
    (_obs(prefix_actions=np.zeros((3, 30), np.float32)), "prefix_actions"),
    (_obs(prefix_actions=np.zeros((3, DIM), np.float32), delay=5), r"delay.*\[0, P=3\]"),
    (_obs(delay=2), "without 'prefix_actions'"),
])
def test_real_policy_names_what_is_wrong(policy_server, obs, match):
    with connect(_url(policy_server), compression=None) as ws:
        ws.recv(timeout=10)
        ws.send(wire.packb(obs))
        text = _expect_error_and_1011(ws)
        assert re.search(match, text), text


@pytest.mark.slow  # trains and compiles a tiny checkpoint once per module
def test_openpi_client_drives_the_server(policy_server):
    from openpi_client import websocket_client_policy as client_module
    client = client_module.WebsocketClientPolicy(host="127.0.0.1", port=policy_server.port)
    assert client.get_server_metadata()["action_dim"] == DIM
    reply = client.infer(_obs())
    assert reply["actions"].shape == (policy_server.policy.system1.chunk_len, DIM)
    with pytest.raises(RuntimeError, match="Error in inference server"):
        client.infer({"state": np.zeros(3, np.float32), "prompt": "x"})


def test_rtc_weights_for_a_prefix():
    np.testing.assert_array_equal(rtc_weights_for_prefix(8, 4, 2)[:2], [1, 1])
    weights = rtc_weights_for_prefix(8, 4, 2)
    assert 0 < weights[3] < weights[2] < 1 and not weights[4:].any()


# ------------------------------------------------------------------ the rtc_trained executor


def _untrained_policy(training_rtc: bool, **kwargs):
    """A Psi0Policy over freshly drawn weights of the debug expert (g1_36, chunk 8), with
    identity normalisation, built without training: what matters here is which sampler the
    server calls, not what the weights learned."""
    from psi0_jax.data.layouts import get_layout
    from psi0_jax.data.normalize import NormStats
    from psi0_jax.system1.action_expert import ActionExpert
    from psi0_jax.system1.inference import LoadedExpert
    from psi0_jax.system2.text_features import make_feature_source

    base = get_train_config("finetune_debug")
    config = dataclasses.replace(
        base, data=dataclasses.replace(base.data, chunk_len=8),
        flow=dataclasses.replace(base.flow, training_rtc=training_rtc, rtc_max_delay=4))
    expert = ActionExpert(config.model, config.flow)
    shapes = jax.eval_shape(lambda key: expert.init(key, 8, config.data.model_context_tokens),
                            jax.random.key(0))
    rng = np.random.default_rng(0)
    params = jax.tree.map(lambda leaf: jnp.asarray(
        0.1 * rng.standard_normal(leaf.shape).astype(np.float32)), shapes)
    stats = NormStats(mean=np.zeros(DIM), std=np.ones(DIM), q01=-np.ones(DIM),
                      q99=np.ones(DIM), layout="g1_36")
    features = make_feature_source(config.data.feature_source, config.data.num_context_tokens,
                                   config.model.context_dim)
    loaded = LoadedExpert(expert=expert, params=params, config=config, state_stats=stats,
                          action_stats=stats, layout=get_layout("g1_36"), features=features,
                          step=0)
    return Psi0Policy(loaded, num_sample_steps=2, **kwargs)


def test_rtc_trained_samples_with_the_clean_executed_prefix():
    """A checkpoint trained with training-time RTC is served by "rtc_trained" by default: the
    `delay` executed rows go to `sample(prefix, prefix_len=delay)` and come back as given,
    the prefix rows beyond them are not read, and a delay of the whole chunk is refused."""
    policy = _untrained_policy(training_rtc=True)
    assert policy.rtc_executor == "rtc_trained"
    assert policy.metadata["rtc"]["sampler"] == "trained"
    assert policy.metadata["rtc"]["trained_max_delay"] == 4
    s1 = policy.system1
    prefix = np.random.default_rng(1).normal(size=(5, DIM)).astype(np.float32)
    actions = policy.infer(_obs(prefix_actions=prefix, delay=np.int64(3)))["actions"]
    np.testing.assert_array_equal(actions[:3], prefix[:3])
    # The same chunk as the expert's own prefix sampler with request 0's key.
    observation = s1.observe(["reach"], _obs()["state"][None])
    padded = np.zeros((1, 8, s1.expert.model_config.action_dim), np.float32)
    padded[0, :5, :DIM] = prefix
    expected = s1.expert.sample(s1.params, observation, jax.random.fold_in(jax.random.key(0), 0),
                                8, 2, prefix=jnp.asarray(padded), prefix_len=jnp.array([3]))
    np.testing.assert_allclose(actions, np.asarray(expected)[0, :, :DIM], rtol=1e-5, atol=1e-5)
    # Rows 3 and 4 of the prefix are not the executed ones: changing them changes nothing.
    policy._count = 0
    other = prefix.copy()
    other[3:] += 1.0
    again = policy.infer(_obs(prefix_actions=other, delay=3))["actions"]
    np.testing.assert_array_equal(again, actions)
    with pytest.raises(RequestError, match="below chunk_len=8"):
        policy.infer(_obs(prefix_actions=np.zeros((8, DIM), np.float32), delay=8))


def test_rtc_trained_server_refuses_rtc_fields_for_a_checkpoint_trained_without_it():
    """Asked for "rtc_trained", a server over a checkpoint without training-time RTC still
    answers plain requests, and answers RTC fields with an error frame and close 1011."""
    policy = _untrained_policy(training_rtc=False, rtc_executor="rtc_trained")
    server = PolicyServer(policy, ServeConfig(port=0, warmup=False)).start()
    try:
        with connect(_url(server), compression=None) as ws:
            assert wire.unpackb(ws.recv(timeout=10))["rtc"]["executor"] == "rtc_trained"
            ws.send(wire.packb(_obs(prefix_actions=np.zeros((4, DIM), np.float32), delay=2)))
            text = _expect_error_and_1011(ws)
            assert "training_rtc" in text and "rtc_trained" in text, text
        with connect(_url(server), compression=None) as ws:
            ws.recv(timeout=10)
            ws.send(wire.packb(_obs()))
            reply = wire.unpackb(ws.recv(timeout=60))
            assert reply["actions"].shape == (8, DIM)
    finally:
        server.stop()


def test_rtc_executor_choice():
    from psi0_jax.configs.base import ConfigError
    from psi0_jax.pipeline.serve import resolve_rtc_executor

    assert resolve_rtc_executor("auto", True, None) == ("rtc_trained", None)
    assert resolve_rtc_executor("auto", False, None) == ("rtc", None)
    assert resolve_rtc_executor("auto", True, 3.0) == ("rtc_guided", 3.0)
    assert resolve_rtc_executor("rtc_guided", False, None) == ("rtc_guided", 5.0)
    assert resolve_rtc_executor("rtc", True, None) == ("rtc", None)
    with pytest.raises(ConfigError, match="max_guidance_weight"):
        resolve_rtc_executor("rtc_trained", True, 5.0)
    with pytest.raises(ConfigError, match="rtc_executor.*did you mean 'rtc_trained'"):
        resolve_rtc_executor("rtc_traned", True, None)
