"""Each reward term against a value worked out by hand (no physics)."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from psi0_jax.envs.g1.interface import wrap_angle
from psi0_jax.system0 import rewards as rw


def test_tracking_kernels():
    # |(0.5, 0) - (0.3, 0.1)|^2 = 0.04 + 0.01 = 0.05; exp(-0.05 / 0.25) = exp(-0.2)
    assert rw.tracking_lin_vel(jnp.array([0.5, 0.0]), jnp.array([0.3, 0.1]), 0.25) == pytest.approx(
        math.exp(-0.2), rel=1e-6)
    assert rw.tracking_yaw_rate(jnp.array(1.0), jnp.array(0.5), 0.25) == pytest.approx(
        math.exp(-1.0), rel=1e-6)
    assert rw.tracking_base_height(jnp.array(0.7), jnp.array(0.6), 0.01) == pytest.approx(
        math.exp(-1.0), rel=1e-5)
    # Leading batch dims pass through.
    batch = rw.tracking_lin_vel(jnp.zeros((4, 2)), jnp.zeros((4, 2)), 0.25)
    np.testing.assert_allclose(batch, np.ones(4))


def test_torso_orientation_wraps_angles():
    # Yaw error of 2*pi - 0.2 is really -0.2; with roll error 0.1: (0.01 + 0.04) / 0.1 = 0.5
    value = rw.tracking_torso_orientation(jnp.array([0.1, 0.0, math.pi - 0.1]),
                                          jnp.array([0.0, 0.0, -math.pi + 0.1]), 0.1)
    assert value == pytest.approx(math.exp(-0.5), rel=1e-5)
    assert wrap_angle(jnp.array(3 * math.pi / 2)) == pytest.approx(-math.pi / 2)


def test_air_time_clock_and_reward():
    dt = 0.02
    air = jnp.array([0.3, 0.0])
    # Left foot lands after 0.3 s in the air; right foot has been on the ground.
    new_air, first, at_touchdown = rw.update_air_time(air, jnp.array([1.0, 1.0]),
                                                      jnp.array([0.0, 1.0]), dt)
    np.testing.assert_allclose(new_air, [0.0, 0.0])
    np.testing.assert_allclose(first, [1.0, 0.0])
    np.testing.assert_allclose(at_touchdown, [0.32, 0.0], rtol=1e-6)
    # Window (0.2, 0.5): reward = min(0.32 - 0.2, 0.3) = 0.12 when moving; 0 when standing.
    window = (0.2, 0.5)
    assert rw.feet_air_time(at_touchdown, first, window, jnp.array(1.0)) == pytest.approx(0.12)
    assert rw.feet_air_time(at_touchdown, first, window, jnp.array(0.0)) == 0.0
    # A short shuffle (0.1 s) costs 0.1; a 0.9 s hop pays no more than the window's 0.3.
    assert rw.feet_air_time(jnp.array([0.1, 0.9]), jnp.array([1.0, 1.0]), window,
                            jnp.array(1.0)) == pytest.approx(-0.1 + 0.3)
    # A foot in the air keeps counting.
    new_air, first, _ = rw.update_air_time(jnp.array([0.1, 0.0]), jnp.array([0.0, 1.0]),
                                           jnp.array([0.0, 1.0]), dt)
    np.testing.assert_allclose(new_air, [0.12, 0.0], rtol=1e-6)
    np.testing.assert_allclose(first, [0.0, 0.0])


def test_feet_clearance():
    # (0.02 - 0.08)^2 * 1.0 + (0.08 - 0.08)^2 * 2.0 = 0.0036
    value = rw.feet_clearance(jnp.array([0.02, 0.08]), jnp.array([1.0, 2.0]), 0.08)
    assert value == pytest.approx(0.0036, rel=1e-5)


def test_penalties():
    assert rw.upright(jnp.array([0.6, 0.0, -0.8])) == pytest.approx(0.36)
    assert rw.torque(jnp.array([1.0, -2.0, 3.0])) == pytest.approx(14.0)
    assert rw.action_rate(jnp.array([1.0, 0.0]), jnp.array([0.5, -1.0])) == pytest.approx(1.25)
    # Range [-1, 1] with factor 0.5 gives soft limits [-0.5, 0.5]:
    # q = 0.7 is 0.2 beyond, q = -0.6 is 0.1 beyond, q = 0 is inside.
    lower, upper = jnp.array([-1.0, -1.0, -1.0]), jnp.array([1.0, 1.0, 1.0])
    value = rw.joint_limit(jnp.array([0.7, -0.6, 0.0]), lower, upper, 0.5)
    assert value == pytest.approx(0.3, rel=1e-6)
    assert rw.termination(jnp.array(True)) == 1.0 and rw.termination(jnp.array(False)) == 0.0


def test_every_named_term_has_a_scale():
    from psi0_jax.configs.envs import RewardConfig

    for name in rw.REWARD_NAMES:
        assert isinstance(getattr(RewardConfig(), name), float)


def test_feet_phase_slip_and_stand_still():
    # Heights 0.05 and 0.0 against targets 0.08 and 0.0: exp(-0.0009 / 0.01).
    value = rw.feet_phase(jnp.array([0.05, 0.0]), jnp.array([0.08, 0.0]), 0.01)
    assert value == pytest.approx(math.exp(-0.09), rel=1e-5)
    # Only the planted foot's slide counts: 0.3^2 + 0.4^2 = 0.25.
    velocity = jnp.array([[0.3, 0.4], [2.0, 0.0]])
    assert rw.feet_slip(jnp.array([1.0, 0.0]), velocity) == pytest.approx(0.25)
    q, ref = jnp.array([0.1, -0.2]), jnp.zeros(2)
    assert rw.stand_still(q, ref, jnp.array(0.0)) == pytest.approx(0.3)
    assert rw.stand_still(q, ref, jnp.array(1.0)) == 0.0
    # Two of the four leg pairs touch, per world.
    assert np.asarray(rw.self_collision(jnp.array([[0.0, 1.0, 1.0, 0.0],
                                                   [0.0, 0.0, 0.0, 0.0]]))).tolist() == [2.0, 0.0]


def test_hip_deviation_frees_the_roll_only_for_sideways_steps():
    roll, yaw = jnp.array([0.1, -0.2]), jnp.array([0.05, 0.0])
    reference = jnp.array([0.0, -0.1])
    # |0.1| + |-0.1| of roll plus |0.05| + |0.1| of yaw; stepping sideways only the yaw counts.
    assert rw.hip_deviation(roll, yaw, reference, reference, jnp.array(0.0)) == pytest.approx(0.35)
    assert rw.hip_deviation(roll, yaw, reference, reference, jnp.array(1.0)) == pytest.approx(0.15)


def test_gait_clock():
    from psi0_jax.envs import gait

    moving, standing = jnp.array(1.0), jnp.array(0.0)
    phase = gait.gait_phase(jnp.array(0.2), 1.25, moving)  # a quarter cycle in
    np.testing.assert_allclose(phase, [math.pi / 2, -math.pi / 2], atol=1e-5)
    # Left foot mid-swing at the swing height, right foot in stance.
    np.testing.assert_allclose(gait.swing_height_target(phase, 0.08), [0.08, 0.0], atol=1e-6)
    np.testing.assert_allclose(gait.gait_phase(jnp.array(0.2), 1.25, standing),
                               [math.pi, math.pi])
    np.testing.assert_allclose(gait.swing_height_target(jnp.full(2, math.pi), 0.08), 0.0,
                               atol=1e-6)
    features = gait.phase_features(phase)
    np.testing.assert_allclose(features, [0.0, 1.0, 0.0, -1.0], atol=1e-6)
