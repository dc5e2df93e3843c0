"""The fresh auto-reset on a toy env (no physics, compiles in moments) and on the G1 by tracing."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs import base as brax_base

from psi0_jax.configs.envs import get_env_config
from psi0_jax.envs.locomotion import G1LocomotionEnv
from psi0_jax.envs.wrappers import wrap_for_training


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


def test_g1_env_traces_through_the_training_wrapper():
    env = G1LocomotionEnv(get_env_config("debug"))
    wrapped = wrap_for_training(env, episode_length=10)
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    state = jax.eval_shape(wrapped.reset, keys)
    after = jax.eval_shape(wrapped.step, state, jax.ShapeDtypeStruct((2, 15), jnp.float32))
    assert after.obs["state"].shape == (2, env.actor_obs_size)
    assert jax.tree.structure(after) == jax.tree.structure(state)
