"""The experiment scripts' model builders (their timings are run by hand, not in tests)."""

from __future__ import annotations

import importlib.util
import json
import pathlib

import mujoco
import numpy as np
import pytest

from psi0_jax.envs.g1 import constants as c

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def physics_cost():
    return _load("physics_cost")


def _joint_qpos(model, qpos, name):
    return qpos[model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)]]


def test_physics_cost_variants_take_away_one_difference_each(physics_cost):
    ours, ours_qpos = physics_cost.our_variant("ours")
    limited = {mujoco.mj_id2name(ours, mujoco.mjtObj.mjOBJ_JOINT, j)
               for j in range(ours.njnt) if ours.jnt_limited[j]}
    assert set(c.UPPER_BODY_JOINTS_G1_36) <= limited

    solver, _ = physics_cost.our_variant("solver3x5")
    assert (solver.opt.iterations, solver.opt.ls_iterations) == (3, 5)
    assert (ours.opt.iterations, ours.opt.ls_iterations) != (3, 5) and solver.nv == ours.nv

    unlimited, _ = physics_cost.our_variant("no_upper_limits")
    for name in c.UPPER_BODY_JOINTS_G1_36:
        joint = mujoco.mj_name2id(unlimited, mujoco.mjtObj.mjOBJ_JOINT, name)
        assert not unlimited.jnt_limited[joint], name
    assert all(unlimited.jnt_limited[mujoco.mj_name2id(unlimited, mujoco.mjtObj.mjOBJ_JOINT, n)]
               for n in c.LOWER_BODY_JOINTS)

    frozen, frozen_qpos = physics_cost.our_variant("frozen_hands")
    assert (ours.nv - frozen.nv, ours.nu - frozen.nu) == (len(c.HAND_JOINTS),) * 2
    assert frozen.nbody == ours.nbody  # the finger links stay, welded to the wrists
    np.testing.assert_allclose(frozen.body_mass.sum(), ours.body_mass.sum())
    # The standing pose carries over joint by joint.
    for name in c.LOWER_BODY_JOINTS + c.ARM_JOINTS:
        assert _joint_qpos(frozen, frozen_qpos, name) == _joint_qpos(ours, ours_qpos, name)
    np.testing.assert_allclose(frozen_qpos[:7], ours_qpos[:7])

    everything, _ = physics_cost.our_variant("all_three")
    assert everything.nv == frozen.nv and everything.opt.iterations == 3


def test_holding_ctrl_targets_each_actuator_joint(physics_cost):
    model, qpos = physics_cost.our_variant("ours")
    ctrl = physics_cost.holding_ctrl(model, qpos)
    assert ctrl.shape == (model.nu,)
    for actuator in range(model.nu):
        joint = model.actuator_trnid[actuator, 0]
        assert ctrl[actuator] == qpos[model.jnt_qposadr[joint]]


def test_compare_runs_tabulates_the_record_nearest_each_step(tmp_path):
    compare = _load("compare_runs")
    run_dirs = []
    for name, kl in (("a", 0.01), ("b", 0.04)):
        run_dir = tmp_path / name
        run_dir.mkdir()
        with open(run_dir / "metrics.jsonl", "w") as f:
            for step in (1, 2, 3):
                record = {"step": step, "env_steps": 100.0 * step, "policy/approx_kl": kl * step,
                          "optim/learning_rate": 3e-4, "policy/entropy": 1.0}
                if step > 1:  # no episode finished in the first update
                    record.update({"episode/return": 10.0 * step, "episode/length": 5.0 * step})
                f.write(json.dumps(record) + "\n")
        run_dirs.append(str(run_dir))
    out = tmp_path / "out"
    table = compare.main([*run_dirs, "--labels", "adaptive", "constant", "--out", str(out),
                          "--at", "190", "1000"])
    assert table["constant"][0]["env_steps"] == 200.0  # nearest to 190
    assert table["constant"][0]["policy/approx_kl"] == pytest.approx(0.08)
    assert table["adaptive"][1]["episode/return"] == 30.0
    assert table["adaptive"][0]["policy/clip_fraction"] is None  # not logged
    xs, ys = compare.curve(compare.read_metrics(str(out / "adaptive.jsonl")), "episode/return")
    assert xs.tolist() == [200.0, 300.0] and ys.tolist() == [20.0, 30.0]
    assert (out / "compare.png").exists() and (out / "compare.json").exists()
    with pytest.raises(SystemExit):
        compare.main([*run_dirs, "--labels", "one", "--out", str(out)])
