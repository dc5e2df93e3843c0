"""Chunk executors: how System-1's action chunks become one action per control step.

System-1 samples a chunk of H future actions at a time, far more slowly than the 30 Hz control
loop could afford per step on a large model. An executor decides when to ask for a new chunk and
which of its rows to send now. It is the one piece of the closed loop that differs between
execution modes, so it is a small protocol:

    init(batch, chunk_len, action_dim) -> exec_state
    step(exec_state, t, sample_fn)     -> (action_normalised [B, A], exec_state)
    validate(chunk_len)                -> None, or a ValueError naming the field

Both are pure and jittable; `exec_state` is a pytree (a struct dataclass) carried through the
pipeline's `lax.scan`, and `t` counts control steps from 0. `sample_fn()` returns a fresh chunk
[B, H, A] (normalised, padded to the model's action width) for the observation of the current
step; `sample_fn(prefix, prefix_weights)` returns one inpainted towards `prefix` [B, H, A] with
per-row weights [H] (1: reproduce the row, 0: free; see `flow.sample_actions_inpainted`), and
`sample_fn(prefix, prefix_len=d)` one whose first d[e] rows are episode e's prefix rows, given
to the model clean (`flow.sample_actions_with_prefix`). Each costs a full flow-matching
integration, so an executor calls it only under a `lax.cond` on the
step counter. The counter is the same for every episode of a rollout, so the condition is not
batched and the sample really is skipped on the other steps (a batched predicate would turn the
`cond` into a select that samples every step).

The modes, with s = `replan_every`, d = `delay` and chunk k requested at t_k = k * s:

- `SynchronousExecutor`: the loop waits for each chunk; chunk k, sampled on the observation of
  t_k, plays its rows 0..s-1 at steps t_k..t_k+s-1.
- `AsynchronousExecutor`: inference takes d control steps and the robot does not wait. Chunk k
  is sampled on the observation of t_k but is only playable from t_k + d; until then chunk k-1
  keeps playing (its rows s..s+d-1), and chunk k starts at its row d, the row meant for "now".
  The first chunk has nothing to play before it, so the loop waits for it once (rows 0.. from
  step 0). In all, step t plays row t - t_k of the newest chunk k that has arrived.
- `RealTimeChunkingExecutor` (RTC, Black et al. 2025): asynchronous, but chunk k is inpainted
  so that its first d rows equal the rows s..s+d-1 of chunk k-1 that the robot executes while
  chunk k is being computed, and (soft mask) its next rows lean towards the rest of chunk k-1's
  plan with weights decaying to 0; the new chunk then continues the committed motion instead
  of jumping to another mode at the switch. Its inpainting replaces the denoiser's Jacobian
  by the identity (no backward pass).
- `GuidedRealTimeChunkingExecutor` ("rtc_guided"): the same, with the paper's exact guidance
  (the vector-Jacobian product through the denoiser, weight capped at beta = 5).
- `TrainedRealTimeChunkingExecutor` ("rtc_trained"): training-time RTC (Black et al. 2025,
  "Training-Time Action Conditioning for Efficient Real-Time Chunking"; Psi-0's fine-tuning):
  the d executed rows go to a model trained with `flow.training_rtc` as clean actions at flow
  time 1, and it samples the rest conditioned on them: no guidance, no soft mask, no backward
  pass, the plain sampler's cost.
- `TemporalEnsemblingExecutor` ("ensemble"): ACT's exponential blending of every chunk that
  covers the step, a baseline that smooths without inpainting.

Every executor reads its delay per episode and per chunk from a table in its state: its own
constant `delay`, or the latency simulator's draws (`pipeline/latency.py`) passed to `init`.
Under a delay the synchronous executor holds the last action while it waits.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jaxtyping import Array, Float, Int

from psi0_jax.configs.base import check_choice
from psi0_jax.system1.flow import DEFAULT_MAX_GUIDANCE_WEIGHT

# sample_fn() -> chunk; sample_fn(prefix [b h a], prefix_weights [h]) -> inpainted chunk;
# sample_fn(prefix, prefix_weights, max_guidance_weight=beta) -> chunk guided by RTC's VJP;
# sample_fn(prefix, prefix_len=d [b]) -> chunk conditioned on the clean prefix rows i < d.
SampleFn = Callable[..., Float[Array, "b h a"]]


@runtime_checkable
class ChunkExecutor(Protocol):
    """Turns sampled chunks into per-step actions; see the module docstring."""

    def init(self, batch: int, chunk_len: int, action_dim: int,
             delays: Int[Array, "b k"] | None = None): ...

    def step(self, exec_state, t: Int[Array, ""], sample_fn: SampleFn
             ) -> tuple[Float[Array, "b a"], object]: ...

    def validate(self, chunk_len: int, max_delay: int | None = None) -> None: ...


def _check_replan_every(name: str, replan_every: int, chunk_len: int) -> None:
    if not 1 <= replan_every <= chunk_len:
        raise ValueError(f"{name}.replan_every={replan_every} must lie in "
                         f"[1, chunk_len={chunk_len}] (a chunk has {chunk_len} rows to play)")


def _check_delay(name: str, replan_every: int, delay: int) -> None:
    if not 0 <= delay < replan_every:
        raise ValueError(
            f"{name}.delay={delay} must lie in [0, replan_every={replan_every}) "
            "(one chunk in flight at a time: inference must end before the next request)")


def _delay_table(batch: int, delay: int, delays: Int[Array, "b k"] | None) -> Int[Array, "b k"]:
    """The per-episode, per-chunk delay table an executor carries: the latency simulator's
    (`latency.draw_delay_steps`) or the executor's own constant `delay` for every chunk."""
    if delays is None:
        return jnp.full((batch, 1), delay, jnp.int32)
    delays = jnp.asarray(delays, jnp.int32)
    if delays.ndim != 2 or delays.shape[0] != batch:
        raise ValueError(f"delays has shape {delays.shape}, expected [batch={batch}, chunks]")
    return delays


def _current_delay(delays: Int[Array, "b k"], t: Int[Array, ""], replan_every: int
                   ) -> Int[Array, " b"]:
    """Each episode's delay for the chunk requested last (at or before step t); chunks past
    the table's end reuse its last column."""
    chunk = jnp.clip(t // replan_every, 0, delays.shape[1] - 1)
    return jax.lax.dynamic_index_in_dim(delays, chunk, axis=1, keepdims=False)


def _rows(chunk: Float[Array, "b h a"], index: Int[Array, " b"]) -> Float[Array, "b a"]:
    """Row `index[e]` of episode e's chunk."""
    return jnp.take_along_axis(chunk, index[:, None, None], axis=1)[:, 0]


def _shifted_prefix(chunk: Float[Array, "b h a"], replan_every: int) -> Float[Array, "b h a"]:
    """The chunk playing, shifted up by s rows: row i is what it plays at t_k + i. Rows past
    H - s have no counterpart and are zero filler."""
    s = replan_every
    return jnp.concatenate([chunk[:, s:], jnp.zeros_like(chunk[:, :s])], axis=1)


@struct.dataclass
class SynchronousState:
    chunk: Float[Array, "b h a"]  # the chunk being played, normalised, model action width
    last_action: Float[Array, "b a"]  # the action sent last, held while the loop waits
    delays: Int[Array, "b k"]  # inference delay per episode and chunk, control steps


@struct.dataclass
class SynchronousExecutor:
    """Sample on the current observation every `replan_every` steps; play rows 0..k-1 of it.

    `replan_every` = H plays whole chunks open loop; smaller values react to the state sooner at
    the price of more samples. It cannot exceed the chunk length (there would be no row to play).

    Under an inference delay d (the executor's `delay`, or the latency simulator's per-episode
    table) the loop waits: for d steps after a request the robot holds its last action, then
    plays the chunk from row 0, the row for the observation it was sampled on. The replan
    period stays `replan_every`, shared by all episodes, so a chunk plays s - d rows. The first
    chunk is waited for before the episode starts, as with the other executors.
    """

    replan_every: int = struct.field(pytree_node=False, default=1)
    delay: int = struct.field(pytree_node=False, default=0)

    def validate(self, chunk_len: int, max_delay: int | None = None) -> None:
        name = type(self).__name__
        _check_replan_every(name, self.replan_every, chunk_len)
        _check_delay(name, self.replan_every, self.delay if max_delay is None else max_delay)

    def init(self, batch: int, chunk_len: int, action_dim: int,
             delays: Int[Array, "b k"] | None = None) -> SynchronousState:
        # Step 0 always replans and is never held, so the zeros are never played.
        return SynchronousState(chunk=jnp.zeros((batch, chunk_len, action_dim), jnp.float32),
                                last_action=jnp.zeros((batch, action_dim), jnp.float32),
                                delays=_delay_table(batch, self.delay, delays))

    def step(self, exec_state: SynchronousState, t: Int[Array, ""], sample_fn: SampleFn
             ) -> tuple[Float[Array, "b a"], SynchronousState]:
        s = self.replan_every
        replan = t % s == 0
        chunk = jax.lax.cond(replan, lambda: sample_fn().astype(exec_state.chunk.dtype),
                             lambda: exec_state.chunk)
        delay = jnp.where(t < s, 0, _current_delay(exec_state.delays, t, s))
        row = t % s - delay
        action = jnp.where((row < 0)[:, None], exec_state.last_action,
                           _rows(chunk, jnp.maximum(row, 0)))
        return action, exec_state.replace(chunk=chunk, last_action=action)


@struct.dataclass
class AsynchronousState:
    chunk: Float[Array, "b h a"]  # the chunk being played
    pending: Float[Array, "b h a"]  # the chunk last requested (in flight until it arrives)
    index: Int[Array, " b"]  # row of `chunk` each episode's next step sends
    delays: Int[Array, "b k"]  # inference delay per episode and chunk, control steps


@struct.dataclass
class AsynchronousExecutor:
    """Request a chunk every `replan_every` steps; it arrives `delay` steps later (module doc).

    At most one chunk is in flight (`delay` < `replan_every`: inference finishes before the next
    one starts), and the chunk that is playing must still have a row for every step until its
    successor arrives: rows up to `replan_every + delay - 1`, so `replan_every + delay` <=
    chunk_len. `delay` = 0 is the synchronous executor. With the latency simulator's table
    (`init(..., delays=)`) each episode's chunk arrives after its own delay; `validate`'s
    `max_delay` is then the table's largest.
    """

    replan_every: int = struct.field(pytree_node=False, default=1)
    delay: int = struct.field(pytree_node=False, default=0)

    def validate(self, chunk_len: int, max_delay: int | None = None) -> None:
        name = type(self).__name__
        delay = self.delay if max_delay is None else max_delay
        _check_replan_every(name, self.replan_every, chunk_len)
        _check_delay(name, self.replan_every, delay)
        if self.replan_every + delay > chunk_len:
            raise ValueError(
                f"{name}.replan_every={self.replan_every} + delay={delay} exceeds "
                f"chunk_len={chunk_len}: a chunk plays rows up to replan_every + delay - 1 "
                "while its successor is computed")

    def init(self, batch: int, chunk_len: int, action_dim: int,
             delays: Int[Array, "b k"] | None = None) -> AsynchronousState:
        zeros = jnp.zeros((batch, chunk_len, action_dim), jnp.float32)
        # Step 0 requests and waits for the first chunk, so the zeros are never played.
        return AsynchronousState(chunk=zeros, pending=zeros, index=jnp.zeros((batch,), jnp.int32),
                                 delays=_delay_table(batch, self.delay, delays))

    def _request(self, exec_state: AsynchronousState, t: Int[Array, ""], sample_fn: SampleFn
                 ) -> Float[Array, "b h a"]:
        return sample_fn()

    def step(self, exec_state: AsynchronousState, t: Int[Array, ""], sample_fn: SampleFn
             ) -> tuple[Float[Array, "b a"], AsynchronousState]:
        s = self.replan_every
        request = t % s == 0
        pending = jax.lax.cond(
            request, lambda: self._request(exec_state, t, sample_fn).astype(
                exec_state.pending.dtype),
            lambda: exec_state.pending)
        # The request of t_k arrives at t_k + d (the same step when d = 0), before the next
        # request since d < s; the first one is waited for.
        d = _current_delay(exec_state.delays, t, s)
        first = t == 0
        arrive = first | ((t >= s) & (t % s == d))
        chunk = jnp.where(arrive[:, None, None], pending, exec_state.chunk)
        # Play from the row that corresponds to now: t - t_k = d (0 for the waited-for first).
        index = jnp.where(arrive, jnp.where(first, 0, d), exec_state.index)
        action = _rows(chunk, index)
        return action, exec_state.replace(chunk=chunk, pending=pending,
                                          index=(index + 1).astype(jnp.int32))


def rtc_prefix_weights(chunk_len: int, replan_every: int, delay: int, soft_mask: bool = True
                       ) -> Float[np.ndarray, " h"]:
    """RTC's per-row inpainting weights for the chunk requested s = `replan_every` steps after
    the one playing, with d = `delay`; row i of the new chunk is aligned with row s + i of the
    old one.

    Rows i < d are executed from the old chunk during inference: weight 1. Rows i >= H - s have
    no counterpart in the old chunk: weight 0. With `soft_mask`, the overlap d <= i < H - s gets
    the RTC paper's exponentially decaying weight c (e^c - 1) / (e - 1), c = (H - s - i) /
    (H - s - d + 1), which falls from just below 1 to just above 0; without it the overlap is
    free (0) and only the executed rows are inpainted.
    """
    h, s, d = chunk_len, replan_every, delay
    weights = np.zeros((h,), np.float32)
    weights[:d] = 1.0
    if soft_mask:
        for i in range(d, h - s):
            c = (h - s - i) / (h - s - d + 1)
            weights[i] = c * math.expm1(c) / math.expm1(1.0)
    return weights


def rtc_prefix_weights_per_episode(chunk_len: int, replan_every: int, delays: Int[Array, " b"],
                                   soft_mask: bool = True) -> Float[Array, "b h"]:
    """`rtc_prefix_weights` for a traced delay per episode, [b, h]: what the executors hand
    the sampler when the latency simulator gives each episode its own delay."""
    h, s = chunk_len, replan_every
    i = jnp.arange(h, dtype=jnp.float32)[None, :]
    d = jnp.asarray(delays, jnp.float32)[:, None]
    executed = i < d
    overlap = (i >= d) & (i < h - s)
    c = (h - s - i) / (h - s - d + 1.0)
    soft = c * jnp.expm1(c) / np.float32(math.expm1(1.0))
    soft = jnp.where(overlap, soft, 0.0) if soft_mask else jnp.zeros_like(soft)
    return jnp.where(executed, 1.0, soft).astype(jnp.float32)


@struct.dataclass
class RealTimeChunkingExecutor(AsynchronousExecutor):
    """Asynchronous execution whose requests are inpainted towards the chunk still playing
    (module doc; Black et al. 2025, "Real-Time Execution of Action Chunking Flow Policies").

    At a request (step t_k, k >= 1) the chunk playing is chunk k-1 and its next row is row s;
    the prefix handed to `sample_fn` is that chunk shifted up by s rows (row i: what it would
    play at t_k + i) with `rtc_prefix_weights` for each episode's delay of chunk k ([b, h]).
    The first request has no chunk to continue and samples with zero weights, which is the
    plain sampler.
    """

    soft_mask: bool = struct.field(pytree_node=False, default=True)

    def prefix_weights(self, chunk_len: int) -> Float[np.ndarray, " h"]:
        return rtc_prefix_weights(chunk_len, self.replan_every, self.delay, self.soft_mask)

    def _prefix(self, exec_state: AsynchronousState, t: Int[Array, ""]
                ) -> tuple[Float[Array, "b h a"], Float[Array, "b h"]]:
        chunk, s = exec_state.chunk, self.replan_every
        # Rows past H - s have no counterpart; they carry weight 0, so zeros are only filler.
        prefix = _shifted_prefix(chunk, s)
        weights = rtc_prefix_weights_per_episode(chunk.shape[1], s,
                                                 _current_delay(exec_state.delays, t, s),
                                                 self.soft_mask)
        return prefix, jnp.where(t == 0, 0.0, weights)

    def _request(self, exec_state: AsynchronousState, t: Int[Array, ""], sample_fn: SampleFn
                 ) -> Float[Array, "b h a"]:
        return sample_fn(*self._prefix(exec_state, t))


@struct.dataclass
class GuidedRealTimeChunkingExecutor(RealTimeChunkingExecutor):
    """`RealTimeChunkingExecutor` with the RTC paper's exact sampler: the pull towards the
    prefix goes through the denoiser's vector-Jacobian product, weighted by min(beta, (1 -
    tau) / (tau r^2)) (`flow.sample_actions_guided`), instead of the Jacobian-free inpainting.
    The same schedule, prefix and weights; a backward pass per flow step more."""

    max_guidance_weight: float = struct.field(pytree_node=False,
                                              default=DEFAULT_MAX_GUIDANCE_WEIGHT)

    def validate(self, chunk_len: int, max_delay: int | None = None) -> None:
        super().validate(chunk_len, max_delay)
        if not self.max_guidance_weight >= 0.0:
            raise ValueError(f"{type(self).__name__}.max_guidance_weight="
                             f"{self.max_guidance_weight} must be >= 0")

    def _request(self, exec_state: AsynchronousState, t: Int[Array, ""], sample_fn: SampleFn
                 ) -> Float[Array, "b h a"]:
        prefix, weights = self._prefix(exec_state, t)
        return sample_fn(prefix, weights, max_guidance_weight=self.max_guidance_weight)


@struct.dataclass
class TrainedRealTimeChunkingExecutor(AsynchronousExecutor):
    """Asynchronous execution for a model trained with training-time real-time chunking
    (`FlowConfig.training_rtc`): at a request (step t_k, k >= 1) the rows the robot executes
    while chunk k is computed, rows s..s+d-1 of chunk k-1 for each episode's delay d, are
    handed to the sampler as a clean prefix of length d (`flow.sample_actions_with_prefix`),
    and chunk k continues them. Its first d rows are then exactly what was executed, and it
    plays from row d as the asynchronous executor does.

    Only the executed rows condition the chunk (training showed the model nothing else), so
    there is no soft mask over the rest of the overlap. The first request has no chunk to
    continue: prefix length 0, the plain sample at per-token time. The model saw delays up to
    its `flow.rtc_max_delay`; larger ones run but were never trained.
    """

    def _request(self, exec_state: AsynchronousState, t: Int[Array, ""], sample_fn: SampleFn
                 ) -> Float[Array, "b h a"]:
        s = self.replan_every
        prefix_len = jnp.where(t == 0, 0, _current_delay(exec_state.delays, t, s))
        return sample_fn(_shifted_prefix(exec_state.chunk, s), prefix_len=prefix_len)


@struct.dataclass
class TemporalEnsemblingState:
    chunks: Float[Array, "b m h a"]  # the last m chunks, slot k % m holding chunk k
    requested_at: Int[Array, " m"]  # step each slot's chunk was requested (-1: empty)
    arrives_at: Int[Array, "b m"]  # step each slot's chunk becomes playable, per episode
    delays: Int[Array, "b k"]  # inference delay per episode and chunk, control steps


@struct.dataclass
class TemporalEnsemblingExecutor:
    """ACT's temporal ensembling (Zhao et al. 2023) as a baseline: a chunk is requested every
    `replan_every` steps (ACT: every step) and arrives `delay` steps later, and the action at
    step t averages, over every chunk that has arrived and still covers t, its row for t
    (row t - t_k), with weights exp(-m * i), i = 0 for the oldest such chunk, m =
    `ensemble_decay` (ACT: 0.01; larger values trust old chunks more, as ACT's sign does).

    The blending smooths the switch between chunks without any inpainting, at the price of
    reacting late: an old chunk keeps its weight until it runs out. Up to ceil(H / s) chunks
    overlap; the state keeps one slot more for the one in flight.
    """

    replan_every: int = struct.field(pytree_node=False, default=1)
    delay: int = struct.field(pytree_node=False, default=0)
    ensemble_decay: float = struct.field(pytree_node=False, default=0.01)

    def validate(self, chunk_len: int, max_delay: int | None = None) -> None:
        name = type(self).__name__
        _check_replan_every(name, self.replan_every, chunk_len)
        _check_delay(name, self.replan_every, self.delay if max_delay is None else max_delay)
        if not self.ensemble_decay >= 0.0:
            raise ValueError(f"{name}.ensemble_decay={self.ensemble_decay} must be >= 0")

    def num_slots(self, chunk_len: int) -> int:
        return math.ceil(chunk_len / self.replan_every) + 1

    def init(self, batch: int, chunk_len: int, action_dim: int,
             delays: Int[Array, "b k"] | None = None) -> TemporalEnsemblingState:
        m = self.num_slots(chunk_len)
        return TemporalEnsemblingState(
            chunks=jnp.zeros((batch, m, chunk_len, action_dim), jnp.float32),
            requested_at=jnp.full((m,), -1, jnp.int32),
            arrives_at=jnp.zeros((batch, m), jnp.int32),
            delays=_delay_table(batch, self.delay, delays))

    def step(self, exec_state: TemporalEnsemblingState, t: Int[Array, ""], sample_fn: SampleFn
             ) -> tuple[Float[Array, "b a"], TemporalEnsemblingState]:
        s = self.replan_every
        batch, m, horizon = exec_state.chunks.shape[:3]
        request = t % s == 0
        slot = (t // s) % m
        chunks = jax.lax.cond(
            request,
            lambda: exec_state.chunks.at[:, slot].set(
                sample_fn().astype(exec_state.chunks.dtype)),
            lambda: exec_state.chunks)
        # The first chunk is waited for; later ones arrive after their episode's delay.
        delay = jnp.where(t == 0, 0, _current_delay(exec_state.delays, t, s))
        requested_at = jnp.where(request, exec_state.requested_at.at[slot].set(t),
                                 exec_state.requested_at)
        arrives_at = jnp.where(request, exec_state.arrives_at.at[:, slot].set(t + delay),
                               exec_state.arrives_at)
        row = t - requested_at  # [m]
        live = ((requested_at >= 0) & (row < horizon))[None, :] & (arrives_at <= t)  # [b, m]
        # Rank among the live chunks, oldest first (slots are a ring, so order by request).
        older = requested_at[None, :] < requested_at[:, None]  # [m, m]: l older than j
        rank = jnp.sum(live[:, None, :] & older[None], axis=-1)  # [b, m]
        weights = jnp.where(live, jnp.exp(-self.ensemble_decay * rank.astype(jnp.float32)), 0.0)
        rows = jnp.take_along_axis(
            chunks, jnp.clip(row, 0, horizon - 1)[None, :, None, None], axis=2)[:, :, 0]
        action = (jnp.sum(weights[..., None] * rows, axis=1)
                  / jnp.sum(weights, axis=1, keepdims=True))
        return action.astype(chunks.dtype), exec_state.replace(
            chunks=chunks, requested_at=requested_at, arrives_at=arrives_at)


EXECUTORS = {"sync": SynchronousExecutor, "async": AsynchronousExecutor,
             "rtc": RealTimeChunkingExecutor, "rtc_guided": GuidedRealTimeChunkingExecutor,
             "rtc_trained": TrainedRealTimeChunkingExecutor,
             "ensemble": TemporalEnsemblingExecutor}


def make_executor(mode: str, replan_every: int, delay: int = 0) -> ChunkExecutor:
    """The executor `mode` names (`EXECUTORS`: "sync", "async", "rtc", "rtc_guided",
    "rtc_trained", "ensemble"), with a constant inference delay of `delay` control steps (the
    latency simulator's per-episode table replaces it at `init`)."""
    check_choice(mode, EXECUTORS, "executor")
    return EXECUTORS[mode](replan_every=replan_every, delay=delay)
