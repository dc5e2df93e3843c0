"""System-0's contract: the 8 commands, the actor frame, and the heading-frame kinematics.

Everything that talks to the leg controller goes through this module: its environment
(`system0.locomotion`), the loco-manipulation tasks that run it under System-1, its evaluation,
its checkpoints and the closed loop. A change to what the policy reads is made here once, and a
checkpoint whose recorded frame differs from `ACTOR_FRAME` is refused by name.

Frames: the *heading frame* is the pelvis frame turned about the world z axis only (x forward
along the pelvis heading, z up); velocity commands are expressed in it, so they mean the same on
a slope or mid-step as on flat ground.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float
from mujoco import mjx

from psi0_jax.data.layouts import G1_36, ActionLayout
from psi0_jax.envs import gait
from psi0_jax.envs.g1 import constants as c

# The 8 commands, in g1_36's order (its fields after the 28 upper-body joints): torso roll,
# pitch, yaw (torso vs. the heading frame), base height, vx, vy (heading frame), yaw rate, and
# the target yaw (world).
COMMANDS = ActionLayout(
    "g1_locomotion_commands",
    tuple(field for field in G1_36.fields
          if field[0] in ("torso_rpy", "base_height", "base_velocity", "target_yaw")),
)
if COMMANDS.dim != G1_36.slice("target_yaw").stop - G1_36.slice("torso_rpy").start:
    raise ImportError("the command fields must be the contiguous tail of g1_36")

# Blocks of one actor frame, in order: (name, width).
ACTOR_FRAME = ActionLayout(
    "g1_locomotion_actor_frame",
    (
        ("gravity", 3),  # unit gravity in the pelvis frame
        ("angular_velocity", 3),  # pelvis, body frame, rad/s
        ("joint_pos", len(c.LOWER_BODY_JOINTS)),  # relative to the default pose
        ("joint_vel", len(c.LOWER_BODY_JOINTS)),
        ("last_action", len(c.LOWER_BODY_JOINTS)),
        ("commands", COMMANDS.dim),  # target yaw replaced by the heading error
        ("upper_body_pos", len(c.UPPER_BODY_JOINTS_G1_36)),  # g1_36 order, relative to default
        # The arms' motion is the disturbance to balance: their velocities say where it goes.
        ("upper_body_vel", len(c.UPPER_BODY_JOINTS_G1_36)),  # g1_36 order, rad/s
        ("gait_phase", 4),  # (cos, sin) of the gait clock per foot (`envs.gait`)
    ),
)


def wrap_angle(angle: Float[Array, "*b"]) -> Float[Array, "*b"]:
    """Angles mapped into [-pi, pi), so a yaw error of 2*pi - 0.1 counts as -0.1."""
    return jnp.mod(angle + jnp.pi, 2 * jnp.pi) - jnp.pi


def rotation_z(yaw: Float[Array, ""]) -> Float[Array, "3 3"]:
    """The rotation by `yaw` about the world z axis."""
    cos, sin = jnp.cos(yaw), jnp.sin(yaw)
    zero, one = jnp.zeros_like(yaw), jnp.ones_like(yaw)
    return jnp.array([[cos, -sin, zero], [sin, cos, zero], [zero, zero, one]])


def yaw_of(rotation: Float[Array, "3 3"]) -> Float[Array, ""]:
    """The heading of a body frame: the angle of its x axis projected on the floor."""
    return jnp.arctan2(rotation[1, 0], rotation[0, 0])


def roll_pitch_yaw(rotation: Float[Array, "3 3"]) -> Float[Array, "3"]:
    """Z-Y-X Euler angles (yaw, then pitch, then roll), returned as (roll, pitch, yaw)."""
    roll = jnp.arctan2(rotation[2, 1], rotation[2, 2])
    pitch = -jnp.arcsin(jnp.clip(rotation[2, 0], -1.0, 1.0))
    return jnp.stack([roll, pitch, yaw_of(rotation)])


def command_observation(command: Float[Array, "8"], pelvis_yaw: Float[Array, ""]
                        ) -> Float[Array, "8"]:
    """The commands as the actor reads them: the absolute target yaw replaced by the heading
    error, since the policy has no odometry to compare an absolute heading with."""
    target = COMMANDS.slice("target_yaw")
    return command.at[target].set(wrap_angle(command[target] - pelvis_yaw))


def actor_frame(data: mjx.Data, addr: c.G1Addresses, pelvis_body: int,
                default_lower: Float[Array, "15"], default_upper: Float[Array, "28"],
                command: Float[Array, "8"], last_action: Float[Array, "15"],
                gait_phase: Float[Array, "2"]) -> Float[Array, " frame"]:
    """One clean (noise-free) actor frame in `ACTOR_FRAME` order, free of NaN; `gait_phase` is
    each foot's clock phase (`gait.gait_phase`), which the caller keeps on its own clock."""
    pelvis_rot = data.xmat[pelvis_body]
    qvel = data.qvel
    blocks = {
        "gravity": -pelvis_rot[2],
        "angular_velocity": qvel[addr.root_qvel + 3:addr.root_qvel + 6],
        "joint_pos": data.qpos[addr.lower_qpos] - default_lower,
        "joint_vel": qvel[addr.lower_qvel],
        "last_action": last_action,
        "commands": command_observation(command, yaw_of(pelvis_rot)),
        "upper_body_pos": data.qpos[addr.upper_qpos] - default_upper,
        "upper_body_vel": qvel[addr.upper_qvel],
        "gait_phase": gait.phase_features(gait_phase),
    }
    return jnp.nan_to_num(jnp.concatenate([blocks[name] for name in ACTOR_FRAME.field_names]))
