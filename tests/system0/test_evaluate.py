"""System-0 evaluation: documented keys, seeding, fall counting, hand-computed episode stats,
G1 command measurement on a posed model, frames and MP4 from a tiny model."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import types

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from psi0_jax.envs import render
from psi0_jax.system0.evaluate import (
    COMMAND_DIMS,
    G1CommandTracker,
    evaluate,
    summarize_episodes,
    write_eval,
)
from psi0_jax.system0.toy_envs import PointMassReach

EPISODE_KEYS = ("num_episodes", "episode_length", "seed", "episode/return_mean",
                "episode/return_std", "episode/length_mean", "episode/fall_rate",
                "episode/nonfinite_reset_rate")


def toward_goal(obs):
    """A hand-written controller: push along the goal offset, brake with the velocity."""
    state = obs["state"]
    return jnp.clip(2.0 * state[..., :2] - 0.5 * state[..., 2:], -1.0, 1.0)


def test_evaluate_returns_the_documented_keys_and_is_seeded():
    env = PointMassReach()
    results = evaluate(env, toward_goal, num_episodes=16, seed=3, episode_length=40)
    for key in EPISODE_KEYS + ("reward/proximity", "reward/control", "metric/distance"):
        assert key in results, key
    assert results["num_episodes"] == 16 and results["episode_length"] == 40
    assert results["episode/fall_rate"] == 0.0  # the controller never leaves the arena
    assert results["episode/length_mean"] == 40.0
    assert results["episode/return_mean"] > 0.5 * 40 * 0.5  # mostly near the goal
    again = evaluate(env, toward_goal, num_episodes=16, seed=3, episode_length=40)
    assert again == results
    other = evaluate(env, toward_goal, num_episodes=16, seed=4, episode_length=40)
    assert other["episode/return_mean"] != results["episode/return_mean"]


def test_leaving_the_arena_counts_as_a_fall_and_ends_the_episode():
    env = PointMassReach()
    push_right = lambda obs: jnp.ones(obs["state"].shape[:-1] + (2,))
    results = evaluate(env, push_right, num_episodes=8, seed=0, episode_length=100)
    assert results["episode/fall_rate"] == 1.0
    assert results["episode/length_mean"] < 100


def test_episode_summary_hand_computed():
    # Two worlds, four steps: world 0 ends (falls) at step 1, world 1 lasts the whole episode.
    alive = np.array([[1, 1], [1, 1], [0, 1], [0, 1]], dtype=bool)
    records = {
        "alive": alive,
        "reward": np.array([[1.0, 2.0], [3.0, 2.0], [9.0, 2.0], [9.0, 2.0]]),
        "done": np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [0.0, 0.0]]),
        "metrics": {"reward/a": np.array([[1.0, 2.0], [3.0, 2.0], [9.0, 2.0], [9.0, 2.0]]),
                    "nonfinite_resets": np.zeros((4, 2))},
    }
    results = summarize_episodes(records, episode_length=4, seed=0)
    assert results["episode/return_mean"] == pytest.approx((4.0 + 8.0) / 2)
    assert results["episode/length_mean"] == pytest.approx((2 + 4) / 2)
    assert results["episode/fall_rate"] == 0.5
    assert results["episode/nonfinite_reset_rate"] == 0.0
    assert results["reward/a"] == pytest.approx((1 + 3 + 2 * 4) / 6)  # alive steps only

    diverged = dict(records, metrics={**records["metrics"],
                                      "nonfinite_resets": records["done"]})
    results = summarize_episodes(diverged, episode_length=4, seed=0)
    assert results["episode/fall_rate"] == 0.0 and results["episode/nonfinite_reset_rate"] == 0.5


def test_tracking_errors_hand_computed():
    error = np.zeros((2, 1, 8))
    error[:, 0, COMMAND_DIMS.index("vx")] = [0.1, -0.3]
    error[:, 0, COMMAND_DIMS.index("target_yaw")] = [0.5, 2.0]
    records = {"alive": np.ones((2, 1), bool), "reward": np.zeros((2, 1)),
               "done": np.zeros((2, 1)), "metrics": {}, "command_error": error,
               "heading_mode": np.array([[0.0], [1.0]])}
    still = np.zeros((2, 1, 8))
    still[:, 0, COMMAND_DIMS.index("vx")] = [-0.5, -0.5]  # a 0.5 m/s command, robot at rest
    records["still_error"] = still
    results = summarize_episodes(records, episode_length=2, seed=0)
    assert results["tracking_error/vx"] == pytest.approx(0.2)
    assert results["still_error/vx"] == pytest.approx(0.5)
    assert results["still_error/vy"] == 0.0
    assert results["tracking_rmse/vx"] == pytest.approx(math.sqrt((0.01 + 0.09) / 2))
    assert results["tracking_error/target_yaw"] == pytest.approx(2.0)  # heading-mode step only
    assert results["tracking/heading_mode_fraction"] == pytest.approx(0.5)
    for dim in COMMAND_DIMS:
        assert f"tracking_error/{dim}" in results and f"tracking_rmse/{dim}" in results
        assert f"still_error/{dim}" in results


def test_tracking_gain_is_the_slope_of_measured_on_commanded_velocity():
    # Three steps of one world: yaw-rate commands 0, 0.5, 1.0 met with 0.1, 0.3, 0.5 (slope
    # 0.4); vx commanded 0.5 throughout (no spread: no slope); a dead step does not count.
    commanded = np.array([0.0, 0.5, 1.0, 3.0])
    measured = np.array([0.1, 0.3, 0.5, -7.0])
    yaw, vx = COMMAND_DIMS.index("yaw_rate"), COMMAND_DIMS.index("vx")
    error, still = np.zeros((4, 1, 8)), np.zeros((4, 1, 8))
    error[:, 0, yaw], still[:, 0, yaw] = measured - commanded, -commanded
    still[:, 0, vx] = -0.5
    error[:, 0, vx] = 0.5
    records = {"alive": np.array([[1], [1], [1], [0]], bool), "reward": np.zeros((4, 1)),
               "done": np.zeros((4, 1)), "metrics": {}, "command_error": error,
               "still_error": still, "heading_mode": np.zeros((4, 1))}
    results = summarize_episodes(records, episode_length=4, seed=0)
    assert results["tracking_gain/yaw_rate"] == pytest.approx(0.4)
    assert math.isnan(results["tracking_gain/vx"])
    assert results["tracking_gain/vy"] != results["tracking_gain/vy"]  # no command at all: NaN
    assert "tracking_gain/base_height" not in results


def test_where_falls_happen_hand_computed():
    # Three worlds, four steps: world 0 falls at step 1, 0.5 s after a push, while moving;
    # world 1 falls at step 2 under a standing command, long after its last push; world 2
    # lives throughout, standing for its last two steps.
    alive = np.array([[1, 1, 1], [1, 1, 1], [0, 1, 1], [0, 0, 1]], dtype=bool)
    done = np.zeros((4, 3))
    done[1, 0] = done[2, 1] = 1.0
    inf = np.inf
    records = {
        "alive": alive, "reward": np.zeros((4, 3)), "done": done, "metrics": {},
        "command_error": np.zeros((4, 3, 8)), "heading_mode": np.zeros((4, 3)),
        "since_push": np.array([[0.48, 5.0, inf], [0.5, 5.02, inf], [0.52, 5.04, 0.02],
                                [0.54, 5.06, 0.04]]),
        "moving": np.array([[1, 0, 1], [1, 0, 1], [1, 0, 0], [1, 0, 0]]),
    }
    results = summarize_episodes(records, episode_length=4, seed=0, step_s=0.02)
    assert results["fall/count"] == 2
    assert results["fall/step_median"] == pytest.approx(1.5)
    assert results["fall/within_1s_of_push_fraction"] == pytest.approx(0.5)
    assert results["fall/while_standing_fraction"] == pytest.approx(0.5)
    # 9 alive steps: 4 within a second of a push (world 0 twice, world 2 twice), 5 standing.
    assert results["steps/within_1s_of_push_fraction"] == pytest.approx(4 / 9)
    assert results["steps/standing_fraction"] == pytest.approx(5 / 9)
    # One fall in 4 moving alive steps, one in 5 standing ones, at 0.02 s per step.
    assert results["fall/per_walking_minute"] == pytest.approx(1 / (4 * 0.02 / 60))
    assert results["fall/per_standing_minute"] == pytest.approx(1 / (5 * 0.02 / 60))

    survived = dict(records, done=np.zeros((4, 3)), alive=np.ones((4, 3), bool))
    results = summarize_episodes(survived, episode_length=4, seed=0)
    assert results["fall/count"] == 0 and math.isnan(results["fall/while_standing_fraction"])


def test_g1_tracker_measures_heading_frame_quantities():
    from psi0_jax.configs.envs import G1RobotConfig
    from psi0_jax.envs.g1 import constants as c
    from psi0_jax.envs.g1.model import build_g1_model, default_qpos

    model = build_g1_model(G1RobotConfig(visual_meshes=False))
    tracker = G1CommandTracker.for_env(types.SimpleNamespace(mj_model=model))
    data = mujoco.MjData(model)
    data.qpos[:] = default_qpos(model, G1RobotConfig())
    yaw = 0.7
    root_qpos = int(c.joint_indices(model, [c.ROOT_JOINT], "qpos")[0])
    root_qvel = int(c.joint_indices(model, [c.ROOT_JOINT], "qvel")[0])
    data.qpos[root_qpos + 2] = 0.71
    data.qpos[root_qpos + 3:root_qpos + 7] = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
    # 0.4 m/s along the robot's heading and 0.1 m/s to its left, expressed in the world frame.
    forward, left = np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])
    data.qvel[root_qvel:root_qvel + 2] = 0.4 * forward + 0.1 * left
    data.qvel[root_qvel + 5] = 0.3  # yaw rate (body z is world z when upright)
    mujoco.mj_forward(model, data)
    measured = np.asarray(tracker.measure(data))
    get = lambda dim: measured[COMMAND_DIMS.index(dim)]
    assert get("vx") == pytest.approx(0.4, abs=1e-5)
    assert get("vy") == pytest.approx(0.1, abs=1e-5)
    assert get("yaw_rate") == pytest.approx(0.3, abs=1e-5)
    assert get("base_height") == pytest.approx(0.71, abs=1e-6)
    assert get("target_yaw") == pytest.approx(yaw, abs=1e-5)
    assert abs(get("torso_yaw")) < 1e-4  # the waist is straight in the default pose
    command = jnp.zeros(8).at[COMMAND_DIMS.index("target_yaw")].set(yaw - 2 * np.pi + 0.1)
    error = np.asarray(tracker.error(command, data))
    assert error[COMMAND_DIMS.index("target_yaw")] == pytest.approx(-0.1, abs=1e-5)  # wrapped
    # The standing-still baseline keeps the pose's height and heading but never moves.
    still = np.asarray(tracker.still(data))
    assert [still[COMMAND_DIMS.index(d)] for d in ("vx", "vy", "yaw_rate")] == [0.0, 0.0, 0.0]
    assert still[COMMAND_DIMS.index("base_height")] == pytest.approx(0.71, abs=1e-6)
    assert still[COMMAND_DIMS.index("target_yaw")] == pytest.approx(yaw, abs=1e-5)


def test_write_eval_writes_strict_json(tmp_path):
    path = write_eval(str(tmp_path / "eval.json"), {"a": 1.0, "b": math.nan, "n": 3})
    with open(path) as f:
        text = f.read()
    assert "NaN" not in text
    assert json.loads(text) == {"a": 1.0, "b": None, "n": 3}


# ----------------------------------------------------------------------------------------------
# Rendering
# ----------------------------------------------------------------------------------------------


def test_frames_from_a_tiny_model_show_the_motion():
    model = render.point_mass_model()
    qpos = np.array([[0.0, 0.0, 1.0, 1.0], [1.0, 0.0, 1.0, 1.0], [1.0, 0.0, 1.0, 1.0]])
    camera = {"lookat": (0, 0, 0), "distance": 5.0, "elevation": -90.0, "azimuth": 90.0}
    frames = render.render_frames(model, qpos, width=64, height=48, camera=camera)
    assert frames.shape == (3, 48, 64, 3) and frames.dtype == np.uint8
    assert frames.std() > 0  # not a blank image
    assert np.any(frames[0] != frames[1])  # the mass moved
    np.testing.assert_array_equal(frames[1], frames[2])  # and then it did not
    with pytest.raises(render.RenderError, match="nq=4"):
        render.render_frames(model, qpos[:, :3], width=64, height=48)


def test_shadows_and_reflections_can_be_dropped_and_default_to_the_context():
    # A side view of the point mass: its shadow falls on the floor and the floor mirrors it.
    model = render.point_mass_model()
    qpos = np.array([[0.0, 0.0, 1.0, 1.0]])
    camera = {"lookat": (0, 0, 0), "distance": 3.0, "elevation": -25.0, "azimuth": 90.0}
    with_effects, without, default = (
        render.render_frames(model, qpos, 64, 48, camera, shadows_and_reflections=flag)
        for flag in (True, False, None))
    assert np.any(with_effects != without)
    # The default follows the rasteriser: effects off on Mesa's CPU rasterisers only.
    renderer, _ = render.make_renderer(model, 64, 48)
    software = render.current_context_is_software()
    renderer.close()
    np.testing.assert_array_equal(default, without if software else with_effects)


def test_policy_video_is_an_mp4(tmp_path):
    pytest.importorskip("imageio_ffmpeg")
    path = render.render_policy_video(PointMassReach(), toward_goal, str(tmp_path / "v.mp4"),
                                      seed=0, num_steps=10, width=64, height=48)
    with open(path, "rb") as f:
        header = f.read(12)
    assert header[4:8] == b"ftyp"  # an ISO media file
    assert not os.path.exists(path + ".partial.mp4")
    with pytest.raises(render.RenderError, match="even"):
        render.write_mp4(str(tmp_path / "odd.mp4"), np.zeros((2, 7, 8, 3), np.uint8), fps=10)


def test_undisturbed_switches_off_pushes_noise_and_latency_only():
    from psi0_jax.configs.rl import get_rl_config
    from psi0_jax.system0.evaluate import undisturbed

    base = get_rl_config("debug")
    base = dataclasses.replace(base, g1=dataclasses.replace(
        base.g1, randomization=dataclasses.replace(base.g1.randomization, action_delay_steps=1)))
    quiet = undisturbed(base)
    assert quiet.g1.randomization.push_velocity == 0.0
    assert quiet.g1.randomization.obs_noise_level == 0.0
    assert quiet.g1.randomization.action_delay_steps == 0
    # Everything else (model randomisation ranges, commands, rewards, PPO) is the run's own.
    assert quiet.g1.randomization.friction == base.g1.randomization.friction
    assert quiet.g1.commands == base.g1.commands and quiet.ppo == base.ppo
    quiet.validate()
    with pytest.raises(ValueError, match="point_mass"):
        undisturbed(get_rl_config("point_mass"))


def test_task_physics_is_the_tasks_robot_at_the_runs_control_rate():
    from psi0_jax.configs.rl import get_rl_config
    from psi0_jax.configs.tasks import get_task_config
    from psi0_jax.system0.evaluate import in_task_physics

    run = get_rl_config("g1_locomotion")
    for name, substeps in (("reach", 6), ("debug", 3)):
        task_robot = get_task_config(name).task.robot
        moved = in_task_physics(run, name)
        robot = moved.g1.robot
        assert robot.ctrl_dt == run.g1.robot.ctrl_dt and robot.n_substeps == substeps
        assert robot.physics_dt == pytest.approx(task_robot.physics_dt)  # the task's timestep
        assert dataclasses.replace(robot, ctrl_dt=task_robot.ctrl_dt,
                                   n_substeps=task_robot.n_substeps) == task_robot
        # Only the physics moved: commands, disturbances, rewards and PPO are the run's.
        assert dataclasses.replace(moved.g1, robot=run.g1.robot) == run.g1
        assert dataclasses.replace(moved, g1=run.g1) == run
        moved.validate()
    # 300 Hz physics is 7.5 ticks of a 40 Hz controller.
    odd = dataclasses.replace(run, g1=dataclasses.replace(
        run.g1, robot=dataclasses.replace(run.g1.robot, ctrl_dt=0.025)))
    with pytest.raises(ValueError, match=r"300 Hz.*control rate 40 Hz \(g1.robot.ctrl_dt\)"):
        in_task_physics(odd, "reach")
    with pytest.raises(ValueError, match="point_mass"):
        in_task_physics(get_rl_config("point_mass"), "reach")
