import dataclasses
import shutil

import mujoco
import numpy as np
import pytest

from psi0_jax.configs.base import ConfigError
from psi0_jax.configs.envs import G1RobotConfig
from psi0_jax.envs.g1 import constants as c
from psi0_jax.envs.g1 import model as gm


def _slim_copy(tmp_path):
    """The XML alone, as GPU machines carry it: no mesh files."""
    folder = tmp_path / gm.ASSETS_PACKAGE / gm.G1_SUBDIR
    folder.mkdir(parents=True)
    shutil.copy(gm.g1_assets_dir(search_path=[]) / gm.G1_XML, folder / gm.G1_XML)
    return tmp_path, folder


def test_model_with_meshes(g1_model):
    m = g1_model
    assert m.nmesh > 0
    mesh_geoms = np.flatnonzero(m.geom_type == mujoco.mjtGeom.mjGEOM_MESH)
    assert mesh_geoms.size > 0
    assert m.nu == 43 and m.nq == 7 + 43 and m.nv == 6 + 43
    assert m.opt.timestep == pytest.approx(0.02 / G1RobotConfig().n_substeps)


def test_model_without_meshes(tmp_path, g1_model):
    _, folder = _slim_copy(tmp_path)
    m = gm.build_g1_model(G1RobotConfig(assets_dir=str(folder)))
    assert m.nmesh == 0
    assert not np.any(m.geom_type == mujoco.mjtGeom.mjGEOM_MESH)
    assert (m.nq, m.nv, m.nu, m.npair) == (g1_model.nq, g1_model.nv, g1_model.nu, g1_model.npair)
    np.testing.assert_allclose(m.body_mass, g1_model.body_mass)


def test_assets_dir_honours_search_path(tmp_path):
    root, folder = _slim_copy(tmp_path)
    assert gm.g1_assets_dir(search_path=[str(root)]) == folder
    assert gm.g1_assets_dir(search_path=[str(root / gm.ASSETS_PACKAGE)]) == folder
    with pytest.raises(FileNotFoundError, match="holds no"):
        gm.build_g1_model(G1RobotConfig(assets_dir=str(tmp_path / "empty")))


def test_collisions_come_from_explicit_feet_floor_and_leg_pairs(g1_model):
    m = g1_model
    assert np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)
    floor = c.geom_ids(m, [c.FLOOR_GEOM])[0]
    feet = set(c.geom_ids(m, [n for s in c.SIDES for n in c.foot_collider_names(s, "spheres")]))
    assert m.npair == 8 + len(c.SELF_COLLISION_PAIRS)
    pairs = {frozenset((int(m.pair_geom1[p]), int(m.pair_geom2[p]))) for p in range(m.npair)}
    legs = {frozenset(int(c.geom_ids(m, [c.self_collider_name(part)])[0]) for part in parts)
            for parts in c.SELF_COLLISION_PAIRS}
    assert legs <= pairs
    for pair in pairs - legs:
        assert pair - {floor} <= feet
    hand = c.geom_ids(m, [f"{b}_collider" for b in c.HAND_BODIES])
    assert np.all(m.geom_type[hand] == mujoco.mjtGeom.mjGEOM_CAPSULE)


def test_actuators_are_pd_servos_with_group_gains(g1_model):
    m, cfg = g1_model, G1RobotConfig()
    for group, joints in c.GAIN_GROUPS.items():
        gains = getattr(cfg, group)
        act = c.joint_indices(m, joints, "actuator")
        np.testing.assert_allclose(m.actuator_gainprm[act, 0], gains.kp)
        np.testing.assert_allclose(m.actuator_biasprm[act, 1], -gains.kp)
        np.testing.assert_allclose(m.actuator_biasprm[act, 2], -gains.kd)
    np.testing.assert_allclose(m.actuator_ctrlrange, m.jnt_range[m.actuator_trnid[:, 0]])


def test_box_feet_and_default_pose(g1_model):
    box = gm.build_g1_model(G1RobotConfig(foot_collider="box", visual_meshes=False))
    assert box.npair == 2 + len(c.SELF_COLLISION_PAIRS)  # a box per foot on the floor
    for m, kind in ((g1_model, "spheres"), (box, "box")):
        qpos = gm.default_qpos(m, G1RobotConfig(foot_collider=kind))
        data = mujoco.MjData(m)
        data.qpos[:] = qpos
        mujoco.mj_kinematics(m, data)
        feet = c.geom_ids(m, [n for s in c.SIDES for n in c.foot_collider_names(s, kind)])
        lowest = [gm._geom_lowest_z(m, data, g) for g in feet]
        # The lowest foot point rests on the floor; the pose is symmetric, so both feet do.
        assert min(lowest) == pytest.approx(0.0, abs=1e-6)
        assert min(lowest[: len(feet) // 2]) == pytest.approx(min(lowest[len(feet) // 2:]), abs=1e-4)


def test_robot_stands_under_pd_in_mujoco(g1_model):
    m = g1_model
    qpos = gm.default_qpos(m, G1RobotConfig())
    data = mujoco.MjData(m)
    data.qpos[:] = qpos
    joints = c.ALL_ACTUATED_JOINTS
    data.ctrl[c.joint_indices(m, joints, "actuator")] = qpos[c.joint_indices(m, joints)]
    for _ in range(100):  # 0.5 s
        mujoco.mj_step(m, data)
    assert abs(data.qpos[2] - qpos[2]) < 0.03
    # Both feet report floor contact through their sensors.
    found = data.sensordata[m.sensor_adr[c.sensor_ids(m, c.foot_contact_sensor_names("left", "spheres"))]]
    assert np.all(found >= 1)


def test_invalid_robot_config_is_rejected():
    with pytest.raises(ConfigError, match="robot.foot_collider"):
        gm.build_g1_model(G1RobotConfig(foot_collider="mesh"))


def test_crossed_legs_collide_and_the_standing_pose_does_not(g1_model):
    m = g1_model
    config = G1RobotConfig()
    qpos = gm.default_qpos(m, config)
    data = mujoco.MjData(m)
    found = m.sensor_adr[c.sensor_ids(m, c.self_contact_sensor_names())]
    data.qpos[:] = qpos
    mujoco.mj_forward(m, data)
    assert np.all(data.sensordata[found] == 0)
    # Both hips rolled 0.4 rad inward (adduction: negative on the left, positive on the right):
    # the shins meet.
    data.qpos[c.joint_indices(m, ["left_hip_roll_joint", "right_hip_roll_joint"])] = [-0.4, 0.4]
    mujoco.mj_forward(m, data)
    shins = c.SELF_COLLISION_PAIRS.index(("left_shin", "right_shin"))
    assert data.sensordata[found[shins]] >= 1
    # The capsules are invisible to the camera and weightless: the dynamics are the model's.
    plain = gm.build_g1_model(dataclasses.replace(config, leg_self_collision=False))
    np.testing.assert_array_equal(m.body_mass, plain.body_mass)
    np.testing.assert_array_equal(m.body_inertia, plain.body_inertia)
    colliders = c.geom_ids(m, [c.self_collider_name(f"{side}_{part}") for side in c.SIDES
                               for part in c.SELF_COLLISION_PARTS])
    assert np.all(m.geom_rgba[colliders, 3] == 0)
    assert m.npair == plain.npair + len(c.SELF_COLLISION_PAIRS)
