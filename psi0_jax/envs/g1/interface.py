"""System-0's contract: the 8 commands, the actor frame, the gait clock, the mapping from its
actions to joint targets, and the heading-frame kinematics.

Everything that talks to the leg controller goes through this module: its environment
(`system0.locomotion`), the loco-manipulation tasks that run it under System-1, its evaluation,
its checkpoints and the closed loop. A change to what the policy reads or what its actions mean
is made here once, and a checkpoint whose recorded frame differs from `ACTOR_FRAME` is refused
by name.

Frames: the *heading frame* is the pelvis frame turned about the world z axis only (x forward
along the pelvis heading, z up); velocity commands are expressed in it, so they mean the same on
a slope or mid-step as on flat ground.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax.numpy as jnp
import mujoco
import numpy as np
from jaxtyping import Array, Bool, Float, Int
from mujoco import mjx

from psi0_jax.configs.envs import REFERENCE_POSES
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


def upper_body_state(data: mjx.Data, addr: c.G1Addresses,
                     commanded_upper: tuple[Float[Array, "28"], Float[Array, "28"]] | None = None
                     ) -> tuple[Float[Array, "28"], Float[Array, "28"]]:
    """(positions, velocities) of the 28 upper-body joints in g1_36 order. On a model that
    welded the fingers (`robot.lock_fingers`) those come from `commanded_upper` (targets and
    their rates of change in force), as if the fingers tracked their targets perfectly."""
    position, velocity = data.qpos[addr.upper_qpos], data.qvel[addr.upper_qvel]
    if not addr.fingers_locked:
        return position, velocity
    if commanded_upper is None:
        raise ValueError("the model welds the finger joints: pass the commanded upper-body "
                         "targets and rates the actor reads in their place")
    target, rate = (jnp.asarray(x) for x in commanded_upper)
    return (target.at[addr.upper_present].set(position),
            rate.at[addr.upper_present].set(velocity))


def actor_frame(data: mjx.Data, addr: c.G1Addresses, pelvis_body: int,
                default_lower: Float[Array, "15"], default_upper: Float[Array, "28"],
                command: Float[Array, "8"], last_action: Float[Array, "15"],
                gait_phase: Float[Array, "2"],
                commanded_upper: tuple[Float[Array, "28"], Float[Array, "28"]] | None = None
                ) -> Float[Array, " frame"]:
    """One clean (noise-free) actor frame in `ACTOR_FRAME` order, free of NaN; `gait_phase` is
    each foot's clock phase (`gait.gait_phase`), which the caller keeps on its own clock;
    `commanded_upper` is needed on a finger-locked model only (see `upper_body_state`)."""
    pelvis_rot = data.xmat[pelvis_body]
    qvel = data.qvel
    upper_pos, upper_vel = upper_body_state(data, addr, commanded_upper)
    blocks = {
        "gravity": -pelvis_rot[2],
        "angular_velocity": qvel[addr.root_qvel + 3:addr.root_qvel + 6],
        "joint_pos": data.qpos[addr.lower_qpos] - default_lower,
        "joint_vel": qvel[addr.lower_qvel],
        "last_action": last_action,
        "commands": command_observation(command, yaw_of(pelvis_rot)),
        "upper_body_pos": upper_pos - default_upper,
        "upper_body_vel": upper_vel,
        "gait_phase": gait.phase_features(gait_phase),
    }
    return jnp.nan_to_num(jnp.concatenate([blocks[name] for name in ACTOR_FRAME.field_names]))


def stack_frame(history: Float[Array, " hf"], frame: Float[Array, " f"]) -> Float[Array, " hf"]:
    """The stacked actor observation (oldest frame first) with `frame` appended and the oldest
    frame dropped."""
    frames = history.reshape(-1, frame.shape[-1])
    return jnp.concatenate([frames[1:], frame[None]]).reshape(-1)


def is_moving_command(command: Float[Array, "8"], threshold: float) -> Bool[Array, ""]:
    """Whether a command asks to move (the gait clock runs) rather than stand: its planar speed
    or its yaw rate above `threshold`."""
    velocity = command[COMMANDS.slice("base_velocity")]
    return (jnp.linalg.norm(velocity[:2]) > threshold) | (jnp.abs(velocity[2]) > threshold)


@dataclasses.dataclass(frozen=True)
class GaitClock:
    """The gait clock the actor reads, on the controller's own steps since the episode began,
    so that it reads the same in the locomotion env and in any task that runs the policy."""

    frequency: float  # Hz, full gait cycles per second
    moving_threshold: float  # m/s (planar) and rad/s (yaw) above which a command moves
    ctrl_dt: float  # s per controller step

    def phase(self, step: Int[Array, ""], command: Float[Array, "8"]) -> Float[Array, "2"]:
        """Each foot's phase after `step` controller steps (stance while `command` stands)."""
        time = jnp.asarray(step).astype(jnp.float32) * self.ctrl_dt
        moving = is_moving_command(command, self.moving_threshold).astype(jnp.float32)
        return gait.gait_phase(time, self.frequency, moving)


@dataclasses.dataclass(frozen=True, eq=False)
class LowerBodyActions:
    """What a System-0 action means: the 15 leg and waist PD targets
    reference_pose(command) + scales * clip(action), `LOWER_BODY_JOINTS` order."""

    default: np.ndarray  # [15] standing pose, rad
    scales: np.ndarray  # [15] rad of target offset per unit action
    clip: float  # actions are clipped to +-clip (NaN and inf become 0)
    reference: gait.ReferencePose | None  # the commanded reference; None: the standing pose

    @classmethod
    def build(cls, mj_model: mujoco.MjModel, qpos0: np.ndarray, reference_kind: str,
              scales: np.ndarray | Sequence[float], clip: float) -> LowerBodyActions:
        """The mapping on the G1 of `mj_model` standing in `qpos0`; `reference_kind` is one of
        `REFERENCE_POSES`."""
        if reference_kind not in REFERENCE_POSES:
            raise ValueError(f"reference pose {reference_kind!r} is not one of "
                             f"{REFERENCE_POSES}")
        scales = np.asarray(scales, np.float32)
        if scales.shape != (len(c.LOWER_BODY_JOINTS),):
            raise ValueError(f"action scales of shape {scales.shape}, expected "
                             f"({len(c.LOWER_BODY_JOINTS)},)")
        default = np.asarray(qpos0[c.g1_addresses(mj_model).lower_qpos], np.float32)
        reference = gait.ReferencePose(mj_model, qpos0) if reference_kind == "commanded" else None
        return cls(default=default, scales=scales, clip=float(clip), reference=reference)

    @property
    def reference_kind(self) -> str:
        return "default" if self.reference is None else "commanded"

    def clip_action(self, action: Float[Array, "15"]) -> Float[Array, "15"]:
        """The action as it is applied (and fed back to the actor as its last action)."""
        action = jnp.nan_to_num(action, nan=0.0, posinf=0.0, neginf=0.0)
        return jnp.clip(action, -self.clip, self.clip)

    def reference_pose(self, command: Float[Array, "8"]) -> Float[Array, "15"]:
        """The lower-body targets that zero actions ask for under `command`."""
        if self.reference is None:
            return jnp.asarray(self.default)
        return self.reference(command[COMMANDS.slice("torso_rpy")],
                              command[COMMANDS.slice("base_height")][0])

    def target(self, command: Float[Array, "8"], action: Float[Array, "15"]
               ) -> Float[Array, "15"]:
        """PD targets of the legs and waist for an (already clipped) action."""
        return self.reference_pose(command) + jnp.asarray(self.scales) * action
