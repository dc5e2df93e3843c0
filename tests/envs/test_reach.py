"""The reach task, its success predicate, the scripted expert and the demo recorder.

MJX compiles cost tens of seconds on a CPU, so the fast tests share one compiled program: the
session's batch of expert demonstrations on the debug task (`reach_demos` in tests/conftest.py:
reset, expert and step jitted together; the closed-loop tests train on the same batch), and the
task's interface is checked with `jax.eval_shape`, which traces without compiling. The tests
marked slow compile the task's own vmapped reset and step.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psi0_jax.configs.base import ConfigError
from psi0_jax.configs.envs import G1RobotConfig
from psi0_jax.configs.tasks import (
    TASK_CONFIGS,
    DemoRecordingConfig,
    ReachExpertConfig,
    ReachTaskConfig,
    get_task_config,
)
from psi0_jax.data.episodes import JointEpisode
from psi0_jax.data.layouts import G1_36, G1_LOCOMOTION_COMMANDS, G1_UPPER_BODY
from psi0_jax.envs.g1 import constants as c
from psi0_jax.envs.tasks import (
    INSTRUCTION_TEMPLATES,
    INSTRUCTIONS,
    instruction_hand,
    reach_predicate,
)
from psi0_jax.envs.tasks.reach_expert import demonstrations_to_episodes, pointing_pose

NUM_WORLDS = 2
# The shared demonstrations are one batch of the debug recording; the expert succeeds within
# ~30 of its steps (1 s).
NUM_EPISODES = get_task_config("debug").recording.num_episodes
EPISODE_STEPS = get_task_config("debug").recording.episode_steps


@pytest.fixture(scope="module")
def config():
    return get_task_config("debug")


@pytest.fixture(scope="module")
def task(reach_task):
    return reach_task


@pytest.fixture(scope="module")
def compiled(task):
    reset = jax.jit(jax.vmap(task.reset))
    step = jax.jit(jax.vmap(task.step))
    state = reset(jax.random.split(jax.random.PRNGKey(0), NUM_WORLDS))
    return reset, step, state


@pytest.fixture(scope="module")
def demos(reach_demos):
    return reach_demos


def _hold(state):
    """The action that keeps every target where the last step left it."""
    return state.info["last_action"]


def _assert_finite(tree):
    for leaf in jax.tree.leaves(tree):
        if jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating):
            assert np.all(np.isfinite(np.asarray(leaf)))


# ---------------------------------------------------------------------------- configs
def test_configs_validate_and_reject_bad_fields():
    for name in TASK_CONFIGS.names():
        get_task_config(name)
    debug = get_task_config("debug").task
    assert debug.control_hz == pytest.approx(30.0)
    assert debug.physics_steps_per_system0 * debug.system0_hz == pytest.approx(debug.physics_hz)
    bad = [
        # 30 Hz x 4 substeps = 120 Hz physics: System-0's 50 Hz does not divide it.
        ReachTaskConfig(robot=G1RobotConfig(ctrl_dt=1 / 30, n_substeps=4)),
        ReachTaskConfig(success_radius=0.0),
        ReachTaskConfig(hands=("up",)),
        ReachTaskConfig(target_forward=(0.4, 0.2)),
    ]
    for cfg in bad:
        with pytest.raises(ConfigError):
            cfg.validate()
    with pytest.raises(ConfigError, match="pointing_curl"):
        ReachExpertConfig(pointing_curl=(("index_0", 1.5),)).validate()
    with pytest.raises(ConfigError, match="num_episodes"):
        DemoRecordingConfig(num_episodes=0).validate()
    with pytest.raises(KeyError, match="debug"):
        TASK_CONFIGS.get("debgu")


# ---------------------------------------------------------------------------- instructions
def test_instructions_name_their_hand():
    assert len(INSTRUCTIONS) == len(c.SIDES) * len(INSTRUCTION_TEMPLATES)
    for instruction_id, text in enumerate(INSTRUCTIONS):
        side = instruction_hand(instruction_id)
        other = next(s for s in c.SIDES if s != side)
        assert side in text.split() and other not in text.split(), text
    assert len(set(INSTRUCTIONS)) == len(INSTRUCTIONS)


# ---------------------------------------------------------------------------- predicate
def test_predicate_on_arrays():
    radius, hold = 0.04, 3
    target = jnp.array([0.3, 0.2, 1.0])
    on = target + jnp.array([0.01, -0.01, 0.0])
    off = target + jnp.array([0.0, 0.0, 0.05])
    count, no = jnp.zeros((), jnp.int32), jnp.zeros((), bool)
    successes = []
    for _ in range(hold):
        count, success = reach_predicate(on, target, count, no, radius, hold)
        successes.append(bool(success))
    assert successes == [False, False, True] and int(count) == hold
    # Leaving the sphere resets the count; so does a fall, even on the target.
    count_off, success_off = reach_predicate(off, target, count, no, radius, hold)
    assert int(count_off) == 0 and not bool(success_off)
    count_fell, success_fell = reach_predicate(on, target, count, jnp.ones((), bool), radius,
                                               hold)
    assert int(count_fell) == 0 and not bool(success_fell)
    # Broadcasts over a batch of worlds.
    tips = jnp.stack([on, off])
    counts, success = reach_predicate(tips, target, jnp.full(2, hold - 1), jnp.zeros(2, bool),
                                      radius, hold)
    np.testing.assert_array_equal(np.asarray(counts), [hold, 0])
    np.testing.assert_array_equal(np.asarray(success), [True, False])


# ---------------------------------------------------------------------------- task under jit
@pytest.mark.slow
def test_reset_and_step_under_jit(task, compiled):
    _, step, state = compiled
    assert task.action_size == G1_36.dim == 36
    assert task.observation_size == {"state": (36,), "target": (3,)}
    states = [state]
    for _ in range(3):
        states.append(step(states[-1], _hold(states[-1])))
    for s in states:
        assert s.obs["state"].shape == (NUM_WORLDS, 36)
        assert s.obs["target"].shape == (NUM_WORLDS, 3)
        assert s.reward.shape == (NUM_WORLDS,) and s.done.shape == (NUM_WORLDS,)
        assert s.info["lower_body_state"] == ((),)  # the stance keeps no state
        _assert_finite((s.obs, s.reward, s.metrics, s.pipeline_state.qpos))
    last = states[-1]
    assert np.all(np.asarray(last.done) == 0) and not np.any(np.asarray(last.info["fallen"]))
    assert np.all(np.asarray(last.info["physics_step"]) == 3 * task.config.robot.n_substeps)
    assert np.all(np.asarray(last.metrics["nonfinite_resets"]) == 0)
    # Proprioception: the upper body is the g1_36 order of joint positions, the height the
    # pelvis height, and the yaw slot the heading (zero: no random initial yaw in debug).
    data = last.pipeline_state
    upper_qpos = c.joint_indices(task.mj_model, c.UPPER_BODY_JOINTS_G1_36, "qpos")
    np.testing.assert_allclose(np.asarray(last.obs["state"][:, G1_UPPER_BODY]),
                               np.asarray(data.qpos[:, upper_qpos]), atol=1e-6)
    height = np.asarray(last.obs["state"][:, G1_36.slice("base_height")])[:, 0]
    assert np.all((height > 0.7) & (height < 0.8))
    np.testing.assert_allclose(np.asarray(last.obs["state"][:, G1_36.slice("target_yaw")]), 0.0,
                               atol=0.05)


def test_interface_shapes(task):
    """reset and step traced abstractly: the documented observation, info and metric shapes."""
    state = jax.eval_shape(task.reset, jax.random.PRNGKey(0))
    state = jax.eval_shape(task.step, state, jax.ShapeDtypeStruct((G1_36.dim,), jnp.float32))
    assert {k: v.shape for k, v in state.obs.items()} == {"state": (36,), "target": (3,)}
    assert state.reward.shape == () and state.done.shape == ()
    assert state.info["target_world"].shape == (3,)
    assert state.info["last_action"].shape == (G1_36.dim,)
    assert state.info["lower_body_state"] == ((),)  # the stance keeps no state
    assert state.info["lower_target"].shape == (len(c.LOWER_BODY_JOINTS),)
    assert set(state.metrics) == {"distance", "success", "nonfinite_resets"}


def test_targets_lie_in_reach_on_the_chosen_side(demos, config):
    cfg = config.task
    target = demos["target_robot"]  # at reset, relative to the pelvis, heading axes
    hand = demos["hand"]
    assert set(hand.tolist()) == {0, 1}
    outward = np.where(hand == 0, target[:, 1], -target[:, 1])
    for values, (low, high) in ((target[:, 0], cfg.target_forward), (outward, cfg.target_outward),
                                (target[:, 2], cfg.target_height)):
        assert np.all((values >= low - 1e-5) & (values <= high + 1e-5))
    assert [instruction_hand(i) for i in demos["instruction_id"]] == [c.SIDES[h] for h in hand]


def test_predicate_in_sim_matches_a_replay_of_the_recorded_distances(demos, config):
    """The success the simulation latched is the pure predicate run over the fingertip
    distances it recorded: false while the hand is away, true after the hold."""
    cfg = config.task
    for distance, success_step in zip(demos["distance"], demos["success_step"], strict=True):
        count, first = jnp.zeros((), jnp.int32), EPISODE_STEPS
        target = jnp.zeros(3)
        for t, d in enumerate(distance):
            tip = target.at[0].set(float(d))
            count, success = reach_predicate(tip, target, count, jnp.zeros((), bool),
                                             cfg.success_radius, cfg.success_hold_steps)
            if bool(success):
                first = t
                break
        assert first == int(success_step)
        assert distance[0] > cfg.success_radius  # every episode starts with the hand away


@pytest.mark.slow
def test_predicate_in_sim(task, compiled):
    """World 0's target is moved onto its fingertip, world 1's stays out of reach: holding
    still, only world 0 succeeds, after exactly success_hold_steps steps."""
    _, step, state = compiled
    hold = task.config.success_hold_steps
    state = step(state, _hold(state))  # let the arms settle a step
    tips = jax.vmap(task.fingertip_pos)(state.pipeline_state, state.info["hand"])
    target = state.info["target_world"].at[0].set(tips[0])
    state = state.replace(info=dict(state.info, target_world=target))
    successes = []
    for _ in range(hold):
        state = step(state, _hold(state))
        successes.append(np.asarray(state.info["success"]).tolist())
    assert [s[0] for s in successes] == [False] * (hold - 1) + [True]
    assert not any(s[1] for s in successes)
    distance = np.asarray(state.metrics["distance"])
    assert distance[0] < task.config.success_radius < distance[1]


# ---------------------------------------------------------------------------- expert demos
def test_pointing_pose_extends_the_index_and_curls_the_middle(task):
    pose = pointing_pose(task, ReachExpertConfig())
    for side, joints in enumerate((c.LEFT_HAND_JOINTS, c.RIGHT_HAND_JOINTS)):
        by_name = dict(zip(joints, pose[side], strict=True))
        for name, value in by_name.items():
            if "_index_" in name:
                assert value == 0.0
            if "_middle_" in name:
                assert abs(value) > 1.0
    # Mirror images: the right hand's curl is the left's with the sign flipped.
    np.testing.assert_allclose(pose[0], -pose[1], atol=0.4)


def test_expert_demonstrations_succeed(demos, config):
    success = demos["success"]
    assert success.shape == (NUM_EPISODES,)
    assert success.mean() >= 0.875, (success, demos["success_step"])
    assert not demos["fell"].any() and demos["nonfinite_resets"].sum() == 0
    # A successful episode ends with the fingertip on the target.
    assert np.all(demos["distance"][success, -1] < config.task.success_radius)
    assert np.all(demos["success_step"][success] < EPISODE_STEPS)
    assert np.all(demos["success_step"][~success] == EPISODE_STEPS)


def test_demonstrations_layout_and_instructions(demos, task):
    assert demos["states"].shape == (NUM_EPISODES, EPISODE_STEPS, G1_36.dim)
    assert demos["actions"].shape == (NUM_EPISODES, EPISODE_STEPS, G1_36.dim)
    assert np.isfinite(demos["states"]).all() and np.isfinite(demos["actions"]).all()
    assert demos["target_robot"].shape == (NUM_EPISODES, 3)
    assert demos["fps"] == pytest.approx(30.0) and demos["layout"] == "g1_36"
    assert len(demos["instructions"]) == NUM_EPISODES
    for text, hand in zip(demos["instructions"], demos["hand"], strict=True):
        assert c.SIDES[hand] in text.split() and text in INSTRUCTIONS
    # The chosen arm moves toward the target; the other arm stays near its default pose.
    upper = list(c.UPPER_BODY_JOINTS_G1_36)
    for episode in range(NUM_EPISODES):
        side = c.SIDES[demos["hand"][episode]]
        other = next(s for s in c.SIDES if s != side)
        moved = [upper.index(j) for j in c.ARM_JOINTS if j.startswith(side)]
        still = [upper.index(j) for j in c.ARM_JOINTS if j.startswith(other)]
        states = demos["states"][episode]
        assert np.abs(states[-1, moved] - states[0, moved]).max() > 0.2
        assert np.abs(states[-1, still] - task.default_upper[still]).max() < 0.1
        # The commands ask to stand still at the nominal height.
        commands = demos["actions"][episode, :, G1_LOCOMOTION_COMMANDS]
        np.testing.assert_allclose(commands[:, 4:7], 0.0)
        np.testing.assert_allclose(commands[:, 3], task.default_height, atol=1e-6)


def test_demonstrations_become_joint_episodes(demos):
    recording = DemoRecordingConfig(hold_after_success=4)
    episodes = demonstrations_to_episodes(demos, recording)
    kept = np.flatnonzero(demos["success"])
    assert len(episodes) == len(kept)
    for episode, index in zip(episodes, kept, strict=True):
        assert isinstance(episode, JointEpisode)
        assert episode.layout == "g1_36" and episode.fps == pytest.approx(30.0)
        assert episode.instruction == demos["instructions"][index]
        expected = min(EPISODE_STEPS, int(demos["success_step"][index]) + 1 + 4)
        assert episode.num_frames == expected
        np.testing.assert_array_equal(episode.actions, demos["actions"][index, :expected])
        assert episode.path.endswith(f"episode_index={index}")
    untrimmed = demonstrations_to_episodes(
        demos, dataclasses.replace(recording, trim_after_success=False, only_successful=False))
    assert len(untrimmed) == NUM_EPISODES
    assert all(e.num_frames == EPISODE_STEPS for e in untrimmed)
