"""Hand positions from the arm joint angles (envs.g1.hand_kinematics) against MuJoCo's own
forward kinematics: the palm bodies' xpos expressed in the torso link's frame."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from psi0_jax.data.layouts import G1_36
from psi0_jax.envs.g1 import constants as c
from psi0_jax.envs.g1.hand_kinematics import (
    G1_36_ARMS,
    HandKinematics,
    default_hand_kinematics,
    hand_positions,
    hand_positions_of_g1_36,
)


def mujoco_hands_in_torso(mj_model, qpos):
    data = mujoco.MjData(mj_model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(mj_model, data)
    torso = c.body_ids(mj_model, [c.TORSO_BODY])[0]
    palms = c.body_ids(mj_model, c.PALM_BODIES)
    rotation = data.xmat[torso].reshape(3, 3)
    return (data.xpos[palms] - data.xpos[torso]) @ rotation


def random_poses(mj_model, rng, count):
    """Random full-body poses: arms anywhere in their ranges, and the waist and floating
    base moved too, which must not change the hands in the torso frame."""
    arms = c.joint_indices(mj_model, c.LEFT_ARM_JOINTS + c.RIGHT_ARM_JOINTS)
    waist = c.joint_indices(mj_model, c.WAIST_JOINTS)
    ranges = mj_model.jnt_range[c.joint_ids(mj_model, c.LEFT_ARM_JOINTS + c.RIGHT_ARM_JOINTS)]
    for _ in range(count):
        qpos = mj_model.qpos0.copy()
        qpos[arms] = rng.uniform(ranges[:, 0], ranges[:, 1])
        qpos[waist] = rng.uniform(-0.4, 0.4, size=3)
        qpos[:3] = rng.normal(size=3)
        quat = rng.normal(size=4)
        qpos[3:7] = quat / np.linalg.norm(quat)
        yield qpos, qpos[arms]


def test_hand_positions_equal_mujoco_kinematics(g1_model):
    kinematics = HandKinematics.from_model(g1_model)
    rng = np.random.default_rng(0)
    poses = list(random_poses(g1_model, rng, 8))
    expected = np.stack([mujoco_hands_in_torso(g1_model, qpos) for qpos, _ in poses])
    arm_angles = np.stack([angles for _, angles in poses]).astype(np.float32)
    got = np.asarray(hand_positions(kinematics, arm_angles))
    assert got.shape == (8, 2, 3)
    np.testing.assert_allclose(got, expected, atol=1e-5)
    # The poses differ enough that a wrong axis or offset could not pass by luck.
    assert np.ptp(expected, axis=0).min() > 0.05
    # One pose without a batch axis, and from a raw g1_36 state vector.
    np.testing.assert_allclose(np.asarray(hand_positions(kinematics, arm_angles[0])),
                               expected[0], atol=1e-5)
    states = rng.normal(size=(8, G1_36.dim)).astype(np.float32)
    states[:, G1_36_ARMS] = arm_angles
    np.testing.assert_allclose(np.asarray(hand_positions_of_g1_36(kinematics, states)),
                               expected, atol=1e-5)


def test_default_kinematics_is_the_built_models(g1_model):
    default, built = default_hand_kinematics(), HandKinematics.from_model(g1_model)
    for a, b in zip(default.chains, built.chains, strict=True):
        assert a.joint_names == b.joint_names
        np.testing.assert_array_equal(a.link_position, b.link_position)


def test_wrong_width_is_refused():
    with pytest.raises(ValueError, match="14 arm joint angles"):
        hand_positions(default_hand_kinematics(), np.zeros((2, 7), np.float32))
