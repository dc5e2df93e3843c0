"""The arm kinematics the scripted experts share: damped-least-squares IK on a kinematic
reference pose, gravity compensation of the arm PD targets, hand poses, and the g1_36 action.

Why a *reference* pose: the IK runs on the model posed at the arm configuration the expert
last asked for (carried by the previous action, state.info["last_action"], so an expert stays
a pure function of state), not at the measured arm. The arms' PD (kp 40, kd 1) is lightly
damped and lags a control step or more; an IK chasing the measured site overshoots by several
centimetres, while one moving the reference glides in, and gravity compensation (each joint's
bias force / kp added to its target) makes the measured arm hold the reference instead of
sagging under its weight.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int
from mujoco import mjx

from psi0_jax.data.layouts import G1_36, G1_LOCOMOTION_COMMANDS, G1_UPPER_BODY
from psi0_jax.envs.base import State
from psi0_jax.envs.g1 import constants as c
from psi0_jax.envs.tasks.common import (
    ARM_JOINTS_BY_SIDE,
    HAND_JOINTS_BY_SIDE,
    G1ManipulationTask,
)

ExpertPolicy = Callable[[State], Float[Array, "36"]]
# (axis [3], normal [3], damping): a secondary orientation task for `ArmIK.step`.
AxisTask = tuple[Float[Array, "3"], Float[Array, "3"], float]


def curl_pose(task: G1ManipulationTask, curl: Sequence[tuple[str, float]]) -> np.ndarray:
    """Per side, the 7 hand joint targets [2, 7] (HAND_JOINTS order) of a hand shape given as,
    per joint part, the fraction of the way from 0 to the end of its range farthest from 0."""
    m = task.mj_model
    fractions = dict(curl)
    poses = []
    for side, joints in zip(c.SIDES, HAND_JOINTS_BY_SIDE, strict=True):
        joint_range = m.jnt_range[c.joint_ids(m, joints)]
        # The end of each range farthest from 0 is the curling direction on either hand
        # (the two hands' ranges mirror each other in sign).
        far = np.where(np.abs(joint_range[:, 1]) >= np.abs(joint_range[:, 0]),
                       joint_range[:, 1], joint_range[:, 0])
        parts = [name.removeprefix(f"{side}_hand_").removesuffix("_joint") for name in joints]
        poses.append(np.asarray([fractions[part] for part in parts]) * far)
    return np.stack(poses).astype(np.float32)


class ArmIK:
    """Resolved-rate IK of either arm's 7 joints, steering one site per hand.

    sites: per side (left, right), the site whose world position the IK moves.
    damping: the damped-least-squares lambda (m), dq = J^T (J J^T + lambda^2 I)^-1 e.
    """

    def __init__(self, task: G1ManipulationTask, sites: Sequence[int], damping: float,
                 gravity_compensation: bool = True):
        m = task.mj_model
        self._sys = task.sys
        upper = list(c.UPPER_BODY_JOINTS_G1_36)
        # Where each side's arm and hand joints sit inside the 28 upper-body targets (by name).
        self.arm_slots = jnp.asarray([[upper.index(j) for j in joints]
                                      for joints in ARM_JOINTS_BY_SIDE])
        self.hand_slots = jnp.asarray([[upper.index(j) for j in joints]
                                       for joints in HAND_JOINTS_BY_SIDE])
        self._arm_qpos, self._arm_qvel = jnp.asarray(task.arm_qpos), jnp.asarray(task.arm_qvel)
        self._arm_kp = jnp.asarray(np.stack([
            m.actuator_gainprm[c.joint_indices(m, joints, "actuator"), 0]
            for joints in ARM_JOINTS_BY_SIDE]), dtype=jnp.float32)
        self.arm_range = jnp.asarray(np.stack([m.jnt_range[c.joint_ids(m, joints)]
                                               for joints in ARM_JOINTS_BY_SIDE]),
                                     dtype=jnp.float32)  # [2, 7, 2]
        self.default_upper = jnp.asarray(task.default_upper)
        self.default_arms = self.default_upper[self.arm_slots]  # [2, 7]
        self.default_hands = self.default_upper[self.hand_slots]  # [2, 7]
        sites = np.asarray(sites, dtype=np.int32)
        self._sites = jnp.asarray(sites)
        self._bodies = jnp.asarray(m.site_bodyid[sites].astype(np.int32))
        self._damping = damping ** 2 * jnp.eye(3)
        self._gravity_compensation = gravity_compensation
        self._sides = jnp.arange(len(c.SIDES))

    def gravity_offset(self, data: mjx.Data) -> Float[Array, "2 7"]:
        """Per arm joint, the target offset at which the PD's force balances the bias force."""
        if not self._gravity_compensation:
            return jnp.zeros_like(self.default_arms)
        return data.qfrc_bias[self._arm_qvel] / self._arm_kp

    def last_reference(self, state: State, hand: Int[Array, ""],
                       offset: Float[Array, "2 7"]) -> Float[Array, "7"]:
        """The chosen arm's reference: what the last action asked for, less its gravity offset
        (re-read now: it changes little in one step, and the IK corrects what it does change)."""
        return state.info["last_action"][G1_UPPER_BODY][self.arm_slots[hand]] - offset[hand]

    def pose(self, data: mjx.Data, hand: Int[Array, ""], reference: Float[Array, "7"]
             ) -> tuple[mjx.Data, Float[Array, "3"]]:
        """The kinematic model with the arm at `reference` (one kinematics + centre-of-mass
        pass), and the steered site's position there."""
        posed = data.replace(qpos=data.qpos.at[self._arm_qpos[hand]].set(reference))
        posed = mjx.com_pos(self._sys, mjx.kinematics(self._sys, posed))
        return posed, posed.site_xpos[self._sites[hand]]

    def step(self, posed: mjx.Data, site_pos: Float[Array, "3"], hand: Int[Array, ""],
             reference: Float[Array, "7"], target: Float[Array, "3"], gain: float | Array,
             max_step: float | Array, axis_task: AxisTask | None = None) -> Float[Array, "7"]:
        """One damped-least-squares step of the reference toward `target`: far away the site
        moves `max_step`, close it closes `gain` of the gap (an exponential landing).

        `axis_task` (axis, normal, damping) adds a secondary task in the position task's null
        space (the arm has 7 joints, the position 3): turn the steered body's `axis` (world, at
        the reference pose) toward perpendicular to `normal`, closing `gain` of axis . normal
        per step, damped by `damping` (rad). Secondary, so it never pulls the site off target.
        """
        error = target - site_pos
        norm = jnp.linalg.norm(error)
        error = error * jnp.minimum(gain, max_step / jnp.maximum(norm, 1e-9))
        jacp, jacr = mjx.jac(self._sys, posed, site_pos, self._bodies[hand])  # [nv, 3] each
        jac = jacp[self._arm_qvel[hand]].T  # [3, 7]
        if axis_task is None:
            return reference + jac.T @ jnp.linalg.solve(jac @ jac.T + self._damping, error)
        pseudo_inverse = jac.T @ jnp.linalg.inv(jac @ jac.T + self._damping)  # [7, 3]
        step = pseudo_inverse @ error
        null_space = jnp.eye(jac.shape[1]) - pseudo_inverse @ jac  # [7, 7]
        # With the body turning at w = J_r dq, d(axis . normal) = (axis x normal) . w.
        axis, normal, damping = axis_task
        row = jnp.cross(axis, normal) @ jacr[self._arm_qvel[hand]].T  # [7]
        projected = row @ null_space
        axis_error = -gain * (axis @ normal) - row @ step
        return reference + step + projected * axis_error / (projected @ projected + damping ** 2)

    def upper_targets(self, hand: Int[Array, ""], reference: Float[Array, "7"],
                      offset: Float[Array, "2 7"], hand_pose: Float[Array, "2 7"]
                      ) -> Float[Array, "28"]:
        """The 28 upper-body targets: the chosen arm at `reference` and the other at its
        default (both clipped to their ranges, plus gravity compensation), the chosen hand in
        its row of `hand_pose`, the other hand at its default."""
        chosen = (self._sides == hand)[:, None]  # [2, 1]
        desired = jnp.where(chosen, reference[None], self.default_arms)
        desired = jnp.clip(desired, self.arm_range[..., 0], self.arm_range[..., 1]) + offset
        hands = jnp.where(chosen, hand_pose, self.default_hands)
        return self.default_upper.at[self.arm_slots].set(desired).at[self.hand_slots].set(hands)


def g1_36_action(upper_targets: Float[Array, "28"], commands: Float[Array, "8"]
                 ) -> Float[Array, "36"]:
    """The g1_36 action vector from its two parts (NaN never leaves an expert)."""
    action = jnp.zeros(G1_36.dim).at[G1_UPPER_BODY].set(upper_targets)
    return jnp.nan_to_num(action.at[G1_LOCOMOTION_COMMANDS].set(commands))
