"""Plain-MuJoCo sim-to-sim (`system0.sim2sim`): the policy reads there what its MJX env gives
it, and the schedule's results are written. A random actor (the suite's debug checkpoint) stands
in for a trained one, so nothing here says whether a policy walks."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from psi0_jax.envs.g1.interface import ACTOR_FRAME
from psi0_jax.system0 import sim2sim


@pytest.fixture(scope="module")
def runner(random_system0_checkpoint):
    return sim2sim.MuJoCoRunner(*random_system0_checkpoint)


def test_the_policy_reads_the_envs_actor_frame_and_its_targets_drive_the_legs(
        runner, random_system0_checkpoint, debug_locomotion_env):
    policy, params, assets = random_system0_checkpoint
    env = debug_locomotion_env
    command = sim2sim.segment_command(sim2sim.Segment("walk", 1.0, vx=0.4), 0.72)
    runner.reset(command)
    for _ in range(3):  # off the reset pose, with a history and a last action
        runner.step(command)
    data, step, last_action = runner.data, runner._step, runner._last_action
    target, action, history = runner._act(
        runner._history, data.qpos.astype(np.float32), data.qvel.astype(np.float32),
        data.xmat.astype(np.float32), jnp.asarray(command), last_action, jnp.asarray(step))
    info = {"command": jnp.asarray(command), "last_action": jnp.asarray(last_action),
            "step": jnp.asarray(step)}
    _, privileged = env._observe(mjx.put_data(env.mj_model, data), info, jax.random.PRNGKey(0))
    frames = np.asarray(history).reshape(assets["obs_history"], ACTOR_FRAME.dim)
    np.testing.assert_allclose(frames[-1], np.asarray(privileged[:ACTOR_FRAME.dim]), atol=1e-4)
    np.testing.assert_allclose(frames[:-1].reshape(-1), runner._history[ACTOR_FRAME.dim:],
                               atol=1e-6)
    expected = env.actions.clip_action(policy(params, {"state": history}))
    np.testing.assert_allclose(np.asarray(target),
                               np.asarray(env.lower_body_target(jnp.asarray(command), expected)),
                               atol=1e-5)
    assert float(np.abs(np.asarray(action)).max()) > 0.1  # a real network's answer
    before = data.qpos.copy()
    runner.step(command)
    assert not np.allclose(runner.data.qpos, before)  # the physics moved


def test_the_schedule_reports_every_segment_until_a_fall(runner, tmp_path, monkeypatch,
                                                         random_system0_checkpoint):
    schedule = (sim2sim.Segment("stand", 0.1), sim2sim.Segment("forward", 0.1, vx=0.5))
    results = sim2sim.run_schedule(runner, schedule)
    assert results["physics_dt"] == pytest.approx(runner.env.dt / runner.env.config.robot.n_substeps)
    names = [segment["name"] for segment in results["segments"]]
    assert names == (["stand"] if results["fell"] else ["stand", "forward"])
    assert results["seconds"] == pytest.approx(0.2, abs=runner.env.dt) or results["fell"]
    for segment in results["segments"]:
        assert {"error/vx", "error/vy", "error/yaw_rate", "height_mean", "steps"} <= set(segment)

    # The CLI writes strict JSON beside a given output folder.
    monkeypatch.setattr(sim2sim, "SCHEDULE", schedule)
    monkeypatch.setattr(sim2sim, "restore_policy", lambda _: random_system0_checkpoint)
    sim2sim.main(["--policy", "unused", "--out", str(tmp_path)])
    with open(tmp_path / "sim2sim.json") as f:
        written = json.load(f)
    assert written["policy"] == "unused" and "segments" in written
