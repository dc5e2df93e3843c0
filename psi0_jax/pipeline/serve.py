"""Serve System-2 + System-1 to a robot over a websocket, in openpi's wire format.

    python -m psi0_jax.pipeline.serve --checkpoint runs/finetune_g1 --port 8000
    make serve CKPT=runs/finetune_g1

Protocol (openpi's `WebsocketPolicyServer`, so `openpi_client.WebsocketClientPolicy` works):
the server sends its metadata as the first binary frame; then every binary frame from the
client is one observation and gets one reply, both msgpack maps with numpy arrays encoded as
`wire.py` describes. An error is answered by a text frame (the message) and close code 1011.

Observation (batch 1; chunk axis first in every array):
- "state": [D] or [1, D] float, the raw proprioception in the checkpoint's layout (g1_36);
- "prompt" (openpi's key) or "instruction": the task text, for System-2;
- "scene_state": [S] float, only for a checkpoint trained with the scene token;
- optional real-time chunking, which plain openpi clients leave out:
  "prefix_actions" [P, D] float: the rows of the previous chunk still to be played from the
  moment of this request on (physical units), and "delay" int: how many of them the robot
  executes before this answer can arrive (measured, in control steps). How the chunk follows
  them is the server's RTC executor (`--rtc`, named as `pipeline.executors` names them):
  "rtc" inpaints towards the prefix with RTC's weights (1 on the first `delay` rows, decaying
  over the rest of the prefix) without the Jacobian, "rtc_guided" (or `--guidance`) does so
  with the exact guided sampler, and "rtc_trained" gives the first `delay` rows to a
  checkpoint trained with `flow.training_rtc` clean at flow time 1 and samples the rest
  conditioned on them (no guidance; the other prefix rows are not used, training showed the
  model none). "auto", the default, is "rtc_guided" with `--guidance`, else "rtc_trained" for
  a checkpoint trained with training-time RTC and "rtc" for one without. A server whose
  executor is "rtc_trained" answers RTC fields for a checkpoint trained without it with an
  error frame (plain requests are still served).
Reply: {"actions": [H, D] float32 physical, "server_timing": {"infer_ms": float}}.

Robustness: messages over `max_message_bytes` are dropped by the websocket layer (close 1009),
connections beyond `max_connections` are refused (HTTP 503 at the handshake, or close 1013),
undecodable or invalid observations get an error frame and close 1011, a client that goes away
mid-request is forgotten; inference runs one request at a time in a worker thread, in arrival
order, so the event loop keeps accepting, refusing and answering health checks meanwhile.
GET /healthz answers 200 "ok".
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import http
import logging
import threading
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from psi0_jax.configs.base import check, check_choice
from psi0_jax.data.normalize import normalize
from psi0_jax.pipeline import wire
from psi0_jax.pipeline.executors import rtc_prefix_weights
from psi0_jax.runs.checkpoints import CheckpointError
from psi0_jax.runs.cli import run_main
from psi0_jax.system1.flow import DEFAULT_MAX_GUIDANCE_WEIGHT
from psi0_jax.system1.inference import LoadedExpert, load_action_expert

logger = logging.getLogger("psi0_jax.serve")

HEALTH_PATH = "/healthz"
CLOSE_INTERNAL_ERROR = 1011  # RFC 6455: the server met a condition that kept it from answering
CLOSE_TRY_AGAIN_LATER = 1013
# How RTC requests are sampled (module doc); the executors of the same names in
# `pipeline.executors` do it in the closed loop.
RTC_EXECUTORS = ("auto", "rtc", "rtc_guided", "rtc_trained")
# The metadata's name for each executor's sampler.
RTC_SAMPLERS = {"rtc": "inpaint", "rtc_guided": "guided", "rtc_trained": "trained"}


@dataclasses.dataclass(frozen=True)
class ServeConfig:
    """How the policy server listens and what it accepts."""

    host: str = "127.0.0.1"  # loopback by default; 0.0.0.0 to accept a robot on the network
    port: int = 8000  # 0 picks a free port (tests)
    max_connections: int = 8  # connections served at once; more are refused (503 / 1013)
    max_message_bytes: int = 1 << 20  # larger frames close the connection (1009)
    num_sample_steps: int | None = None  # Euler steps; None: the checkpoint's
    # RTC requests: None inpaints without the Jacobian, a float uses the exact guided sampler
    # with that cap on the guidance weight (the paper's beta)
    max_guidance_weight: float | None = None
    # "auto", "rtc", "rtc_guided" or "rtc_trained": the sampler of RTC requests (module doc)
    rtc_executor: str = "auto"
    seed: int = 0  # sampling noise of request n is fold_in(key(seed), n)
    warmup: bool = True  # compile both samplers before listening, so no request pays for it


def resolve_rtc_executor(requested: str, training_rtc: bool,
                         max_guidance_weight: float | None) -> tuple[str, float | None]:
    """The RTC executor a server runs and its guidance cap, for `ServeConfig.rtc_executor`
    `requested`, a checkpoint trained with (`training_rtc`) or without training-time RTC, and
    the configured `max_guidance_weight` (only the guided sampler takes one)."""
    check_choice(requested, RTC_EXECUTORS, "rtc_executor")
    if requested == "auto":
        if max_guidance_weight is not None:
            return "rtc_guided", max_guidance_weight
        return ("rtc_trained" if training_rtc else "rtc"), None
    if requested == "rtc_guided":
        return requested, (DEFAULT_MAX_GUIDANCE_WEIGHT if max_guidance_weight is None
                           else max_guidance_weight)
    check(max_guidance_weight is None, "max_guidance_weight",
          f"{max_guidance_weight} caps the guided sampler's weight, but rtc_executor is "
          f"{requested!r}; use rtc_executor='rtc_guided' (or 'auto') or drop it")
    return requested, None


class RequestError(ValueError):
    """An observation the policy cannot act on (missing field, wrong shape or value)."""


def rtc_weights_for_prefix(chunk_len: int, prefix_len: int, delay: int
                           ) -> np.ndarray:
    """Per-row weights [H] for a prefix of `prefix_len` rows of which the first `delay` are
    executed during inference: 1 on those, RTC's exponential decay c (e^c - 1) / (e - 1), c =
    (P - i) / (P - d + 1), over the rest of the prefix, 0 beyond it
    (`executors.rtc_prefix_weights` with s = H - P)."""
    return rtc_prefix_weights(chunk_len, chunk_len - prefix_len, delay)


class Psi0Policy:
    """A loaded System-1 checkpoint (with its System-2 feature source) as a batch-1 policy."""

    def __init__(self, system1: LoadedExpert, num_sample_steps: int | None = None,
                 max_guidance_weight: float | None = None, seed: int = 0,
                 rtc_executor: str = "auto"):
        self.system1 = system1
        self.num_steps = int(system1.config.flow.num_sample_steps if num_sample_steps is None
                             else num_sample_steps)
        self.trained_for_prefix = bool(system1.config.flow.training_rtc)
        self.rtc_executor, max_guidance_weight = resolve_rtc_executor(
            rtc_executor, self.trained_for_prefix, max_guidance_weight)
        self.max_guidance_weight = max_guidance_weight
        if self.rtc_executor == "rtc_trained" and not self.trained_for_prefix:
            logger.warning("rtc_executor 'rtc_trained' with a checkpoint trained without "
                           "flow.training_rtc: requests with RTC fields will be refused")
        self._key = jax.random.key(seed)
        self._count = 0
        expert, chunk_len = system1.expert, system1.chunk_len

        @jax.jit
        def plain(params, observation, key):
            return expert.sample(params, observation, key, chunk_len, self.num_steps)

        @jax.jit
        def with_prefix(params, observation, key, prefix, weights):
            return expert.sample(params, observation, key, chunk_len, self.num_steps,
                                 prefix=prefix, prefix_weights=weights,
                                 max_guidance_weight=max_guidance_weight)

        @jax.jit
        def with_clean_prefix(params, observation, key, prefix, prefix_len):
            return expert.sample(params, observation, key, chunk_len, self.num_steps,
                                 prefix=prefix, prefix_len=prefix_len)

        self._plain, self._with_prefix = plain, with_prefix
        self._with_clean_prefix = with_clean_prefix

    @property
    def layout_dim(self) -> int:
        return self.system1.layout.dim

    @property
    def metadata(self) -> dict[str, Any]:
        s1 = self.system1
        return {
            "server": "psi0_jax", "action_layout": s1.layout.name, "action_dim": s1.layout.dim,
            "state_dim": s1.layout.dim, "chunk_len": s1.chunk_len, "step": s1.step,
            "num_sample_steps": self.num_steps,
            "scene_dim": 0 if s1.scene is None else int(s1.scene.scene_dim),
            "rtc": {"fields": ["prefix_actions", "delay"], "executor": self.rtc_executor,
                    "sampler": RTC_SAMPLERS[self.rtc_executor],
                    "max_guidance_weight": self.max_guidance_weight,
                    # the delays training-time RTC showed the model (None: not trained with it)
                    "trained_max_delay": (int(s1.config.flow.rtc_max_delay)
                                          if self.trained_for_prefix else None)},
        }

    def warmup(self) -> None:
        dim, h = self.layout_dim, self.system1.chunk_len
        obs = {"state": np.zeros((dim,), np.float32), "prompt": "warm up"}
        if self.system1.scene is not None:
            obs["scene_state"] = np.zeros((self.system1.scene.scene_dim,), np.float32)
        self.infer(obs)
        if self.rtc_executor != "rtc_trained" or self.trained_for_prefix:
            self.infer({**obs, "prefix_actions": np.zeros((h // 2, dim), np.float32),
                        "delay": 1})
        self._count = 0

    def _vector(self, obs: dict, name: str, dim: int) -> np.ndarray:
        value = obs.get(name)
        if not isinstance(value, np.ndarray):
            raise RequestError(f"observation[{name!r}] must be a numpy array of shape [{dim}], "
                               f"got {type(value).__name__}")
        if value.shape not in ((dim,), (1, dim)) or value.dtype.kind not in "iuf":
            raise RequestError(f"observation[{name!r}] has shape {list(value.shape)} and dtype "
                               f"{value.dtype}, expected a number array of shape [{dim}]")
        value = value.reshape(1, dim).astype(np.float32)
        if not np.isfinite(value).all():
            raise RequestError(f"observation[{name!r}] has non-finite values")
        return value

    def _prefix(self, obs: dict) -> tuple[np.ndarray, np.ndarray] | None:
        """None, or the normalised prefix [1, H, A] with, for "rtc_trained", its clean length
        [1] (int32), else the inpainting weights [H]."""
        if "prefix_actions" not in obs:
            if "delay" in obs:
                raise RequestError("observation has 'delay' without 'prefix_actions'")
            return None
        if self.rtc_executor == "rtc_trained" and not self.trained_for_prefix:
            raise RequestError(
                "this server's rtc_executor is 'rtc_trained', which hands the executed rows "
                "clean to a checkpoint trained with flow.training_rtc, but this checkpoint was "
                "trained without it; send no 'prefix_actions'/'delay', or serve it with "
                "--rtc rtc or rtc_guided")
        h, dim = self.system1.chunk_len, self.layout_dim
        prefix = obs["prefix_actions"]
        if (not isinstance(prefix, np.ndarray) or prefix.ndim != 2 or prefix.shape[1] != dim
                or not 1 <= prefix.shape[0] <= h or prefix.dtype.kind not in "iuf"):
            raise RequestError(
                f"observation['prefix_actions'] must be a number array of shape [P, {dim}] "
                f"with 1 <= P <= chunk_len={h}, got "
                f"{list(getattr(prefix, 'shape', ())) or type(prefix).__name__}")
        delay = obs.get("delay", 0)
        if isinstance(delay, np.ndarray) and delay.shape == ():
            delay = delay.item()
        if isinstance(delay, (bool, np.bool_)) or not isinstance(delay, (int, np.integer)):
            raise RequestError(f"observation['delay'] must be an int, got {delay!r:.40}")
        if not 0 <= int(delay) <= prefix.shape[0]:
            raise RequestError(f"observation['delay']={delay} must lie in [0, P="
                               f"{prefix.shape[0]}] (the executed rows come from the prefix)")
        if self.rtc_executor == "rtc_trained" and int(delay) >= h:
            raise RequestError(f"observation['delay']={delay} must be below chunk_len={h} "
                               "with rtc_executor 'rtc_trained' (a chunk keeps a row to sample)")
        prefix = prefix.astype(np.float32)
        if not np.isfinite(prefix).all():
            raise RequestError("observation['prefix_actions'] has non-finite values")
        s1 = self.system1
        normalised = np.zeros((1, h, s1.expert.model_config.action_dim), np.float32)
        normalised[0, :prefix.shape[0], :dim] = normalize(prefix, s1.action_stats,
                                                          s1.config.data.normalization)
        if self.rtc_executor == "rtc_trained":
            return normalised, np.full((1,), int(delay), np.int32)
        return normalised, rtc_weights_for_prefix(h, prefix.shape[0], int(delay))

    def infer(self, obs: Any) -> dict[str, Any]:
        if not isinstance(obs, dict):
            raise RequestError(f"an observation is a map, got {type(obs).__name__}")
        prompt = obs.get("prompt", obs.get("instruction"))
        if not isinstance(prompt, str):
            raise RequestError("observation needs a 'prompt' (or 'instruction') string, got "
                               f"{type(prompt).__name__}")
        state = self._vector(obs, "state", self.layout_dim)
        scene = None
        if self.system1.scene is not None:
            scene = self._vector(obs, "scene_state", int(self.system1.scene.scene_dim))
        prefix = self._prefix(obs)
        start = time.perf_counter()
        observation = self.system1.observe([prompt], state, scene)
        key = jax.random.fold_in(self._key, self._count)
        self._count += 1
        if prefix is None:
            chunk = self._plain(self.system1.params, observation, key)
        elif self.rtc_executor == "rtc_trained":
            chunk = self._with_clean_prefix(self.system1.params, observation, key,
                                            jnp.asarray(prefix[0]), jnp.asarray(prefix[1]))
        else:
            chunk = self._with_prefix(self.system1.params, observation, key,
                                      jnp.asarray(prefix[0]), jnp.asarray(prefix[1]))
        actions = np.asarray(self.system1.to_physical(chunk)[0], np.float32)
        return {"actions": actions,
                "server_timing": {"infer_ms": (time.perf_counter() - start) * 1e3}}


class PolicyServer:
    """The websocket server around a policy (module doc). `serve_forever` blocks; `start` runs
    it on a background thread (tests, notebooks) and returns once it listens."""

    def __init__(self, policy: Any, config: ServeConfig = ServeConfig()):
        self.policy, self.config = policy, config
        self._active = 0
        self._infer_lock: asyncio.Lock | None = None
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self.port: int | None = None
        self.requests_served = 0

    # ------------------------------------------------------------------ websocket handlers
    def _process_request(self, connection, request):
        if request.path == HEALTH_PATH:
            return connection.respond(http.HTTPStatus.OK, "ok\n")
        if self._active >= self.config.max_connections:
            return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE,
                                      "too many connections\n")
        return None

    async def _handler(self, websocket) -> None:
        from websockets.exceptions import ConnectionClosed

        if self._active >= self.config.max_connections:
            await websocket.close(CLOSE_TRY_AGAIN_LATER, "too many connections")
            return
        self._active += 1
        try:
            await websocket.send(wire.packb(self.policy.metadata))
            async for message in websocket:
                try:
                    if isinstance(message, str):
                        raise wire.WireError("observations are binary msgpack frames, got text")
                    obs = wire.unpackb(message, self.config.max_message_bytes)
                    async with self._infer_lock:
                        reply = await asyncio.to_thread(self.policy.infer, obs)
                    payload = wire.packb(reply)
                except (wire.WireError, RequestError) as error:
                    await self._refuse(websocket, f"bad request: {error}")
                    return
                except Exception as error:  # the model failed: say so, keep serving others
                    logger.exception("inference failed")
                    await self._refuse(websocket, f"internal error: {type(error).__name__}: "
                                                  f"{error}")
                    return
                await websocket.send(payload)
                self.requests_served += 1
        except ConnectionClosed:
            pass  # the client left, possibly mid-request; nothing to answer
        finally:
            self._active -= 1

    @staticmethod
    async def _refuse(websocket, message: str) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            await websocket.send(message)
            await websocket.close(CLOSE_INTERNAL_ERROR, message[:120])
        except ConnectionClosed:
            pass

    # ------------------------------------------------------------------ running
    async def _serve(self) -> None:
        from websockets.asyncio.server import serve

        self._infer_lock = asyncio.Lock()
        self._stop = asyncio.Event()
        async with serve(self._handler, self.config.host, self.config.port,
                         process_request=self._process_request, compression=None,
                         max_size=self.config.max_message_bytes, max_queue=4) as server:
            self.port = next(iter(server.sockets)).getsockname()[1]
            self._ready.set()
            logger.info("serving on ws://%s:%d", self.config.host, self.port)
            await self._stop.wait()

    def serve_forever(self) -> None:
        asyncio.run(self._serve())

    def start(self, timeout_s: float = 60.0) -> PolicyServer:
        def run():
            self._loop = asyncio.new_event_loop()
            try:
                self._loop.run_until_complete(self._serve())
            finally:
                self._loop.close()

        self._thread = threading.Thread(target=run, name="psi0-serve", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise RuntimeError("policy server did not start listening")
        return self

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(timeout=30)


def load_policy(checkpoint: str, config: ServeConfig) -> Psi0Policy:
    system1 = load_action_expert(checkpoint)
    policy = Psi0Policy(system1, config.num_sample_steps, config.max_guidance_weight,
                        config.seed, config.rtc_executor)
    if config.warmup:
        policy.warmup()
    return policy


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m psi0_jax.pipeline.serve",
                                     description="Serve System-1 over a websocket (openpi wire)")
    parser.add_argument("--checkpoint", required=True, help="System-1 run dir")
    parser.add_argument("--host", default=ServeConfig.host)
    parser.add_argument("--port", type=int, default=ServeConfig.port)
    parser.add_argument("--max-connections", type=int, default=ServeConfig.max_connections)
    parser.add_argument("--max-message-bytes", type=int, default=ServeConfig.max_message_bytes)
    parser.add_argument("--steps", type=int, default=None, help="Euler steps per chunk")
    parser.add_argument("--guidance", type=float, nargs="?", const=DEFAULT_MAX_GUIDANCE_WEIGHT,
                        default=None, help="RTC requests use the exact guided sampler, with "
                                           "this cap on the guidance weight (default 5)")
    parser.add_argument("--rtc", choices=RTC_EXECUTORS, default=ServeConfig.rtc_executor,
                        help="how RTC requests are sampled: rtc (Jacobian-free inpainting), "
                             "rtc_guided (exact guidance), rtc_trained (the executed rows "
                             "clean, for a checkpoint trained with flow.training_rtc); auto: "
                             "rtc_guided with --guidance, else rtc_trained where the "
                             "checkpoint was trained for it, else rtc")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    config = ServeConfig(host=args.host, port=args.port, max_connections=args.max_connections,
                         max_message_bytes=args.max_message_bytes, num_sample_steps=args.steps,
                         max_guidance_weight=args.guidance, rtc_executor=args.rtc,
                         seed=args.seed)
    try:
        policy = load_policy(args.checkpoint, config)
    except (CheckpointError, ValueError, KeyError) as error:
        raise SystemExit(f"error: {error}") from None
    PolicyServer(policy, config).serve_forever()


if __name__ == "__main__":
    run_main(main)
