"""Chunk executors' row bookkeeping against hand-written schedules, with a fake `sample_fn`
(pure JAX, no MJX): which step requests a chunk, when it becomes playable, which row plays, and
what real-time chunking hands the sampler as its prefix."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psi0_jax.configs.base import ConfigError
from psi0_jax.pipeline.executors import (
    EXECUTORS,
    AsynchronousExecutor,
    ChunkExecutor,
    GuidedRealTimeChunkingExecutor,
    RealTimeChunkingExecutor,
    SynchronousExecutor,
    TemporalEnsemblingExecutor,
    TrainedRealTimeChunkingExecutor,
    make_executor,
    rtc_prefix_weights,
    rtc_prefix_weights_per_episode,
)

BATCH, HORIZON, WIDTH = 2, 8, 3
NUM_STEPS = 14


def _fake_sample_fn(t, requests, guided=None, conditioned=None):
    """Row r of the chunk requested at step t holds t * 100 + r in dim 0 (so a played value
    names the step whose observation it came from, and its row). With a prefix it acts as a
    perfect inpainter (rows of weight 1 are the prefix's) and reports what it was given: dim 1
    holds the prefix's dim 0, dim 2 the row weights. A clean prefix of `prefix_len` rows acts
    as weights 1 on those rows and 0 elsewhere. Each real call is counted in `requests`;
    the guidance caps it was traced with go into `guided`, and each trace with a clean
    prefix adds an entry to `conditioned`."""
    guided = [] if guided is None else guided
    conditioned = [] if conditioned is None else conditioned

    def sample_fn(prefix=None, prefix_weights=None, max_guidance_weight=None, prefix_len=None):
        jax.debug.callback(lambda step: requests.append(int(step)), t)
        if max_guidance_weight is not None:
            guided.append(max_guidance_weight)
        rows = t * 100.0 + jnp.arange(HORIZON, dtype=jnp.float32)
        chunk = jnp.broadcast_to(rows[None, :, None], (BATCH, HORIZON, WIDTH))
        if prefix is None:
            return chunk
        if prefix_len is not None:
            conditioned.append(prefix_len.shape)
            prefix_weights = (jnp.arange(HORIZON)[None, :] < prefix_len[:, None]).astype(
                jnp.float32)
        weights = jnp.broadcast_to(prefix_weights, (BATCH, HORIZON))
        chunk = jnp.where((weights >= 1.0)[..., None], prefix, chunk)
        chunk = chunk.at[..., 1].set(prefix[..., 0])
        return chunk.at[..., 2].set(weights)

    return sample_fn


def _run(executor, num_steps=NUM_STEPS, guided=None, delays=None, conditioned=None):
    """Actions [T, B, A], the in-flight chunk after every step [T, B, H, A], requesting steps;
    `delays` [B, K] is a latency simulator's table."""
    requests: list[int] = []
    executor.validate(HORIZON, None if delays is None else int(np.max(delays)))

    @jax.jit
    def run(state):
        def body(exec_state, t):
            action, exec_state = executor.step(exec_state, t, _fake_sample_fn(
                t, requests, guided, conditioned))
            in_flight = (exec_state.pending if hasattr(exec_state, "pending")
                         else getattr(exec_state, "chunk", action))
            return exec_state, (action, in_flight)

        return jax.lax.scan(body, state, jnp.arange(num_steps, dtype=jnp.int32))[1]

    actions, pending = jax.block_until_ready(run(executor.init(
        BATCH, HORIZON, WIDTH, None if delays is None else jnp.asarray(delays, jnp.int32))))
    jax.effects_barrier()
    return np.asarray(actions), np.asarray(pending), sorted(requests)


def test_executors_follow_the_protocol():
    for executor in (SynchronousExecutor(4), AsynchronousExecutor(4, 2),
                     RealTimeChunkingExecutor(4, 2), GuidedRealTimeChunkingExecutor(4, 2),
                     TrainedRealTimeChunkingExecutor(4, 2), TemporalEnsemblingExecutor(4, 2)):
        assert isinstance(executor, ChunkExecutor)


def test_asynchronous_schedule_by_hand():
    """s = 4, d = 2, H = 8: chunk 0 (step 0, waited for) plays rows 0..5 at steps 0..5; chunk 1
    (requested at 4, playable at 6) plays its rows 2..5 at steps 6..9; chunk 2 (8, at 10) rows
    2..5 at 10..13."""
    actions, _, requests = _run(AsynchronousExecutor(replan_every=4, delay=2))
    expected = [0, 1, 2, 3, 4, 5, 402, 403, 404, 405, 802, 803, 804, 805]
    np.testing.assert_array_equal(actions[:, :, 0], np.broadcast_to(
        np.asarray(expected, np.float32)[:, None], (NUM_STEPS, BATCH)))
    np.testing.assert_array_equal(actions[..., 1:], actions[..., :1].repeat(WIDTH - 1, -1))
    assert requests == [0, 4, 8, 12]  # sampled on those steps only


def test_asynchronous_with_delay_one_and_whole_chunks():
    """s = 7, d = 1, H = 8: the last row of every chunk is the one played while the next is
    computed."""
    actions, _, requests = _run(AsynchronousExecutor(replan_every=7, delay=1))
    expected = list(range(8)) + [701, 702, 703, 704, 705, 706]
    np.testing.assert_array_equal(actions[:, 0, 0], expected)
    assert requests == [0, 7]


def test_asynchronous_without_delay_is_synchronous():
    sync, _, sync_requests = _run(SynchronousExecutor(replan_every=3))
    asynchronous, _, async_requests = _run(AsynchronousExecutor(replan_every=3, delay=0))
    np.testing.assert_array_equal(asynchronous, sync)
    np.testing.assert_array_equal(sync[:, 0, 0], [(t // 3) * 300 + t % 3
                                                  for t in range(NUM_STEPS)])
    assert sync_requests == async_requests == [0, 3, 6, 9, 12]


def test_rtc_plays_the_asynchronous_schedule_and_hands_over_the_executed_rows():
    """Same rows as asynchronous execution; chunk k's prefix is chunk k-1 from its row s on,
    so the rows it inpaints exactly (i < d) are the actions the robot plays during the delay."""
    s, d = 4, 2
    executor = RealTimeChunkingExecutor(replan_every=s, delay=d)
    actions, pending, requests = _run(executor)
    async_actions, _, _ = _run(AsynchronousExecutor(replan_every=s, delay=d))
    np.testing.assert_array_equal(actions[..., 0], async_actions[..., 0])
    assert requests == [0, 4, 8, 12]
    for request in (4, 8, 12):
        committed = actions[request:request + d, :, 0]  # played while the chunk is computed
        np.testing.assert_array_equal(pending[request, :, :d, 0], committed.T)

    # What the sampler was given, read back from the played rows (dims 1 and 2): chunk 0 had
    # no chunk to continue (weights 0); chunk k (requested at t_k = 4k) plays rows 2..5, whose
    # prefix is row 6, 7 of chunk k-1 and then filler past H - s = 4.
    c2, c3 = (2 / 3), (1 / 3)
    w2, w3 = c2 * (math.exp(c2) - 1) / (math.e - 1), c3 * (math.exp(c3) - 1) / (math.e - 1)
    expected_prefix = [0] * 6 + [6, 7, 0, 0] + [406, 407, 0, 0]
    expected_weights = [0] * 6 + [w2, w3, 0, 0] * 2
    np.testing.assert_array_equal(actions[:, 0, 1], expected_prefix)
    np.testing.assert_allclose(actions[:, 0, 2], expected_weights, rtol=1e-6)


def test_rtc_hard_mask_and_zero_delay():
    """Without the soft mask only the executed rows are inpainted; with d = 0 as well, nothing
    is, and RTC is the synchronous executor."""
    actions, _, _ = _run(RealTimeChunkingExecutor(replan_every=4, delay=2, soft_mask=False))
    np.testing.assert_array_equal(actions[:, 0, 2], 0.0)  # only rows 2..5 are played: weight 0
    sync, _, _ = _run(SynchronousExecutor(replan_every=4))
    rtc, _, _ = _run(RealTimeChunkingExecutor(replan_every=4, delay=0, soft_mask=False))
    np.testing.assert_array_equal(rtc[..., 0], sync[..., 0])


def test_rtc_prefix_weights_by_hand():
    """H = 8, s = 4, d = 2: rows 0, 1 executed (1), rows 2, 3 overlap with c = 2/3, 1/3, rows
    4..7 beyond the old chunk (0)."""
    weights = rtc_prefix_weights(8, 4, 2)
    c = np.array([2 / 3, 1 / 3])
    np.testing.assert_allclose(weights, [1, 1, *(c * np.expm1(c) / np.expm1(1)), 0, 0, 0, 0],
                               rtol=1e-6)
    np.testing.assert_array_equal(rtc_prefix_weights(8, 4, 2, soft_mask=False),
                                  [1, 1, 0, 0, 0, 0, 0, 0])
    long = rtc_prefix_weights(30, 8, 5)  # Psi-0's fine-tuning chunk
    assert long.dtype == np.float32 and long.shape == (30,)
    assert np.all(np.diff(long) <= 0) and long[0] == 1.0 and long[5] < 1.0 and long[21] > 0.0
    assert np.all(long[22:] == 0.0)
    assert not rtc_prefix_weights(8, 8, 0).any()  # no overlap at all


def test_executor_validation_names_the_field():
    with pytest.raises(ValueError, match=r"AsynchronousExecutor\.delay=4 .*replan_every=4"):
        AsynchronousExecutor(replan_every=4, delay=4).validate(8)
    with pytest.raises(ValueError, match=r"AsynchronousExecutor\.delay=-1"):
        AsynchronousExecutor(replan_every=4, delay=-1).validate(8)
    with pytest.raises(ValueError, match=r"replan_every=6 \+ delay=3 exceeds chunk_len=8"):
        AsynchronousExecutor(replan_every=6, delay=3).validate(8)
    with pytest.raises(ValueError, match=r"RealTimeChunkingExecutor\.replan_every=9"):
        RealTimeChunkingExecutor(replan_every=9, delay=0).validate(8)
    with pytest.raises(ValueError, match=r"RealTimeChunkingExecutor\.replan_every=0"):
        RealTimeChunkingExecutor(replan_every=0, delay=0).validate(8)
    AsynchronousExecutor(replan_every=6, delay=2).validate(8)  # s + d = H is fine


def test_make_executor():
    assert make_executor("sync", 4) == SynchronousExecutor(replan_every=4)
    assert make_executor("async", 4, 2) == AsynchronousExecutor(replan_every=4, delay=2)
    assert make_executor("rtc", 4, 2) == RealTimeChunkingExecutor(replan_every=4, delay=2)
    assert make_executor("rtc_guided", 4, 2) == GuidedRealTimeChunkingExecutor(replan_every=4,
                                                                               delay=2)
    with pytest.raises(ConfigError, match="did you mean 'rtc'"):
        make_executor("rct", 4, 2)
    assert make_executor("sync", 4, 2) == SynchronousExecutor(replan_every=4, delay=2)
    assert make_executor("ensemble", 4, 1) == TemporalEnsemblingExecutor(replan_every=4,
                                                                         delay=1)
    assert make_executor("rtc_trained", 4, 2) == TrainedRealTimeChunkingExecutor(
        replan_every=4, delay=2)


def test_guided_rtc_hands_the_same_prefix_and_asks_for_the_vjp_guidance():
    """"rtc_guided" plays RTC's schedule with RTC's prefix and weights; only the sampler
    differs, which it selects by passing the guidance cap (beta = 5 by default)."""
    guided: list[float] = []
    actions, _, requests = _run(GuidedRealTimeChunkingExecutor(replan_every=4, delay=2),
                                guided=guided)
    reference, _, reference_requests = _run(RealTimeChunkingExecutor(replan_every=4, delay=2))
    np.testing.assert_array_equal(actions, reference)
    assert requests == reference_requests
    assert guided and set(guided) == {5.0}  # traced once per `cond` branch
    beta: list[float] = []
    _run(GuidedRealTimeChunkingExecutor(replan_every=4, delay=2, max_guidance_weight=2.0),
         guided=beta)
    assert set(beta) == {2.0}
    with pytest.raises(ValueError, match=r"max_guidance_weight=-1"):
        GuidedRealTimeChunkingExecutor(replan_every=4, delay=2,
                                       max_guidance_weight=-1.0).validate(8)
    assert set(EXECUTORS) >= {"sync", "async", "rtc", "rtc_guided", "rtc_trained"}


def test_trained_rtc_hands_the_executed_rows_as_a_clean_prefix():
    """"rtc_trained" plays the asynchronous schedule; at each request it hands the sampler
    RTC's shifted chunk as a clean prefix of d rows (the rows the robot executes meanwhile),
    per episode, with no soft mask over the rest; the first request has no prefix."""
    s, d = 4, 2
    conditioned: list = []
    actions, pending, requests = _run(TrainedRealTimeChunkingExecutor(replan_every=s, delay=d),
                                      conditioned=conditioned)
    async_actions, _, _ = _run(AsynchronousExecutor(replan_every=s, delay=d))
    np.testing.assert_array_equal(actions[..., 0], async_actions[..., 0])
    assert requests == [0, 4, 8, 12]
    assert conditioned and set(conditioned) == {(BATCH,)}  # a traced length per episode
    np.testing.assert_array_equal(pending[0, :, :, 2], 0.0)  # the first chunk: no prefix
    for request in (4, 8, 12):
        committed = actions[request:request + d, :, 0]  # played while the chunk is computed
        np.testing.assert_array_equal(pending[request, :, :d, 0], committed.T)
        np.testing.assert_array_equal(pending[request, :, :, 2],
                                      np.broadcast_to(np.arange(HORIZON) < d, (BATCH, HORIZON)))
    # The prefix is RTC's: rows 6, 7 of the chunk before, then filler.
    expected_prefix = [0] * 6 + [6, 7, 0, 0] + [406, 407, 0, 0]
    np.testing.assert_array_equal(actions[:, 0, 1], expected_prefix)


# ------------------------------------------------------------------ per-episode delays (latency)
# Episode 0 waits 2 steps for every chunk, episode 1 waits 1, 3 and 0 steps for chunks 1..3
# (chunk 0 is always waited for before the episode starts).
DELAYS = np.array([[0, 2, 2, 2], [0, 1, 3, 0]], np.int32)


def test_synchronous_under_delay_holds_the_last_action_by_hand():
    """s = 4: after each request the robot holds its last action for d steps, then plays the
    new chunk from row 0; the period stays 4, so the chunk plays 4 - d rows."""
    actions, _, requests = _run(SynchronousExecutor(replan_every=4), delays=DELAYS)
    expected = [
        [0, 1, 2, 3, 3, 3, 400, 401, 401, 401, 800, 801, 801, 801],
        [0, 1, 2, 3, 3, 400, 401, 402, 402, 402, 402, 800, 1200, 1201],
    ]
    np.testing.assert_array_equal(actions[:, :, 0].T, expected)
    assert requests == [0, 4, 8, 12]
    # A constant delay of the executor's own is the same as a table of it.
    constant, _, _ = _run(SynchronousExecutor(replan_every=4, delay=2))
    np.testing.assert_array_equal(constant[:, 0, 0], expected[0])


def test_asynchronous_with_a_delay_per_episode_and_chunk_by_hand():
    actions, _, _ = _run(AsynchronousExecutor(replan_every=4), delays=DELAYS)
    expected = [
        [0, 1, 2, 3, 4, 5, 402, 403, 404, 405, 802, 803, 804, 805],
        [0, 1, 2, 3, 4, 401, 402, 403, 404, 405, 406, 803, 1200, 1201],
    ]
    np.testing.assert_array_equal(actions[:, :, 0].T, expected)


def test_rtc_with_a_delay_per_episode_inpaints_each_episodes_executed_rows():
    s = 4
    actions, pending, _ = _run(RealTimeChunkingExecutor(replan_every=s), delays=DELAYS)
    for k, request in enumerate((4, 8, 12), start=1):
        for episode in range(BATCH):
            d = DELAYS[episode, k]
            committed = actions[request:request + d, episode, 0]
            np.testing.assert_array_equal(pending[request, episode, :d, 0], committed)
            # What the sampler got as weights, read back from dim 2 of the new chunk.
            np.testing.assert_allclose(pending[request, episode, :, 2],
                                       rtc_prefix_weights(HORIZON, s, int(d)), rtol=1e-6)


def test_trained_rtc_with_a_delay_per_episode_conditions_on_each_episodes_executed_rows():
    s = 4
    actions, pending, _ = _run(TrainedRealTimeChunkingExecutor(replan_every=s), delays=DELAYS)
    async_actions, _, _ = _run(AsynchronousExecutor(replan_every=s), delays=DELAYS)
    np.testing.assert_array_equal(actions[..., 0], async_actions[..., 0])
    for k, request in enumerate((4, 8, 12), start=1):
        for episode in range(BATCH):
            d = DELAYS[episode, k]
            np.testing.assert_array_equal(pending[request, episode, :d, 0],
                                          actions[request:request + d, episode, 0])
            np.testing.assert_array_equal(pending[request, episode, :, 2],
                                          np.arange(HORIZON) < d)


@pytest.mark.parametrize("soft_mask", [True, False])
def test_per_episode_prefix_weights_match_the_static_ones(soft_mask):
    for horizon, s in ((8, 4), (30, 10), (16, 8)):
        delays = np.arange(s)
        traced = np.asarray(rtc_prefix_weights_per_episode(horizon, s, jnp.asarray(delays),
                                                           soft_mask))
        for d in delays:
            np.testing.assert_allclose(traced[d], rtc_prefix_weights(horizon, s, int(d),
                                                                     soft_mask), rtol=1e-6)


def test_delays_beyond_the_chunk_are_refused():
    with pytest.raises(ValueError, match=r"replan_every=6 \+ delay=3 exceeds chunk_len=8"):
        AsynchronousExecutor(replan_every=6).validate(8, max_delay=3)
    with pytest.raises(ValueError, match=r"SynchronousExecutor\.delay=4"):
        SynchronousExecutor(replan_every=4).validate(8, max_delay=4)
    with pytest.raises(ValueError, match=r"delays has shape"):
        AsynchronousExecutor(replan_every=4).init(BATCH, HORIZON, WIDTH, jnp.zeros((3, 2)))


# ------------------------------------------------------------------ temporal ensembling (ACT)


def test_temporal_ensembling_by_hand():
    """s = 4, H = 8, no delay: steps 0..3 see chunk 0 alone; steps 4..7 chunk 0 (row t, weight
    1, the oldest) and chunk 1 (row t - 4, weight e^-m); step 8 on, chunk 0 has run out."""
    m = 0.5
    w = math.exp(-m)
    actions, _, requests = _run(TemporalEnsemblingExecutor(replan_every=4, ensemble_decay=m))
    expected = [0, 1, 2, 3]
    expected += [(t + w * (400 + t - 4)) / (1 + w) for t in range(4, 8)]
    expected += [((400 + t - 4) + w * (800 + t - 8)) / (1 + w) for t in range(8, 12)]
    expected += [((800 + t - 8) + w * (1200 + t - 12)) / (1 + w) for t in range(12, 14)]
    np.testing.assert_allclose(actions[:, 0, 0], expected, rtol=1e-6)
    assert requests == [0, 4, 8, 12]


def test_temporal_ensembling_waits_for_late_chunks_by_hand():
    """Delay 2: chunk k joins the blend only from t_k + 2."""
    m = 0.5
    w = math.exp(-m)
    actions, _, _ = _run(TemporalEnsemblingExecutor(replan_every=4, delay=2, ensemble_decay=m))
    blend = lambda old, new: (old + w * new) / (1 + w)
    expected = [0, 1, 2, 3, 4, 5, blend(6, 402), blend(7, 403), 404, 405, blend(406, 802),
                blend(407, 803), 804, 805]
    np.testing.assert_allclose(actions[:, 0, 0], expected, rtol=1e-6)


def test_temporal_ensembling_every_step_is_acts():
    """ACT: a chunk every step; step t blends rows t - j of chunks j = t - 7 .. t with weights
    exp(-m i), i = 0 for the oldest."""
    m = 0.1
    actions, _, requests = _run(TemporalEnsemblingExecutor(replan_every=1, ensemble_decay=m),
                                num_steps=12)
    for t in (0, 2, 7, 11):
        chunks = range(max(0, t - HORIZON + 1), t + 1)
        values = np.array([100 * j + (t - j) for j in chunks], np.float64)
        weights = np.exp(-m * np.arange(len(values)))
        np.testing.assert_allclose(actions[t, 0, 0], np.sum(weights * values) / weights.sum(),
                                   rtol=1e-6)
    assert requests == list(range(12))
