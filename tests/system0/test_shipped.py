"""Shipped System-0 policies are found by name; anything else must be a directory. The shipped
walking policy, `g1_walk`, carries the evaluations of its own update, walks in a task's physics
on the CPU, and a task refuses it once its observation layout differs from the code's."""

from __future__ import annotations

import copy
import json
import os
import re

import numpy as np
import pytest

from psi0_jax.runs import provenance
from psi0_jax.runs.checkpoints import CheckpointError
from psi0_jax.system0 import checkpoint, sim2sim
from psi0_jax.system0.evaluate import in_task_physics


def test_names_resolve_into_the_shipped_folder_and_unknown_ones_are_refused(tmp_path,
                                                                          monkeypatch):
    (tmp_path / "g1_test").mkdir()
    (tmp_path / ".partial").mkdir()  # half-written exports are not offered
    monkeypatch.setattr(checkpoint, "SHIPPED_POLICIES_DIR", str(tmp_path))
    assert checkpoint.shipped_policies() == ("g1_test",)
    assert checkpoint.policy_path("g1_test") == str(tmp_path / "g1_test")
    run_dir = tmp_path.parent / f"{tmp_path.name}_runs" / "mine"
    run_dir.mkdir(parents=True)
    assert checkpoint.policy_path(str(run_dir)) == str(run_dir)
    with pytest.raises(CheckpointError, match=r"'g1_tset' is neither.*\['g1_test'\]"):
        checkpoint.restore_policy("g1_tset")


def test_git_revision_names_the_commit_or_the_launchers_copy(monkeypatch):
    monkeypatch.delenv(provenance.REVISION_ENV, raising=False)
    revision = provenance.git_revision()
    assert revision == "unknown" or re.fullmatch(r"[0-9a-f]{40}(\+dirty)?", revision)
    monkeypatch.setenv(provenance.REVISION_ENV, "0123abc")
    assert provenance.git_revision() == "0123abc"


# ------------------------------------------------------------------- the shipped walking policy
@pytest.fixture(scope="module")
def g1_walk():
    return checkpoint.restore_policy("g1_walk")


def test_g1_walk_ships_small_with_the_evaluations_of_its_own_update(g1_walk):
    _, _, assets = g1_walk
    assert "g1_walk" in checkpoint.shipped_policies()
    folder = checkpoint.policy_path("g1_walk")
    size = sum(os.path.getsize(os.path.join(root, name))
               for root, _, names in os.walk(folder) for name in names)
    assert size < 5 * 2**20
    assert re.fullmatch(r"[0-9a-f]{40}", assets["git_revision"])
    for name in ("eval.json", "eval_nominal.json", "eval_physics_reach.json"):
        with open(os.path.join(folder, name)) as f:
            record = json.load(f)
        assert record["checkpoint_update"] == assets["checkpoint_step"], name
        assert record["num_episodes"] == 1000 and record["model"] == "full", name


def test_g1_walk_stands_then_walks_5s_in_the_reach_tasks_physics(g1_walk):
    """Plain MuJoCo on the CPU, the reach task's robot (300 Hz, its solver budget and gains)
    stepped at the policy's 50 Hz: 1 s standing, then 4 s at 0.5 m/s forward."""
    policy, params, assets = g1_walk
    config = in_task_physics(checkpoint.config_from_assets(assets, "g1_walk"), "reach")
    runner = sim2sim.MuJoCoRunner(policy, params, assets, config)
    assert runner.env.config.robot.n_substeps == 6
    schedule = (sim2sim.Segment("stand", 1.0), sim2sim.Segment("forward", 4.0, vx=0.5))
    result = sim2sim.run_schedule(runner, schedule)
    assert not result["fell"], result
    stand, forward = result["segments"]
    assert forward["steps"] == 200
    # Standing it stays put; told to walk it goes forward (its heading-frame velocity).
    assert stand["error/vx"] < 0.2 and forward["error/vx"] < 0.45, result


def test_g1_walk_keeps_its_feet_with_both_hands_closed(g1_walk):
    """The fingers of both hands held at their far limits (a grasp) for 2 s of standing and
    2 s of walking: it trained with fingers swinging that far, and does not fall. (Its feet
    drift with the hands closed: the actor reads the finger joints, see docs/experiments.)"""
    policy, params, assets = g1_walk
    config = in_task_physics(checkpoint.config_from_assets(assets, "g1_walk"), "reach")
    probe = sim2sim.MuJoCoRunner(policy, params, assets, config)
    env = probe.env
    low, high = env._upper_range[:, 0], env._upper_range[:, 1]
    far = np.where(np.abs(high) >= np.abs(low), high, low)
    closed = np.where(env._upper_is_hand, far, env._default_upper)
    moved = np.abs(closed - env._default_upper)[env._upper_is_hand]
    assert (moved > 1.0).sum() >= 12  # really closed: all but the thumbs' rotation, by > 1 rad
    runner = sim2sim.MuJoCoRunner(policy, params, assets, config, upper_body=closed)
    schedule = (sim2sim.Segment("stand", 2.0), sim2sim.Segment("forward", 2.0, vx=0.3))
    result = sim2sim.run_schedule(runner, schedule)
    assert not result["fell"], result
    assert [segment["steps"] for segment in result["segments"]] == [100, 100]


def test_a_task_refuses_a_policy_whose_actor_frame_differs_from_the_codes(g1_walk):
    from psi0_jax.configs.tasks import get_task_config
    from psi0_jax.envs.tasks.common import system0_interface
    from psi0_jax.envs.tasks.reach import ReachTask

    _, _, assets = g1_walk
    task = ReachTask(get_task_config("reach").task)
    system0_interface(task, assets)  # the shipped policy fits the task as it is
    reordered = copy.deepcopy(dict(assets))
    frame = [list(field) for field in reordered["actor_frame"]]
    frame[0], frame[1] = frame[1], frame[0]
    reordered["actor_frame"] = frame
    with pytest.raises(ValueError, match="actor_frame"):
        system0_interface(task, reordered)
    longer = copy.deepcopy(dict(assets))
    longer["obs_history"] = int(assets["obs_history"]) + 1
    with pytest.raises(ValueError, match="obs_shapes"):
        system0_interface(task, longer)
