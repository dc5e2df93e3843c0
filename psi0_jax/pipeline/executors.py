"""Chunk executors: how System-1's action chunks become one action per control step.

System-1 samples a chunk of H future actions at a time, far more slowly than the 30 Hz control
loop could afford per step on a large model. An executor decides when to ask for a new chunk and
which of its rows to send now. It is the one piece of the closed loop that differs between
execution modes, so it is a small protocol:

    init(batch, chunk_len, action_dim) -> exec_state
    step(exec_state, t, sample_fn)     -> (action_normalised [B, A], exec_state)

Both are pure and jittable; `exec_state` is a pytree (a struct dataclass) carried through the
pipeline's `lax.scan`; `sample_fn()` returns a fresh chunk [B, H, A] (normalised, padded to the
model's action width) for the observation of the current step, and costs a full flow-matching
integration, so an executor calls it only under a `lax.cond` on the step counter. The counter is
the same for every episode of a rollout, so the condition is not batched and the sample really is
skipped on the other steps (a batched predicate would turn the `cond` into a select that samples
every step).

`SynchronousExecutor` is the first mode: every `replan_every` steps the loop waits for a chunk
sampled on the current observation and plays its rows from index 0. Asynchronous execution
(sampling while the previous chunk plays, with a delay) and real-time chunking (inpainting the
rows already committed) fit the same protocol with a richer `exec_state`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

import jax
import jax.numpy as jnp
from flax import struct
from jaxtyping import Array, Float, Int

SampleFn = Callable[[], Float[Array, "b h a"]]


@runtime_checkable
class ChunkExecutor(Protocol):
    """Turns sampled chunks into per-step actions; see the module docstring."""

    def init(self, batch: int, chunk_len: int, action_dim: int): ...

    def step(self, exec_state, t: Int[Array, ""], sample_fn: SampleFn
             ) -> tuple[Float[Array, "b a"], object]: ...

    def validate(self, chunk_len: int) -> None: ...


@struct.dataclass
class SynchronousState:
    chunk: Float[Array, "b h a"]  # the chunk being played, normalised, model action width
    index: Int[Array, ""]  # row of `chunk` the next step sends (shared by all episodes)


@struct.dataclass
class SynchronousExecutor:
    """Sample on the current observation every `replan_every` steps; play rows 0..k-1 of it.

    `replan_every` = H plays whole chunks open loop; smaller values react to the state sooner at
    the price of more samples. It cannot exceed the chunk length (there would be no row to play).
    """

    replan_every: int = struct.field(pytree_node=False, default=1)

    def validate(self, chunk_len: int) -> None:
        if not 1 <= self.replan_every <= chunk_len:
            raise ValueError(f"SynchronousExecutor.replan_every={self.replan_every} must lie in "
                             f"[1, chunk_len={chunk_len}] (a chunk has {chunk_len} rows to play)")

    def init(self, batch: int, chunk_len: int, action_dim: int) -> SynchronousState:
        # Step 0 always replans, so the zeros are never played.
        return SynchronousState(chunk=jnp.zeros((batch, chunk_len, action_dim), jnp.float32),
                                index=jnp.zeros((), jnp.int32))

    def step(self, exec_state: SynchronousState, t: Int[Array, ""], sample_fn: SampleFn
             ) -> tuple[Float[Array, "b a"], SynchronousState]:
        replan = t % self.replan_every == 0
        chunk = jax.lax.cond(replan, lambda: sample_fn().astype(exec_state.chunk.dtype),
                             lambda: exec_state.chunk)
        index = jnp.where(replan, 0, exec_state.index)
        action = jax.lax.dynamic_index_in_dim(chunk, index, axis=1, keepdims=False)
        return action, SynchronousState(chunk=chunk, index=(index + 1).astype(jnp.int32))
