"""System-0's env under jit, through brax's own training wrappers.

MJX compiles cost tens of seconds on a CPU, so one module-scoped fixture compiles the wrapped
reset and step once (2 worlds) and every test reuses them.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers import training

from psi0_jax.configs.envs import get_env_config
from psi0_jax.envs.base import MjxEnv
from psi0_jax.envs.g1 import constants as c
from psi0_jax.envs.g1.interface import ACTOR_FRAME, COMMANDS
from psi0_jax.envs.g1.randomize import CONFIG_FIELDS as RANDOMIZATION_CONFIG_FIELDS
from psi0_jax.envs.g1.randomize import RANDOMIZED_FIELDS, make_randomization_fn, randomize
from psi0_jax.system0 import rewards as rw
from psi0_jax.system0.locomotion import PRIVILEGED_EXTRAS, G1LocomotionEnv

NUM_WORLDS = 2


@pytest.fixture(scope="module")
def env():
    return G1LocomotionEnv(get_env_config("debug"))


@pytest.fixture(scope="module")
def compiled(env):
    wrapped = training.wrap(env, episode_length=env.config.episode_length)
    reset = jax.jit(wrapped.reset)
    step = jax.jit(wrapped.step)
    state = reset(jax.random.split(jax.random.PRNGKey(0), NUM_WORLDS))
    return reset, step, state


@pytest.fixture(scope="module")
def rollout(compiled):
    _, step, state = compiled
    states = [state]
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    for key in keys:
        action = jax.random.uniform(key, (NUM_WORLDS, 15), minval=-1.0, maxval=1.0)
        states.append(step(states[-1], action))
    return states


def _assert_finite(tree):
    for leaf in jax.tree.leaves(tree):
        if jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating):
            assert np.all(np.isfinite(np.asarray(leaf)))


def test_shapes_and_no_nan(env, rollout):
    frame_dim = ACTOR_FRAME.dim
    assert frame_dim == 3 + 3 + 15 + 15 + 15 + 8 + 28 + 28 + 4
    for state in rollout:
        assert state.obs["state"].shape == (NUM_WORLDS, frame_dim * env.config.obs_history)
        assert state.obs["privileged_state"].shape == (NUM_WORLDS, frame_dim + PRIVILEGED_EXTRAS.dim)
        assert state.reward.shape == (NUM_WORLDS,) and state.done.shape == (NUM_WORLDS,)
        _assert_finite((state.obs, state.reward, state.metrics, state.pipeline_state.qpos))
    assert env.action_size == 15
    last = rollout[-1]
    # Three steps of random actions around a crouched stance do not topple the robot.
    assert np.all(np.asarray(last.pipeline_state.qpos[:, 2]) > 0.5)
    assert np.all(np.asarray(last.done) == 0)
    assert np.all(np.asarray(last.info["steps"]) == 3)


def test_metrics_log_every_named_term_and_sum_to_the_reward(rollout):
    last = rollout[-1]
    names = [f"reward/{name}" for name in rw.REWARD_NAMES]
    assert set(names) | {"nonfinite_resets"} == set(last.metrics)
    total = sum(np.asarray(last.metrics[name]) for name in names)
    np.testing.assert_allclose(total, np.asarray(last.reward), rtol=1e-5, atol=1e-6)


def test_history_shifts_by_one_frame(env, rollout):
    before, after = rollout[-2], rollout[-1]
    k, dim = env.config.obs_history, ACTOR_FRAME.dim
    old = np.asarray(before.obs["state"]).reshape(NUM_WORLDS, k, dim)
    new = np.asarray(after.obs["state"]).reshape(NUM_WORLDS, k, dim)
    np.testing.assert_allclose(new[:, :-1], old[:, 1:])
    # The newest frame holds the action just taken.
    np.testing.assert_allclose(new[:, -1, ACTOR_FRAME.slice("last_action")],
                               np.asarray(after.info["last_action"]), atol=1e-6)


def test_nonfinite_world_is_reset_and_counted(compiled, rollout):
    _, step, _ = compiled
    state = rollout[-1]
    data = state.pipeline_state
    broken = state.replace(pipeline_state=data.replace(qvel=data.qvel.at[0].set(jnp.nan)))
    # World 1 also gets a NaN action: it must hold its pose, not poison the physics.
    action = jnp.zeros((NUM_WORLDS, 15)).at[1].set(jnp.nan)
    after = step(broken, action)
    np.testing.assert_array_equal(np.asarray(after.metrics["nonfinite_resets"]), [1.0, 0.0])
    _assert_finite((after.obs, after.reward, after.metrics, after.pipeline_state))
    assert np.asarray(after.done)[0] == 1.0
    assert np.asarray(after.reward)[0] == 0.0
    assert np.asarray(after.pipeline_state.qpos[0, 2]) > 0.5
    # The world keeps running afterwards.
    again = step(after, jnp.zeros((NUM_WORLDS, 15)))
    _assert_finite((again.obs, again.reward, again.pipeline_state))
    np.testing.assert_array_equal(np.asarray(again.metrics["nonfinite_resets"]), [0.0, 0.0])


def test_observation_size_matches_a_traced_reset(env):
    assert env.observation_size == MjxEnv.observation_size.fget(env)


@pytest.mark.slow  # tracing brax's model-vmapped wrapper alone; ours is traced in test_wrappers
def test_brax_wrap_with_domain_randomisation(env):
    keys = jax.random.split(jax.random.PRNGKey(2), NUM_WORLDS)
    randomization_fn = functools.partial(make_randomization_fn(env.config.randomization), rng=keys)
    wrapped = training.wrap(env, episode_length=10, randomization_fn=randomization_fn)
    # Tracing through brax's vmap over models checks in_axes and shapes without a compile.
    state = jax.eval_shape(wrapped.reset, keys)
    after = jax.eval_shape(wrapped.step, state, jax.ShapeDtypeStruct((NUM_WORLDS, 15), jnp.float32))
    assert after.obs["privileged_state"].shape == (NUM_WORLDS, env.critic_obs_size)
    assert after.reward.shape == (NUM_WORLDS,)


def test_randomize_values_and_axes(env):
    config = env.config.randomization
    keys = jax.random.split(jax.random.PRNGKey(3), 5)
    batch, in_axes = randomize(env.mj_model, keys, config)
    assert batch.body_mass.shape == (5, env.mj_model.nbody)
    # The feet on the floor (the legs' self-collision pairs are frictionless, condim 1).
    m = env.mj_model
    floor = c.geom_ids(m, [c.FLOOR_GEOM])[0]
    on_floor = np.flatnonzero((m.pair_geom1 == floor) | (m.pair_geom2 == floor))
    assert len(on_floor) == 8
    friction = np.asarray(batch.pair_friction[:, on_floor, 0])
    assert np.all((friction >= config.friction[0]) & (friction <= config.friction[1]))
    assert np.all(friction == friction[:, :1])  # one value per world
    kp_ratio = np.asarray(batch.actuator_gainprm[:, :, 0]) / env.mj_model.actuator_gainprm[:, 0]
    assert np.all((kp_ratio >= config.kp_scale[0] - 1e-6) & (kp_ratio <= config.kp_scale[1] + 1e-6))
    np.testing.assert_allclose(np.asarray(batch.actuator_biasprm[:, :, 1]),
                               -np.asarray(batch.actuator_gainprm[:, :, 0]), rtol=1e-6)
    for field in RANDOMIZED_FIELDS:
        assert getattr(in_axes, field) == 0
    assert in_axes.geom_size is None


def _perturbed(value):
    if isinstance(value, bool):
        return not value
    if isinstance(value, tuple):
        return tuple(0.8 * v + 0.05 for v in value)
    return value + 1 if isinstance(value, int) else 0.5 * value + 0.1


def test_the_model_draw_reads_exactly_its_config_fields(env):
    """`CONFIG_FIELDS` decides whether a resumed run's saved models are still its own."""
    config = env.config.randomization
    keys = jax.random.split(jax.random.PRNGKey(6), 3)
    fields = lambda cfg: [np.asarray(getattr(randomize(env.mj_model, keys, cfg)[0], name))
                          for name in RANDOMIZED_FIELDS]
    nominal = fields(config)
    for field in dataclasses.fields(config):
        changed = fields(dataclasses.replace(config, **{
            field.name: _perturbed(getattr(config, field.name))}))
        differs = any(not np.array_equal(a, b) for a, b in zip(nominal, changed, strict=True))
        assert differs == (field.name in RANDOMIZATION_CONFIG_FIELDS), field.name


def test_commands_stay_in_range(env):
    cfg = env.config.commands
    keys = jax.random.split(jax.random.PRNGKey(4), 256)
    commands, heading = jax.jit(jax.vmap(env._sample_command, in_axes=(0, None)))(keys, 0.0)
    commands = np.asarray(commands)
    velocity = commands[:, COMMANDS.slice("base_velocity")]
    height = commands[:, COMMANDS.slice("base_height")][:, 0]
    assert np.all((velocity[:, 0] >= cfg.vx[0]) & (velocity[:, 0] <= cfg.vx[1]))
    assert np.all((velocity[:, 1] >= cfg.vy[0]) & (velocity[:, 1] <= cfg.vy[1]))
    assert np.all((height >= cfg.base_height[0]) & (height <= cfg.base_height[1]))
    standing = np.all(velocity == 0.0, axis=1)
    assert 0 < standing.mean() < 0.5  # standing_probability = 0.15
    # The gait rewards and the evaluation's fall breakdown tell standing from moving alike.
    moving = np.asarray(jax.vmap(env.is_moving_command)(commands))
    assert np.all(~moving[standing])
    fast = np.any(np.abs(velocity) > cfg.moving_threshold, axis=1)
    assert fast.mean() > 0.5 and np.all(moving[fast])
    assert np.all(np.asarray(heading)[standing] == 0.0)
    # Heading mode steers the yaw rate toward the target, clipped to the yaw-rate range.
    command = jnp.zeros(8).at[COMMANDS.slice("target_yaw")].set(1.0)
    steered = env._follow_heading(command, jnp.array(1.0), jnp.array(0.0))
    rate = float(steered[COMMANDS.slice("base_velocity")][2])
    assert rate == pytest.approx(min(cfg.heading_gain * 1.0, cfg.yaw_rate[1]))


def test_velocity_commands_start_in_a_fraction_of_their_ranges(env):
    cur, cfg = env.config.curriculum, env.config.commands
    assert float(env.command_scale(jnp.array(0.0))) == pytest.approx(cur.command_start)
    assert float(env.command_scale(jnp.array(cur.ramp_fraction))) == pytest.approx(1.0)
    keys = jax.random.split(jax.random.PRNGKey(4), 256)
    sample = jax.jit(jax.vmap(env._sample_command, in_axes=(0, None, None)))
    start, _ = sample(keys, 0.0, env.command_scale(jnp.array(0.0)))
    full, _ = sample(keys, 0.0, 1.0)
    velocity = COMMANDS.slice("base_velocity")
    # The same draws, shrunk: every velocity lies within command_start of its range.
    np.testing.assert_allclose(np.asarray(start)[:, velocity],
                               cur.command_start * np.asarray(full)[:, velocity], atol=1e-6)
    assert np.abs(np.asarray(full)[:, velocity][:, 2]).max() > cur.command_start * cfg.yaw_rate[1]
    np.testing.assert_array_equal(np.asarray(start)[:, COMMANDS.slice("base_height")],
                                  np.asarray(full)[:, COMMANDS.slice("base_height")])
    # Heading mode steers within the shrunk yaw-rate range too.
    command = jnp.zeros(8).at[COMMANDS.slice("target_yaw")].set(3.0)
    steered = env._follow_heading(command, jnp.array(1.0), jnp.array(0.0), 0.5)
    assert float(steered[velocity][2]) == pytest.approx(0.5 * cfg.yaw_rate[1])


def test_a_push_is_due_when_its_countdown_runs_out(env):
    assert bool(env.push_due({"push_countdown": jnp.array(0)}))
    assert not bool(env.push_due({"push_countdown": jnp.array(3)}))
    quiet = G1LocomotionEnv(dataclasses.replace(env.config, randomization=dataclasses.replace(
        env.config.randomization, push_velocity=0.0)))
    assert not bool(quiet.push_due({"push_countdown": jnp.array(0)}))


def test_upper_body_reference_moves_within_joint_ranges(env):
    params = env._sample_upper_body(jax.random.PRNGKey(5))
    times = jnp.linspace(0.0, 20.0, 101)
    targets = np.asarray(jax.vmap(lambda t: env._upper_body_target(params, t))(times))
    assert targets.shape == (101, len(c.UPPER_BODY_JOINTS_G1_36))
    low, high = env._upper_range[:, 0], env._upper_range[:, 1]
    assert np.all((targets >= low - 1e-6) & (targets <= high + 1e-6))
    # Every joint moves, but the fingers of a hand that holds a shape this episode.
    swinging = np.asarray(params["amplitude"]).sum(axis=-1) > 0
    hand = np.isin(np.array(c.UPPER_BODY_JOINTS_G1_36), c.HAND_JOINTS)
    assert swinging[~hand].all()
    assert np.all(targets.std(axis=0)[swinging] > 0)
    assert np.all(targets.std(axis=0)[~swinging] < 1e-6)
    still = jax.tree.map(jnp.zeros_like, params)
    np.testing.assert_allclose(np.asarray(env._upper_body_target(still, 3.0)),
                               np.clip(env._default_upper, low, high), atol=1e-6)


def test_gait_clock_and_arm_velocities_in_the_frame(env, rollout):
    from psi0_jax.envs import gait

    last = rollout[-1]
    frame = np.asarray(last.obs["privileged_state"])[:, :ACTOR_FRAME.dim]  # the clean frame
    for world in range(NUM_WORLDS):
        info = {"step": last.info["step"][world], "command": last.info["command"][world]}
        want = gait.phase_features(env.gait_phase(info))
        np.testing.assert_allclose(frame[world, ACTOR_FRAME.slice("gait_phase")], want,
                                   atol=1e-5)
    qvel = np.asarray(last.pipeline_state.qvel)[:, env._upper_qvel]
    np.testing.assert_allclose(frame[:, ACTOR_FRAME.slice("upper_body_vel")], qvel, atol=1e-5)
    # A standing command freezes the clock at stance, whatever the time.
    standing = jnp.zeros(8).at[COMMANDS.slice("base_height")].set(0.7)
    for step in (0, 7, 31):
        np.testing.assert_allclose(
            env.gait_phase({"step": jnp.array(step), "command": standing}), [np.pi, np.pi])
    moving = standing.at[COMMANDS.slice("base_velocity")].set(jnp.array([0.5, 0.0, 0.0]))
    assert not np.allclose(env.gait_phase({"step": jnp.array(7), "command": moving}), np.pi)


def test_rewards_are_per_second_but_a_fall_is_a_one_off(env):
    rewards = env.config.rewards
    assert rewards.scale_by_dt
    assert env.reward_scale("tracking_lin_vel") == pytest.approx(
        rewards.tracking_lin_vel * env.dt)
    assert env.reward_scale("termination") == rewards.termination
    # A fall costs more than a second of the best tracking pays.
    best = sum(env.reward_scale(name) for name in ("tracking_lin_vel", "tracking_yaw_rate",
                                                   "base_height", "torso_orientation",
                                                   "feet_phase"))
    assert -env.reward_scale("termination") > best / env.dt


def test_disturbances_ramp_with_the_curriculum(env):
    cur = env.config.curriculum
    assert float(env.disturbance_scale(jnp.array(0.0))) == pytest.approx(cur.disturbance_start)
    assert float(env.disturbance_scale(jnp.array(cur.ramp_fraction))) == pytest.approx(1.0)
    assert float(env.disturbance_scale(jnp.array(1.0))) == pytest.approx(1.0)
    # The arms' swing scales with it; a reset outside training is at full strength.
    params = env._sample_upper_body(jax.random.PRNGKey(5))
    time = jnp.array(1.3)
    wave = np.sum(np.asarray(params["amplitude"]) * np.sin(
        2 * np.pi * np.asarray(params["frequency"]) * 1.3 + np.asarray(params["phase"])), axis=-1)
    low, high = env._upper_range[:, 0], env._upper_range[:, 1]
    offset = np.asarray(params["offset"])
    np.testing.assert_allclose(np.asarray(env._upper_body_target(params, time, 0.5)),
                               np.clip(env._default_upper + 0.5 * (offset + wave), low, high),
                               atol=1e-5)


def test_resets_start_moving_and_off_the_default_pose(rollout):
    first = rollout[0]
    qvel = np.asarray(first.pipeline_state.qvel)
    assert np.all(np.abs(qvel[:, :2]) > 0) and np.all(np.abs(qvel[:, 3:6]) > 0)
    np.testing.assert_array_equal(np.asarray(first.info["curriculum_progress"]), [1.0, 1.0])


def test_reference_pose_squats_to_the_commanded_height(env):
    command = jnp.zeros(8)
    high = np.asarray(env.reference_pose(command.at[COMMANDS.slice("base_height")].set(0.78)))
    low = np.asarray(env.reference_pose(command.at[COMMANDS.slice("base_height")].set(0.60)))
    knees = [c.LOWER_BODY_JOINTS.index(j) for j in c.KNEE_JOINTS]
    np.testing.assert_allclose(high, env._default_lower, atol=0.02)  # standing ~0.778 m
    assert np.all(low[knees] > env._default_lower[knees] + 1.0)  # the 0.60 m squat
    assert np.all(env.action_scales > 0) and env.action_scales.shape == (15,)


def test_fingers_swing_to_their_far_limits_and_arms_a_fraction_of_their_range(env):
    """The tasks close the Dex3 hands into a fist: training must show the actor its fingers at
    both ends of their range, while the arms keep their fraction of a half range."""
    cfg = env.config.upper_body
    keys = jax.random.split(jax.random.PRNGKey(9), 64)
    times = jnp.linspace(0.0, 20.0, 201)
    targets = np.asarray(jax.vmap(lambda key: jax.vmap(
        lambda t: env._upper_body_target(env._sample_upper_body(key), t))(times))(keys))
    low, high = env._upper_range[:, 0], env._upper_range[:, 1]
    default = env._default_upper
    hand = np.isin(np.array(c.UPPER_BODY_JOINTS_G1_36), c.HAND_JOINTS)
    far = np.where(default - low > high - default, low, high)
    reached = np.abs(targets - far).min(axis=(0, 1)) < 0.05 * (high - low)
    assert reached[hand].all(), np.array(c.UPPER_BODY_JOINTS_G1_36)[hand & ~reached]
    swing = np.abs(targets - default).max(axis=(0, 1))
    assert np.all(swing[~hand] <= cfg.amplitude * 0.5 * (high - low)[~hand] + 1e-5)


def test_a_hand_holds_one_random_shape_for_an_episode_about_half_the_time(env):
    """Tasks hold a hand closed or pointing for seconds; training shows held shapes too."""
    keys = jax.random.split(jax.random.PRNGKey(11), 64)
    times = jnp.linspace(0.0, 20.0, 41)
    params = jax.vmap(env._sample_upper_body)(keys)
    targets = np.asarray(jax.vmap(lambda p: jax.vmap(
        lambda t: env._upper_body_target(p, t))(times))(params))  # [episode, time, 28]
    names = np.array(c.UPPER_BODY_JOINTS_G1_36)
    hand = np.isin(names, c.HAND_JOINTS)
    holds = []
    for side in c.SIDES:
        fingers = hand & np.char.startswith(names, side)
        still = targets[:, :, fingers].std(axis=1).max(axis=-1) < 1e-6  # [episode]
        holds.append(still)
        held = targets[still][:, 0][:, fingers]  # each holding episode's shape
        far = env._upper_far[fingers]
        default = env._default_upper[fingers]
        # Each finger somewhere between its default and its far limit, shapes all different.
        low, high = np.minimum(default, far), np.maximum(default, far)
        assert np.all((held >= low - 1e-6) & (held <= high + 1e-6))
        assert len({tuple(np.round(shape, 4)) for shape in held}) == len(held)
    held_fraction = np.mean(holds)
    assert 0.3 < held_fraction < 0.7, held_fraction
    never = G1LocomotionEnv(dataclasses.replace(env.config, upper_body=dataclasses.replace(
        env.config.upper_body, hand_hold_probability=0.0)))
    swing = jax.vmap(never._sample_upper_body)(keys)
    assert np.all(np.asarray(swing["offset"]) == 0)
    assert np.all(np.asarray(swing["amplitude"]).sum(axis=-1) > 0)
