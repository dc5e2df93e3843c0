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
PRE_RESET_OBS = "pre_reset_obs"  # the observation a step produced before any reset replaced it


class FreshAutoResetWrapper(brax_base.Wrapper):
    """Resets done worlds with a new episode from the env's own `reset`. Wraps a batched env.

    It also records, in `info["pre_reset_obs"]`, the observation each step produced before a
    reset replaced it: the state a time limit cut off, whose value PPO bootstraps from.
    """

    def __init__(self, env: brax_base.Env):
        super().__init__(env)
        # The info keys the unwrapped env creates; wrappers' keys (steps, metrics) are kept.
        probe = jax.eval_shape(env.unwrapped.reset, jax.random.PRNGKey(0))
        self._env_info_keys = tuple(probe.info)

    def reset(self, rng: Key[Array, " worlds"]) -> State:
        reset_rng, rng = _split_each(rng)
        state = self.env.reset(rng)
        info = {**state.info, _RESET_KEY: reset_rng, PRE_RESET_OBS: state.obs}
        return state.replace(info=info)

    def step(self, state: State, action: Float[Array, "worlds act"]) -> State:
        info = dict(state.info)  # never mutate the caller's state
        if "episode_metrics" in info:  # brax's EpisodeWrapper updates this dict in place
            info["episode_metrics"] = dict(info["episode_metrics"])
        if "steps" in info:  # a world that just finished starts counting again
            info["steps"] = jnp.where(state.done > 0, jnp.zeros_like(info["steps"]), info["steps"])
        state = self.env.step(state.replace(done=jnp.zeros_like(state.done), info=info), action)
        next_rng, episode_rng = _split_each(state.info[_RESET_KEY])
        fresh = self.env.reset(episode_rng)
        done = state.done

        def where_done(new, old):
            mask = jnp.reshape(done, done.shape + (1,) * (old.ndim - done.ndim))
            return jnp.where(mask > 0, new, old)

        info = dict(state.info)
        for key in self._env_info_keys:
            info[key] = jax.tree.map(where_done, fresh.info[key], state.info[key])
        info[_RESET_KEY] = next_rng
        info[PRE_RESET_OBS] = state.obs
        return state.replace(
            pipeline_state=jax.tree.map(where_done, fresh.pipeline_state, state.pipeline_state),
            obs=jax.tree.map(where_done, fresh.obs, state.obs),
            info=info,
        )


def _split_each(keys: Array) -> tuple[Array, Array]:
    pairs = jax.vmap(jax.random.split)(keys)  # [B, 2, 2]
    return pairs[:, 0], pairs[:, 1]


def wrap_for_training(
    env: brax_base.Env,
    episode_length: int = 1000,
    action_repeat: int = 1,
    randomization_fn: Callable | None = None,
) -> brax_base.Wrapper:
    """brax's `training.wrap`, with `FreshAutoResetWrapper` in place of brax's auto-reset.
    `reset` then takes one raw key per world, shape [B, 2]."""
    if randomization_fn is None:
        env = brax_training.VmapWrapper(env)
    else:
        env = brax_training.DomainRandomizationVmapWrapper(env, randomization_fn)
    env = brax_training.EpisodeWrapper(env, episode_length, action_repeat)
    return FreshAutoResetWrapper(env)
