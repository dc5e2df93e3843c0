"""Generalised advantage estimation over a time-major rollout, as one reverse `lax.scan`.

Conventions (time-major, B parallel worlds): row t describes the transition s_t -> s_{t+1}
taken at step t.

- `values[t]` = V(s_t), `bootstrap_value` = V(s_T): the state each world is in after the last step.
- `dones[t]` = 1 when the episode ended at step t, for any reason (the env terminated it or the
  time limit cut it). The next row of that world then belongs to a new episode, so the GAE
  recursion must not reach across it.
- `truncations[t]` = 1 when that end came from the time limit alone. A time limit is not part of
  the task: the world would have gone on, so the TD target still bootstraps,
  r_t + gamma * V(s'_{t+1}), where s'_{t+1} is the state the limit cut off, *not* the auto-reset
  state that sits in the next row. `truncation_values[t]` carries V(s'_{t+1}); the PPO rollout
  gets it by keeping the pre-reset observation (see `psi0_jax.envs.wrappers.FreshAutoResetWrapper`).
  Without it, V(s_t) stands in for V(s'_{t+1}): a one-step-stale guess. (brax's PPO instead
  zeroes the advantage and TD error of truncated steps, which drops them from learning.)
- A true termination (done and not truncated) bootstraps nothing.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float


def compute_gae(
    rewards: Float[Array, "T B"],
    values: Float[Array, "T B"],
    dones: Float[Array, "T B"],
    truncations: Float[Array, "T B"],
    bootstrap_value: Float[Array, " B"],
    gamma: float | Float[Array, ""],
    lam: float | Float[Array, ""],
    *,
    truncation_values: Float[Array, "T B"] | None = None,
) -> tuple[Float[Array, "T B"], Float[Array, "T B"]]:
    """Return `(advantages, returns)`, with `returns = advantages + values` (the value targets).

    `gamma` and `lam` may be traced scalars, so a sweep can vmap over them. Gradients are stopped:
    both outputs are targets, never differentiated through.
    """
    dtype = values.dtype
    truncations = truncations.astype(dtype)
    # A truncation is an episode end even if the caller forgot to raise `dones` with it.
    episode_ends = jnp.maximum(dones.astype(dtype), truncations)
    terminations = episode_ends * (1.0 - truncations)

    # V of the state each transition led to: the next row's value inside an episode...
    next_values = jnp.concatenate([values[1:], bootstrap_value[None]], axis=0)
    # ...but at a time limit the next row is already the reset state, so use the cut-off state.
    cut_off_values = values if truncation_values is None else truncation_values
    next_values = jnp.where(truncations > 0, cut_off_values, next_values)

    deltas = rewards + gamma * (1.0 - terminations) * next_values - values
    # The lambda-return recursion stops at every episode end, terminated or truncated.
    decay = gamma * lam * (1.0 - episode_ends)

    def backward(next_advantage: Float[Array, " B"], step):
        delta, step_decay = step
        advantage = delta + step_decay * next_advantage
        return advantage, advantage

    _, advantages = jax.lax.scan(
        backward, jnp.zeros_like(bootstrap_value), (deltas, decay), reverse=True
    )
    returns = advantages + values
    return jax.lax.stop_gradient(advantages), jax.lax.stop_gradient(returns)
