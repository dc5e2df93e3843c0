"""The G1 built with welded finger joints (`robot.lock_fingers`): the same bodies, masses and
colliders, 14 fewer joints and actuators, the fingers where the full model's default pose
puts them. No MJX here: everything is MuJoCo's C model and kinematics."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

from psi0_jax.configs.base import ConfigError
from psi0_jax.configs.envs import G1RobotConfig
from psi0_jax.configs.tasks import get_task_config
from psi0_jax.envs.g1 import constants as c
from psi0_jax.envs.g1 import model as gm

FINGERS = len(c.HAND_JOINTS)


@pytest.fixture(scope="module")
def locked_model():
    return gm.build_g1_model(G1RobotConfig(lock_fingers=True))


def _names(m: mujoco.MjModel, obj: mujoco.mjtObj, count: int) -> list[str]:
    return [mujoco.mj_id2name(m, obj, i) for i in range(count)]


def test_locked_model_drops_only_the_finger_joints_and_actuators(g1_model, locked_model):
    full, locked = g1_model, locked_model
    assert FINGERS == 14
    assert (full.nq - locked.nq, full.nv - locked.nv, full.nu - locked.nu) == (14, 14, 14)
    joints = _names(locked, mujoco.mjtObj.mjOBJ_JOINT, locked.njnt)
    assert not set(joints) & set(c.HAND_JOINTS)
    assert joints == [j for j in _names(full, mujoco.mjtObj.mjOBJ_JOINT, full.njnt)
                      if j not in c.HAND_JOINTS]
    driven = {mujoco.mj_id2name(locked, mujoco.mjtObj.mjOBJ_JOINT, locked.actuator_trnid[a, 0])
              for a in range(locked.nu)}
    assert driven == set(c.ALL_ACTUATED_JOINTS) - set(c.HAND_JOINTS)
    # Every body stays, with its mass and inertia, and so does every collider.
    bodies = _names(full, mujoco.mjtObj.mjOBJ_BODY, full.nbody)
    assert _names(locked, mujoco.mjtObj.mjOBJ_BODY, locked.nbody) == bodies
    np.testing.assert_array_equal(locked.body_mass, full.body_mass)
    assert locked.body_mass.sum() == pytest.approx(full.body_mass.sum(), rel=1e-12)
    np.testing.assert_array_equal(locked.body_inertia, full.body_inertia)
    np.testing.assert_array_equal(locked.body_ipos, full.body_ipos)
    colliders = c.geom_ids(full, [c.hand_collider_name(s, p) for s in c.SIDES
                                  for p in c.HAND_PARTS + (c.PALM_COLLIDER_PART,)])
    np.testing.assert_array_equal(locked.geom_size[colliders], full.geom_size[colliders])
    assert _names(locked, mujoco.mjtObj.mjOBJ_GEOM, locked.ngeom) == _names(
        full, mujoco.mjtObj.mjOBJ_GEOM, full.ngeom)
    assert locked.npair == full.npair


def test_welded_fingers_sit_where_the_full_model_puts_them_at_the_default_pose(g1_model,
                                                                                locked_model):
    full, locked = g1_model, locked_model
    q_full = gm.default_qpos(full, G1RobotConfig())
    q_locked = gm.default_qpos(locked, G1RobotConfig(lock_fingers=True))
    # The stand pose bends the thumbs, so the weld must bake a non-zero angle into the links.
    assert np.abs(q_full[c.joint_indices(full, c.HAND_JOINTS)]).max() > 0.5
    poses = []
    for m, q in ((full, q_full), (locked, q_locked)):
        data = mujoco.MjData(m)
        data.qpos[:] = q
        mujoco.mj_kinematics(m, data)
        hands = c.body_ids(m, c.HAND_BODIES)
        colliders = c.geom_ids(m, [f"{b}_collider" for b in c.HAND_BODIES])
        poses.append((data.xpos[hands], data.xquat[hands], data.geom_xpos[colliders],
                      data.xpos.copy()))
    for got, want in zip(poses[1], poses[0], strict=True):
        np.testing.assert_allclose(got, want, atol=1e-9)


def test_the_model_records_each_welded_joint_and_the_addresses_skip_them(g1_model, locked_model):
    full, locked = g1_model, locked_model
    assert c.locked_joints(full) == {}
    records = c.locked_joints(locked)
    assert list(records) == [j for j in c.UPPER_BODY_JOINTS_G1_36 if j in c.HAND_JOINTS]
    q_full = gm.default_qpos(full, G1RobotConfig())
    q_locked = gm.default_qpos(locked, G1RobotConfig(lock_fingers=True))
    for name, (angle, low, high) in records.items():
        joint = c.joint_ids(full, [name])[0]
        assert angle == pytest.approx(q_full[full.jnt_qposadr[joint]])
        np.testing.assert_allclose([low, high], full.jnt_range[joint])
    # The 28-joint default pose and ranges the env and checkpoints use are the full model's.
    for got, want in zip(gm.upper_body_pose(locked, q_locked), gm.upper_body_pose(full, q_full),
                         strict=True):
        np.testing.assert_allclose(got, want)
    addr_full, addr = c.g1_addresses(full), c.g1_addresses(locked)
    assert not addr_full.fingers_locked and addr.fingers_locked
    np.testing.assert_array_equal(addr_full.upper_present, np.arange(28))
    welded = [c.UPPER_BODY_JOINTS_G1_36[i] for i in addr.upper_locked]
    assert welded == list(records)
    kept = [c.UPPER_BODY_JOINTS_G1_36[i] for i in addr.upper_present]
    np.testing.assert_array_equal(addr.upper_qpos, c.joint_indices(locked, kept))
    np.testing.assert_array_equal(addr.upper_act, c.joint_indices(locked, kept, "actuator"))


def test_tasks_refuse_welded_fingers():
    task = get_task_config("debug").task
    locked = dataclasses.replace(task, robot=dataclasses.replace(task.robot, lock_fingers=True))
    with pytest.raises(ConfigError, match="robot.lock_fingers"):
        locked.validate()
