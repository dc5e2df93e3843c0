"""System-0's gait clock and its command-dependent reference pose: pure functions and one small
table built from the model, shared by the locomotion env and the tasks that run its policy.

- The gait clock gives each foot a phase in [-pi, pi): the foot swings while its phase lies in
  [0, pi) and stands otherwise; the feet are half a cycle apart. The clock is a function of
  episode time (no state to carry), and reads pi for both feet while the command asks to stand,
  so a standing robot sees a constant clock with both feet in stance.
- The reference pose is the default pose squatted to the commanded pelvis height (knee bent by
  dk, hip and ankle pitch by -dk/2 each, which keeps the sole flat and the feet under the hips)
  with the waist turned to the commanded torso roll, pitch and yaw. Actions are offsets from it,
  so every height and torso command is reachable with small actions: the default pose alone
  reaches only 0.75 m with 0.25 rad offsets, and 0.60 m needs the knee bent 1.2 rad further.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import mujoco
import numpy as np
from jaxtyping import Array, Float

from psi0_jax.envs.g1 import constants as c

# Each foot's clock offset, in `c.SIDES` order: the right foot swings half a cycle after the left.
FOOT_PHASE_OFFSETS = (0.0, math.pi)
STANCE_PHASE = math.pi  # both feet read this while standing: the start of a stance half-cycle
_SQUAT_KNEE_GRID = np.linspace(0.0, 1.5, 61)  # rad of extra knee flexion tabulated


def gait_phase(time: Float[Array, ""], frequency: float | Float[Array, ""],
               moving: Float[Array, ""]) -> Float[Array, "2"]:
    """Per-foot phase in [-pi, pi) at `time` seconds into the episode; STANCE_PHASE for both
    feet while `moving` is 0."""
    offsets = jnp.asarray(FOOT_PHASE_OFFSETS)
    phase = jnp.mod(2 * math.pi * frequency * time + offsets + math.pi, 2 * math.pi) - math.pi
    return jnp.where(moving > 0, phase, jnp.full(2, STANCE_PHASE))


def phase_features(phase: Float[Array, "*b 2"]) -> Float[Array, "*b 4"]:
    """(cos, sin) of each foot's phase, foot by foot: continuous across the wrap at pi."""
    return jnp.stack([jnp.cos(phase), jnp.sin(phase)], axis=-1).reshape(*phase.shape[:-1], 4)


def swing_height_target(phase: Float[Array, "*b 2"], swing_height: float) -> Float[Array, "*b 2"]:
    """Target foot height above its standing height: a half sine peaking at `swing_height`
    mid-swing (phase pi/2), zero through stance (phase in [-pi, 0))."""
    return swing_height * jnp.maximum(jnp.sin(phase), 0.0)


class ReferencePose:
    """The lower-body reference pose as a function of the command (see the module docstring)."""

    def __init__(self, mj_model: mujoco.MjModel, qpos0: np.ndarray):
        addr = c.g1_addresses(mj_model)
        lower_qpos = addr.lower_qpos
        self.default = np.asarray(qpos0[lower_qpos], np.float32)
        self.lower_range = mj_model.jnt_range[c.joint_ids(mj_model, c.LOWER_BODY_JOINTS)].astype(
            np.float32)
        names = c.LOWER_BODY_JOINTS

        def mask(joints) -> np.ndarray:
            return np.isin(np.asarray(names), np.asarray(joints)).astype(np.float32)

        # d(joint)/d(knee flexion) of the flat-footed squat.
        self.squat_direction = (mask(c.KNEE_JOINTS) - 0.5 * mask(c.HIP_PITCH_JOINTS)
                                - 0.5 * mask(c.ANKLE_PITCH_JOINTS))
        self.waist_index = {joint: names.index(joint) for joint in c.WAIST_JOINTS}
        heights = [self._pelvis_height(mj_model, qpos0, addr, dk) for dk in _SQUAT_KNEE_GRID]
        self.squat_heights = np.asarray(heights, np.float32)  # falls as dk grows
        self.standing_height = float(self.squat_heights[0])

    def _pelvis_height(self, mj_model, qpos0, addr: c.G1Addresses, knee_flexion: float
                       ) -> float:
        """Pelvis height with the lowest foot site where the default pose has it."""
        data = mujoco.MjData(mj_model)
        sites = c.site_ids(mj_model, c.FOOT_SITES)
        data.qpos[:] = qpos0
        mujoco.mj_kinematics(mj_model, data)
        floor = data.site_xpos[sites, 2].min()
        qpos = np.array(qpos0)
        qpos[addr.lower_qpos] += knee_flexion * self.squat_direction
        data.qpos[:] = qpos
        mujoco.mj_kinematics(mj_model, data)
        return float(qpos0[addr.root_qpos + 2] - (data.site_xpos[sites, 2].min() - floor))

    def knee_flexion(self, height: Float[Array, ""]) -> Float[Array, ""]:
        """Extra knee flexion of the squat whose pelvis height is `height` (0 at or above the
        standing height, the table's deepest squat below its lowest height)."""
        return jnp.interp(height, jnp.asarray(self.squat_heights[::-1]),
                          jnp.asarray(_SQUAT_KNEE_GRID[::-1], jnp.float32))

    def __call__(self, torso_rpy: Float[Array, "3"], height: Float[Array, ""]
                 ) -> Float[Array, "15"]:
        """Joint targets (LOWER_BODY_JOINTS order) for a torso (roll, pitch, yaw) and height."""
        pose = jnp.asarray(self.default) + self.knee_flexion(height) * jnp.asarray(
            self.squat_direction)
        roll, pitch, yaw = torso_rpy[0], torso_rpy[1], torso_rpy[2]
        for joint, angle in (("waist_roll_joint", roll), ("waist_pitch_joint", pitch),
                             ("waist_yaw_joint", yaw)):
            index = self.waist_index[joint]
            pose = pose.at[index].set(self.default[index] + angle)
        return jnp.clip(pose, self.lower_range[:, 0], self.lower_range[:, 1])
