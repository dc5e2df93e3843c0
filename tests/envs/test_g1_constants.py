import mujoco
import numpy as np
import pytest

from psi0_jax.data.layouts import G1_36
from psi0_jax.envs.g1 import constants as c


def test_group_sizes_and_disjointness():
    assert len(c.LEG_JOINTS) == 12
    assert len(c.WAIST_JOINTS) == 3
    assert len(c.ARM_JOINTS) == 14
    assert len(c.HAND_JOINTS) == 14
    assert len(c.LOWER_BODY_JOINTS) == 15
    assert len(c.UPPER_BODY_JOINTS) == 28
    groups = [c.LEG_JOINTS, c.WAIST_JOINTS, c.ARM_JOINTS, c.HAND_JOINTS]
    everything = [name for group in groups for name in group]
    assert len(set(everything)) == 43
    assert set(c.UPPER_BODY_JOINTS_G1_36) == set(c.UPPER_BODY_JOINTS)
    gain_joints = [j for joints in c.GAIN_GROUPS.values() for j in joints]
    assert sorted(gain_joints) == sorted(everything)


def test_orders_follow_the_documented_conventions():
    assert c.LEG_JOINTS[:6] == (
        "left_hip_pitch_joint", "left_hip_roll_joint", "left_hip_yaw_joint", "left_knee_joint",
        "left_ankle_pitch_joint", "left_ankle_roll_joint")
    assert c.LEG_JOINTS[6].startswith("right_")
    assert c.WAIST_JOINTS == ("waist_yaw_joint", "waist_roll_joint", "waist_pitch_joint")
    assert c.ARM_JOINTS[3] == "left_elbow_joint" and c.ARM_JOINTS[7] == "right_shoulder_pitch_joint"
    # g1_36 puts hands (left, right) before arms (left, right), 7 each.
    layout = G1_36
    for field, joints in (("left_hand", c.LEFT_HAND_JOINTS), ("right_hand", c.RIGHT_HAND_JOINTS),
                          ("left_arm", c.LEFT_ARM_JOINTS), ("right_arm", c.RIGHT_ARM_JOINTS)):
        assert c.UPPER_BODY_JOINTS_G1_36[layout.slice(field)] == joints


def test_every_name_exists_in_the_model(g1_model):
    m = g1_model
    c.joint_ids(m, c.ALL_ACTUATED_JOINTS + (c.ROOT_JOINT,))
    c.body_ids(m, (c.PELVIS_BODY, c.TORSO_BODY) + c.FOOT_BODIES + c.PALM_BODIES + c.HAND_BODIES)
    c.site_ids(m, c.FOOT_SITES + (c.PELVIS_IMU_SITE, c.TORSO_IMU_SITE))
    c.geom_ids(m, (c.FLOOR_GEOM,) + c.foot_collider_names("left", "spheres"))
    c.sensor_ids(m, c.foot_contact_sensor_names("right", "spheres"))
    # The model's hinge joints are exactly the 43 actuated ones, each with one actuator.
    hinges = {m.joint(j).name for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE}
    assert hinges == set(c.ALL_ACTUATED_JOINTS)
    assert m.nu == 43


def test_joint_indices_point_at_the_named_joints(g1_model):
    m = g1_model
    qpos = c.joint_indices(m, c.HAND_JOINTS, "qpos")
    qvel = c.joint_indices(m, c.HAND_JOINTS, "qvel")
    act = c.joint_indices(m, c.HAND_JOINTS, "actuator")
    for name, qa, va, aa in zip(c.HAND_JOINTS, qpos, qvel, act, strict=True):
        joint = m.joint(name)
        assert joint.qposadr[0] == qa and joint.dofadr[0] == va
        assert m.actuator_trnid[aa, 0] == joint.id
    assert len(np.unique(c.joint_indices(m, c.ALL_ACTUATED_JOINTS, "actuator"))) == 43
    with pytest.raises(KeyError, match="no joint named 'nope'"):
        c.joint_indices(m, ["nope"])
    with pytest.raises(ValueError, match="kind"):
        c.joint_indices(m, c.WAIST_JOINTS, "ctrl")
