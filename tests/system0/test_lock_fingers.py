"""System-0 trained with welded fingers (`g1.robot.lock_fingers`) keeps its contract: the same
observation layout and checkpoint assets as on the full model, the fingers reading their
commanded targets, and an evaluation that runs the policy on the full 43-actuator model."""

from __future__ import annotations

import dataclasses
import functools
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers import training

from psi0_jax.configs.rl import RL_CONFIGS, EvalConfig, get_rl_config
from psi0_jax.envs.g1.interface import ACTOR_FRAME
from psi0_jax.envs.g1.randomize import make_randomization_fn, randomize
from psi0_jax.runs.cli import config_from_cli
from psi0_jax.system0 import checkpoint as rl_checkpoint
from psi0_jax.system0.evaluate import evaluate_run, evaluation_model
from psi0_jax.system0.locomotion import G1LocomotionEnv

NUM_WORLDS = 2
STEPS = 3


def _locked(config):
    robot = dataclasses.replace(config.g1.robot, lock_fingers=True)
    return dataclasses.replace(config, g1=dataclasses.replace(config.g1, robot=robot))


@pytest.fixture(scope="module")
def locked_config(debug_rl_config):
    return _locked(debug_rl_config)


@pytest.fixture(scope="module")
def locked_env(locked_config):
    return G1LocomotionEnv(locked_config.g1)


def _finger_slices(env):
    """Indices of the finger entries within one actor frame: (positions, velocities)."""
    fingers = env._addr.upper_locked
    return (ACTOR_FRAME.slice("upper_body_pos").start + fingers,
            ACTOR_FRAME.slice("upper_body_vel").start + fingers)


def test_registry_and_cli_reach_the_option_without_changing_the_defaults():
    base, locked = get_rl_config("g1_locomotion"), get_rl_config("g1_locomotion_locked")
    assert not base.g1.robot.lock_fingers and locked.g1.robot.lock_fingers
    assert dataclasses.replace(_locked(base), name=locked.name) == locked
    from_cli = config_from_cli(RL_CONFIGS, "debug", ["--g1.robot.lock-fingers"])
    assert from_cli.g1.robot.lock_fingers and from_cli.fingers_locked
    # Evaluation goes to the full model unless told otherwise.
    assert not evaluation_model(locked).g1.robot.lock_fingers
    assert evaluation_model(locked, full_model=False) == locked
    kept = dataclasses.replace(locked, evaluation=dataclasses.replace(locked.evaluation,
                                                                      full_model=False))
    assert evaluation_model(kept) == kept
    assert evaluation_model(base) == base


def test_locked_assets_fit_the_full_model(debug_rl_config, debug_locomotion_env, locked_config,
                                          locked_env):
    full = debug_locomotion_env
    assert (full.mj_model.nu - locked_env.mj_model.nu) == 14
    assert locked_env.observation_size == full.observation_size
    assert locked_env.action_size == full.action_size
    locked_assets = rl_checkpoint.make_assets(locked_config, locked_env)
    full_assets = rl_checkpoint.make_assets(debug_rl_config, full)
    # Everything a task or the full-model env checks a checkpoint against is the same.
    for key in ("obs_shapes", "action_size", "actor_frame", "commands", "controlled_joints",
                "default_joint_pos", "default_upper_body_pos", "action_scales",
                "reference_squat_heights", "gait_frequency", "obs_history", "ctrl_dt"):
        assert locked_assets[key] == full_assets[key], key
    assert rl_checkpoint.observation_shapes(full) == locked_assets["obs_shapes"]
    # A resume may not switch the model under a run's saved worlds.
    with pytest.raises(rl_checkpoint.CheckpointError, match="lock_fingers"):
        rl_checkpoint.check_resume_compatible(locked_assets, full_assets, "ckpt")


def test_randomisation_draws_for_the_locked_actuators_only(locked_env):
    batch, _ = randomize(locked_env.mj_model, jax.random.split(jax.random.PRNGKey(0), 3),
                         locked_env.config.randomization)
    assert batch.actuator_gainprm.shape == (3, locked_env.mj_model.nu, 10)
    assert batch.body_mass.shape == (3, locked_env.mj_model.nbody)


@pytest.fixture(scope="module")
def locked_rollout(locked_env):
    """Reset and STEPS steps of 2 randomised worlds of the locked env (one compile)."""
    keys = jax.random.split(jax.random.PRNGKey(2), NUM_WORLDS)
    randomization_fn = functools.partial(make_randomization_fn(locked_env.config.randomization),
                                         rng=keys)
    wrapped = training.wrap(locked_env, episode_length=locked_env.config.episode_length,
                            randomization_fn=randomization_fn)
    step = jax.jit(wrapped.step)
    states = [jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), NUM_WORLDS))]
    for key in jax.random.split(jax.random.PRNGKey(1), STEPS):
        action = jax.random.uniform(key, (NUM_WORLDS, 15), minval=-1.0, maxval=1.0)
        states.append(step(states[-1], action))
    return states


@pytest.mark.slow  # one MJX step compile of the locked env (~60 s on 2 CPU cores)
def test_locked_env_steps_finite_with_fingers_reading_their_targets(locked_env, locked_rollout):
    env = locked_env
    positions, velocities = _finger_slices(env)
    for k, state in enumerate(locked_rollout):
        for leaf in jax.tree.leaves((state.obs, state.reward, state.pipeline_state.qpos,
                                     state.pipeline_state.qvel)):
            assert np.all(np.isfinite(np.asarray(leaf)))
        assert state.obs["state"].shape == (NUM_WORLDS, env.actor_obs_size)
        assert np.all(np.asarray(state.metrics["nonfinite_resets"]) == 0)
        np.testing.assert_array_equal(np.asarray(state.info["step"]), k)
        frame = np.asarray(state.obs["privileged_state"])[:, :ACTOR_FRAME.dim]  # noise-free
        # The targets commanded during the step that led here (the reset pose at rest at k=0).
        time = max(k - 1, 0) * env.dt
        target, rate = jax.vmap(env._upper_body_motion, in_axes=(0, None))(
            state.info["upper_body"], jnp.asarray(time, jnp.float32))
        fingers = env._addr.upper_locked
        np.testing.assert_allclose(frame[:, positions],
                                   np.asarray(target)[:, fingers] - env._default_upper[fingers],
                                   atol=1e-6)
        want_rate = np.zeros_like(rate) if k == 0 else np.asarray(rate)
        np.testing.assert_allclose(frame[:, velocities], want_rate[:, fingers], atol=1e-6)
        if k > 0:
            assert np.abs(frame[:, velocities]).max() > 0  # the fingers do move
    assert np.all(np.asarray(locked_rollout[-1].pipeline_state.qpos[:, 2]) > 0.5)


@pytest.mark.slow  # one MJX reset compile per model (~20 s each on 2 CPU cores)
def test_locked_reset_observes_what_the_full_model_does(debug_locomotion_env, locked_env):
    """At reset the full model's fingers sit at rest on their targets, so both observations
    (actor and critic, noise included) agree to the bit, finger entries too."""
    keys = jax.random.split(jax.random.PRNGKey(4), NUM_WORLDS)
    full = jax.jit(jax.vmap(debug_locomotion_env.reset))(keys)
    locked = jax.jit(jax.vmap(locked_env.reset))(keys)
    for name in ("state", "privileged_state"):
        assert full.obs[name].shape == locked.obs[name].shape
        np.testing.assert_allclose(np.asarray(locked.obs[name]), np.asarray(full.obs[name]),
                                   atol=1e-6)
    positions, _ = _finger_slices(locked_env)
    assert np.abs(np.asarray(full.obs["privileged_state"])[:, positions]).max() > 0


@pytest.mark.slow  # compiles a full-model rollout (~60-90 s on 2 CPU cores)
def test_a_locked_run_is_evaluated_on_the_full_model(locked_config, locked_env, tmp_path):
    from brax.training.acme import running_statistics

    from psi0_jax.runs.checkpoints import Checkpointer
    from psi0_jax.system0.ppo import PPOHParams, TrainState

    config = dataclasses.replace(locked_config, evaluation=EvalConfig(
        num_episodes=2, episode_length=2, render=False))
    assets = rl_checkpoint.make_assets(config, locked_env)
    networks = rl_checkpoint.networks_from_assets(assets)
    obs_spec = rl_checkpoint.obs_spec_from_shapes(assets["obs_shapes"])
    params = networks.init(jax.random.PRNGKey(0),
                           jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), obs_spec))
    stats = jax.tree.map(jnp.asarray,
                         running_statistics.init_state(networks.normalizer_inputs(obs_spec)))
    learner = TrainState(params=params, opt_state=(), obs_stats=stats, env_state=None,
                         hparams=PPOHParams.from_config(config.ppo),
                         key=jax.random.PRNGKey(2), update_step=jnp.zeros((), jnp.int32))
    ckpt = Checkpointer(os.path.join(tmp_path, "checkpoints"))
    rl_checkpoint.save_checkpoint(ckpt, 1, learner, networks.policy_params(params, stats),
                                  assets, with_worlds=False)
    ckpt.close()
    with pytest.raises(ValueError, match="full model"):
        evaluate_run(str(tmp_path), env=locked_env)
    eval_path, _ = evaluate_run(str(tmp_path))
    with open(eval_path) as f:
        results = json.load(f)
    assert results["model"] == "full"
    assert results["episode/length_mean"] > 0
