"""The fresh auto-reset and the per-world models on toy envs (no physics, compiles in moments)
and on the G1 by tracing."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs import base as brax_base
from brax.envs.wrappers import training as brax_training

from psi0_jax.configs.envs import get_env_config
from psi0_jax.envs.g1.randomize import RANDOMIZED_FIELDS, make_randomization_fn
from psi0_jax.envs.wrappers import (
    CURRICULUM_PROGRESS,
    WORLD_MODEL,
    WorldModelWrapper,
    set_curriculum_progress,
    wrap_for_training,
)
from psi0_jax.system0.locomotion import G1LocomotionEnv
from psi0_jax.system0.toy_envs import WorldParameterPointMass, randomize_max_accel


class _CounterEnv(brax_base.Env):
    """x counts up by the action; done once x reaches 3. Each episode draws a random offset."""

    def reset(self, rng):
        offset = jax.random.uniform(rng, ())
        return brax_base.State(pipeline_state=jnp.zeros(()), obs=jnp.zeros(1), reward=jnp.zeros(()),
                               done=jnp.zeros(()), metrics={"x": jnp.zeros(())},
                               info={"offset": offset, "episode_steps": jnp.zeros(())})

    def step(self, state, action):
        x = state.pipeline_state + action[0]
        info = {**state.info, "episode_steps": state.info["episode_steps"] + 1}
        return state.replace(pipeline_state=x, obs=x[None], reward=x, done=(x >= 3).astype(jnp.float32),
                             metrics={"x": x}, info=info)

    @property
    def observation_size(self):
        return 1

    @property
    def action_size(self):
        return 1

    @property
    def backend(self):
        return "none"


def test_done_worlds_start_a_new_episode():
    env = wrap_for_training(_CounterEnv(), episode_length=100)
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), 2))
    offsets = np.asarray(state.info["offset"])
    step = jax.jit(env.step)
    # World 0 moves by 1.5 per step (done at step 2), world 1 by 0.5 (not done by step 3).
    action = jnp.array([[1.5], [0.5]])
    for _ in range(2):
        state = step(state, action)
    np.testing.assert_array_equal(np.asarray(state.done), [1.0, 0.0])
    # The done world is already back at its start, with a new episode's info ...
    np.testing.assert_allclose(np.asarray(state.pipeline_state), [0.0, 1.0])
    np.testing.assert_allclose(np.asarray(state.info["episode_steps"]), [0.0, 2.0])
    assert state.info["offset"][0] != offsets[0] and state.info["offset"][1] == offsets[1]
    # ... while the episode wrapper's bookkeeping survives for the learner to read.
    np.testing.assert_allclose(np.asarray(state.info["episode_metrics"]["sum_reward"]), [4.5, 1.5])
    state = step(state, action)
    np.testing.assert_allclose(np.asarray(state.info["steps"]), [1.0, 3.0])


# Slow: a G1 trace of its own; the randomised sibling below traces the same wrapper around the
# G1 (and checks the same shapes), and the toy envs cover the wrapper without randomisation.
@pytest.mark.slow
def test_g1_env_traces_through_the_training_wrapper():
    env = G1LocomotionEnv(get_env_config("debug"))
    wrapped = wrap_for_training(env, episode_length=10)
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    state = jax.eval_shape(wrapped.reset, keys)
    after = jax.eval_shape(wrapped.step, state, jax.ShapeDtypeStruct((2, 15), jnp.float32))
    assert after.obs["state"].shape == (2, env.actor_obs_size)
    assert jax.tree.structure(after) == jax.tree.structure(state)


def _rollout(wrapped, state, actions):
    step = jax.jit(wrapped.step)
    states = []
    for action in actions:
        state = step(state, action)
        states.append(state)
    return states


def test_world_models_ride_in_the_state_and_step_like_brax_randomisation():
    env = WorldParameterPointMass()
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    ours = WorldModelWrapper(env, randomize_max_accel)
    state = jax.jit(ours.reset)(keys)
    scale = np.asarray(state.info[WORLD_MODEL]["max_accel"])
    assert scale.shape == (4,) and len(np.unique(scale)) == 4
    # Drawn from each world's key: one half of its split for the model, one for the episode.
    model_keys, episode_keys = np.moveaxis(np.asarray(jax.vmap(jax.random.split)(keys)), 1, 0)
    np.testing.assert_allclose(scale, randomize_max_accel(env.sys, model_keys)[0]["max_accel"])

    # The same models, closed over by brax's wrapper, step the same worlds.
    theirs = brax_training.DomainRandomizationVmapWrapper(
        env, functools.partial(randomize_max_accel, rng=model_keys))
    nominal = brax_training.VmapWrapper(env)
    actions = jax.random.uniform(jax.random.PRNGKey(1), (3, 4, 2), minval=-1.0, maxval=1.0)
    theirs_state = jax.jit(theirs.reset)(episode_keys)
    np.testing.assert_array_equal(state.obs["privileged_state"],
                                  theirs_state.obs["privileged_state"])  # resets in the models
    ours_after = _rollout(ours, state, actions)
    theirs_after = _rollout(theirs, theirs_state, actions)
    nominal_after = _rollout(nominal, jax.jit(nominal.reset)(episode_keys), actions)
    for a, b in zip(ours_after, theirs_after, strict=True):
        np.testing.assert_allclose(a.obs["privileged_state"], b.obs["privileged_state"],
                                   rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(a.reward, b.reward, rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(a.info[WORLD_MODEL]["max_accel"], scale)
    # ... and the models act: the nominal model's worlds end elsewhere.
    assert not np.allclose(ours_after[-1].pipeline_state.pos, nominal_after[-1].pipeline_state.pos)
    # Tracing swapped each world's model in and put the env's own back.
    assert not isinstance(env.sys["max_accel"], jax.core.Tracer)
    assert float(env.sys["max_accel"]) == env.max_accel


def test_a_world_keeps_its_model_through_auto_resets():
    env = wrap_for_training(WorldParameterPointMass(), episode_length=3,
                            randomization_fn=randomize_max_accel)
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(2), 4))
    scale = np.asarray(state.info[WORLD_MODEL]["max_accel"])
    goals = np.asarray(state.pipeline_state.goal)
    after = _rollout(env, state, jnp.zeros((4, 4, 2)))[-1]  # 4 steps: every world has reset
    assert not np.allclose(np.asarray(after.pipeline_state.goal), goals)  # new episodes ...
    np.testing.assert_array_equal(after.info[WORLD_MODEL]["max_accel"], scale)  # ... same model


def test_every_episode_starts_in_its_worlds_model():
    env = WorldParameterPointMass()
    wrapped = wrap_for_training(env, episode_length=3, randomization_fn=randomize_max_accel)
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    state = jax.jit(wrapped.reset)(keys)
    scale = np.asarray(state.info[WORLD_MODEL]["max_accel"])
    assert not np.allclose(scale, env.max_accel)
    np.testing.assert_array_equal(state.obs["privileged_state"][:, -1], scale)
    step = jax.jit(wrapped.step)
    for _ in range(3):  # the time limit ends every episode on the third step
        state = step(state, jnp.zeros((4, 2)))
        np.testing.assert_array_equal(state.obs["privileged_state"][:, -1], scale)
    assert np.all(np.asarray(state.done) == 1.0)  # the last obs checked were fresh episodes'
    assert step._cache_size() == 1


def test_in_axes_other_than_zero_are_refused():
    def transposed(sys, rng):
        return {"max_accel": sys["max_accel"] * jnp.ones((1, rng.shape[0]))}, {"max_accel": 1}

    wrapped = WorldModelWrapper(WorldParameterPointMass(), transposed)
    with pytest.raises(ValueError, match=r"in_axes must be 0 or None; \['max_accel'\] is 1"):
        wrapped.reset(jax.random.split(jax.random.PRNGKey(0), 2))


def test_g1_worlds_carry_their_randomised_fields():
    env = G1LocomotionEnv(get_env_config("debug"))
    wrapped = wrap_for_training(env, episode_length=10,
                                randomization_fn=make_randomization_fn(env.config.randomization))
    state = jax.eval_shape(wrapped.reset, jax.random.split(jax.random.PRNGKey(1), 2))
    models = state.info[WORLD_MODEL]
    assert sorted(models) == sorted(RANDOMIZED_FIELDS)
    assert models["body_mass"].shape == (2, env.mj_model.nbody)
    assert models["actuator_gainprm"].shape == (2,) + env.mj_model.actuator_gainprm.shape
    after = jax.eval_shape(wrapped.step, state, jax.ShapeDtypeStruct((2, 15), jnp.float32))
    assert after.obs["state"].shape == (2, env.actor_obs_size)
    assert jax.tree.structure(after) == jax.tree.structure(state)


class _CurriculumCounterEnv(_CounterEnv):
    """_CounterEnv whose reset starts a curriculum clock at 1, as the G1 task's does."""

    def reset(self, rng):
        state = super().reset(rng)
        return state.replace(info={**state.info, CURRICULUM_PROGRESS: jnp.ones(())})


def test_curriculum_progress_survives_auto_reset():
    env = wrap_for_training(_CurriculumCounterEnv(), episode_length=100)
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), 2))
    np.testing.assert_array_equal(np.asarray(state.info[CURRICULUM_PROGRESS]), [1.0, 1.0])
    state = set_curriculum_progress(state, jnp.asarray(0.25))
    step = jax.jit(env.step)
    for _ in range(2):  # world 0 finishes and starts a new episode
        state = step(state, jnp.array([[1.5], [0.5]]))
    np.testing.assert_array_equal(np.asarray(state.done), [1.0, 0.0])
    # The clock belongs to the run: the reset world keeps the trainer's value.
    np.testing.assert_array_equal(np.asarray(state.info[CURRICULUM_PROGRESS]), [0.25, 0.25])
    # An env without a clock is left alone.
    plain = jax.jit(wrap_for_training(_CounterEnv(), 100).reset)(
        jax.random.split(jax.random.PRNGKey(0), 2))
    assert set_curriculum_progress(plain, jnp.asarray(0.5)) is plain
