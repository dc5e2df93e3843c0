"""Training wrappers: brax's, with an auto-reset that starts a genuinely new episode.

brax's `AutoResetWrapper` swaps in the first state of the run (pipeline state and obs only)
whenever a world is done. For this task that leaves the previous episode's command, upper-body
sinusoids, last action and foot timers in `state.info`, and every episode of a world starts
from the same initial pose. `FreshAutoResetWrapper` instead calls the env's own reset with a
fresh key and takes its pipeline state, obs and every info key the env itself owns; the keys
brax's `EpisodeWrapper` keeps (step count, episode metrics) stay as that wrapper left them.
Resetting costs one kinematics pass per world per step (the env's reset runs no dynamics).

`WorldModelWrapper` is the per-world model randomisation (brax's `randomization_fn(sys, rng)
-> (sys_batch, in_axes)` contract) with the models carried in the worlds' state instead of
closed over: see its docstring for why. Under it, the auto-reset starts each world's new
episode in that world's own model.

brax's env, wrappers and `ppo.train` use this unchanged: pass `wrap_for_training` as
`ppo.train(..., wrap_env_fn=wrap_for_training)`. Plain `brax.envs.wrappers.training.wrap`
works too, with brax's reset and randomisation semantics.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from brax.envs import base as brax_base
from brax.envs.wrappers import training as brax_training
from jaxtyping import Array, Float, Key

State = brax_base.State

_RESET_KEY = "autoreset_rng"
PRE_RESET_OBS = "pre_reset_obs"  # the observation a step produced before any reset replaced it
WORLD_MODEL = "world_model"  # info key: a world's randomised model fields (WorldModelWrapper)
# info key: the run's progress in [0, 1] (a curriculum's clock). The trainer sets it every update;
# an auto-reset keeps it, since it belongs to the run, not to the episode.
CURRICULUM_PROGRESS = "curriculum_progress"


class FreshAutoResetWrapper(brax_base.Wrapper):
    """Resets done worlds with a new episode from the env's own `reset`. Wraps a batched env.

    It also records, in `info["pre_reset_obs"]`, the observation each step produced before a
    reset replaced it: the state a time limit cut off, whose value PPO bootstraps from.
    """

    def __init__(self, env: brax_base.Env):
        super().__init__(env)
        # The info keys the unwrapped env creates; wrappers' keys (steps, metrics) are kept.
        probe = jax.eval_shape(env.unwrapped.reset, jax.random.PRNGKey(0))
        self._env_info_keys = tuple(key for key in probe.info if key != CURRICULUM_PROGRESS)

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
        return self._start_new_episodes(state, state.done)

    def restart(self, state: State) -> State:
        """Every world of `state` begins a new episode, in the model it carries (if any). For
        worlds whose wrapper counters are already at an episode's start, as `reset` leaves
        them: a resumed run replaces `init`'s models with the run's own, then restarts."""
        restarted = self._start_new_episodes(state, jnp.ones_like(state.done))
        return restarted.replace(info={**restarted.info, PRE_RESET_OBS: restarted.obs})

    def _start_new_episodes(self, state: State, done: Float[Array, " worlds"]) -> State:
        """`state` with a new episode in place of each world's where `done`, and the
        observations it had in PRE_RESET_OBS."""
        next_rng, episode_rng = _split_each(state.info[_RESET_KEY])
        fresh = self._new_episodes(state, episode_rng)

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

    def _new_episodes(self, state: State, rng: Key[Array, " worlds"]) -> State:
        if carries_world_models(state):
            # Each world keeps its randomised model: its next episode starts in it, so what
            # the reset observes of the model (the critic's privileged inputs) is that world's.
            return self.env.reset_in_models(rng, state.info[WORLD_MODEL])
        return self.env.reset(rng)


class WorldModelWrapper(brax_base.Wrapper):
    """Vmaps a one-world env over worlds that each step with their own randomised model.

    `randomization_fn(sys, rng=keys) -> (sys_batch, in_axes)` is brax's contract (in_axes: a
    sys-shaped tree, 0 on the fields that vary per world, None elsewhere). brax's
    `DomainRandomizationVmapWrapper` calls it once, when the env is wrapped, and closes over the
    batch: the models become constants of every program built from that env, the same for
    every seed and for every member of a `jax.vmap`-ed sweep. Here `reset` draws them from the
    worlds' keys inside the traced program and each world carries its fields in
    `info["world_model"]`, so the models follow the run's key (seeds and sweep members get their
    own), shard with their worlds over devices and are saved with them in a checkpoint.

    A world keeps its model for the whole run: an auto-reset (`FreshAutoResetWrapper`) keeps
    wrapper-owned info keys and starts the world's next episode in that model
    (`reset_in_models`). Resets and steps alike run with the world's model in place of
    `env.unwrapped.sys`, as brax's wrapper runs them.
    """

    def __init__(self, env: brax_base.Env, randomization_fn: Callable[..., tuple[Any, Any]]):
        super().__init__(env)
        self._randomize = randomization_fn
        self._layout_cache: tuple[list[str | None], Any] | None = None

    def _layout(self) -> tuple[list[str | None], Any]:
        """in_axes cut at the sys tree's prefix: per subtree, its name ("body_mass") where it
        varies per world and None where it is shared, and the treedef of that prefix."""
        if self._layout_cache is None:
            captured = {}

            def probe(keys):  # traced abstractly: nothing is computed
                batch, in_axes = self._randomize(self.env.unwrapped.sys, rng=keys)
                captured["in_axes"] = in_axes
                return batch

            jax.eval_shape(probe, jnp.zeros((1, 2), jnp.uint32))
            with_paths, treedef = jax.tree_util.tree_flatten_with_path(
                captured["in_axes"], is_leaf=lambda axis: axis is None)
            for path, axis in with_paths:
                if axis not in (None, 0):
                    raise ValueError(f"randomization_fn's in_axes must be 0 or None; "
                                     f"{jax.tree_util.keystr(path)} is {axis!r}")
            names = [None if axis is None else jax.tree_util.keystr(path, simple=True,
                                                                    separator="/")
                     for path, axis in with_paths]
            self._layout_cache = (names, treedef)
        return self._layout_cache

    def draw_models(self, rng: Key[Array, " worlds"]) -> dict[str, Any]:
        """The randomised fields of one model per key (worlds axis first), by field name."""
        names, treedef = self._layout()
        batch, _ = self._randomize(self.env.unwrapped.sys, rng=rng)
        return {name: part for name, part in zip(names, treedef.flatten_up_to(batch),
                                                 strict=True) if name is not None}

    def _one_world_sys(self, fields: dict[str, Any]) -> Any:
        """The env's model with one world's randomised fields in place."""
        names, treedef = self._layout()
        shared = treedef.flatten_up_to(self.env.unwrapped.sys)
        return treedef.unflatten([part if name is None else fields[name]
                                  for name, part in zip(names, shared, strict=True)])

    def _in_world(self, fields: dict[str, Any], fn: Callable[..., State], *args: Any) -> State:
        """`fn(*args)` for one world, traced with that world's model as `env.unwrapped.sys`.
        brax's way to give a traced model to an env that reads `self.sys`: swap it in while
        tracing, and put the shared one back whatever happens."""
        unwrapped = self.env.unwrapped
        shared_sys = unwrapped.sys
        world_sys = self._one_world_sys(fields)  # built from the shared model, before the swap
        unwrapped.sys = world_sys
        try:
            return fn(*args)
        finally:
            unwrapped.sys = shared_sys

    def reset(self, rng: Key[Array, " worlds"]) -> State:
        model_rng, episode_rng = _split_each(rng)
        return self.reset_in_models(episode_rng, self.draw_models(model_rng))

    def reset_in_models(self, rng: Key[Array, " worlds"], models: dict[str, Any]) -> State:
        """A new episode per key, each in its world's model (`draw_models`' layout)."""
        state = jax.vmap(lambda fields, key: self._in_world(fields, self.env.reset, key))(
            models, rng)
        return state.replace(info={**state.info, WORLD_MODEL: models})

    def step(self, state: State, action: Float[Array, "worlds act"]) -> State:
        fields = state.info[WORLD_MODEL]
        inner = state.replace(info={k: v for k, v in state.info.items() if k != WORLD_MODEL})
        next_state = jax.vmap(lambda f, s, a: self._in_world(f, self.env.step, s, a))(
            fields, inner, action)
        return next_state.replace(info={**next_state.info, WORLD_MODEL: fields})


def set_curriculum_progress(env_state: State, progress: Float[Array, ""]) -> State:
    """`env_state` with every world's curriculum clock at `progress`; unchanged for an env
    without one (its reset puts no CURRICULUM_PROGRESS in info)."""
    info = getattr(env_state, "info", {})
    if CURRICULUM_PROGRESS not in info:
        return env_state
    clock = jnp.broadcast_to(jnp.asarray(progress, jnp.float32), info[CURRICULUM_PROGRESS].shape)
    return env_state.replace(info={**info, CURRICULUM_PROGRESS: clock})


def carries_world_models(env_state: State) -> bool:
    """Whether these worlds carry their randomised models (`WorldModelWrapper`)."""
    return WORLD_MODEL in getattr(env_state, "info", {})


def _split_each(keys: Array) -> tuple[Array, Array]:
    pairs = jax.vmap(jax.random.split)(keys)  # [B, 2, 2]
    return pairs[:, 0], pairs[:, 1]


def wrap_for_training(
    env: brax_base.Env,
    episode_length: int = 1000,
    action_repeat: int = 1,
    randomization_fn: Callable | None = None,
) -> brax_base.Wrapper:
    """brax's `training.wrap`, with `FreshAutoResetWrapper` in place of brax's auto-reset and
    `WorldModelWrapper` in place of brax's domain-randomisation vmap. `reset` then takes one raw
    key per world, shape [B, 2]."""
    if randomization_fn is None:
        env = brax_training.VmapWrapper(env)
    else:
        env = WorldModelWrapper(env, randomization_fn)
    env = brax_training.EpisodeWrapper(env, episode_length, action_repeat)
    return FreshAutoResetWrapper(env)
