"""Training wrappers: brax's, with an auto-reset that starts a genuinely new episode.

brax's `AutoResetWrapper` swaps in the first state of the run (pipeline state and obs only)
whenever a world is done. For this task that leaves the previous episode's command, upper-body
sinusoids, last action and foot timers in `state.info`, and every episode of a world starts
from the same initial pose. `FreshAutoResetWrapper` instead calls the env's own reset with a
fresh key and takes its pipeline state, obs and every info key the env itself owns; the keys
brax's `EpisodeWrapper` keeps (step count, episode metrics) stay as that wrapper left them.
Resetting costs one kinematics pass per world per step (the env's reset runs no dynamics).

brax's env, wrappers and `ppo.train` use this unchanged: pass `wrap_for_training` as
`ppo.train(..., wrap_env_fn=wrap_for_training)`. Plain `brax.envs.wrappers.training.wrap`
works too, with brax's reset semantics.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from brax.envs import base as brax_base
from brax.envs.wrappers import training as brax_training
from jaxtyping import Array, Float, Key

State = brax_base.State

_RESET_KEY = "autoreset_rng"


class FreshAutoResetWrapper(brax_base.Wrapper):
    """Resets done worlds with a new episode from the env's own `reset`. Wraps a batched env."""

    def __init__(self, env: brax_base.Env):
        super().__init__(env)
        # The info keys the unwrapped env creates; wrappers' keys (steps, metrics) are kept.
        probe = jax.eval_shape(env.unwrapped.reset, jax.random.PRNGKey(0))
        self._env_info_keys = tuple(probe.info)

    def reset(self, rng: Key[Array, " worlds"]) -> State:
        reset_rng, rng = jax.vmap(lambda k: tuple(jax.random.split(k)))(rng)
        state = self.env.reset(rng)
        state.info[_RESET_KEY] = reset_rng
        return state

    def step(self, state: State, action: Float[Array, "worlds act"]) -> State:
        if "steps" in state.info:
            steps = jnp.where(state.done, jnp.zeros_like(state.info["steps"]), state.info["steps"])
            state.info.update(steps=steps)
        state = state.replace(done=jnp.zeros_like(state.done))
        state = self.env.step(state, action)
        next_rng, episode_rng = jax.vmap(lambda k: tuple(jax.random.split(k)))(
            state.info[_RESET_KEY])
        fresh = self.env.reset(episode_rng)
        done = state.done

        def where_done(new, old):
            mask = jnp.reshape(done, done.shape + (1,) * (old.ndim - done.ndim))
            return jnp.where(mask, new, old)

        info = dict(state.info)
        for key in self._env_info_keys:
            info[key] = jax.tree.map(where_done, fresh.info[key], state.info[key])
        info[_RESET_KEY] = next_rng
        return state.replace(
            pipeline_state=jax.tree.map(where_done, fresh.pipeline_state, state.pipeline_state),
            obs=jax.tree.map(where_done, fresh.obs, state.obs),
            info=info,
        )


def wrap_for_training(
    env: brax_base.Env,
    episode_length: int = 1000,
    action_repeat: int = 1,
    randomization_fn: Callable | None = None,
) -> brax_base.Wrapper:
    """brax's `training.wrap`, with `FreshAutoResetWrapper` in place of brax's auto-reset."""
    if randomization_fn is None:
        env = brax_training.VmapWrapper(env)
    else:
        env = brax_training.DomainRandomizationVmapWrapper(env, randomization_fn)
    env = brax_training.EpisodeWrapper(env, episode_length, action_repeat)
    return FreshAutoResetWrapper(env)
