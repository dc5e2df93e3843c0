"""Names of the G1's joints, bodies, sites and geoms: the only place that spells them.

Names follow menagerie's `unitree_g1/g1_with_hands.xml` (tests check every one against the
compiled model). Modules turn names into addresses with `joint_indices` and friends, so no file
holds a magic index and a reordered XML cannot silently scramble an action.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import mujoco
import numpy as np

from psi0_jax.data.layouts import G1_36

SIDES = ("left", "right")

ROOT_JOINT = "floating_base_joint"

_LEG = ("hip_pitch", "hip_roll", "hip_yaw", "knee", "ankle_pitch", "ankle_roll")
_ARM = ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow", "wrist_roll", "wrist_pitch",
        "wrist_yaw")
# Dex3-1: a three-joint thumb and two-joint middle and index fingers.
_HAND = ("thumb_0", "thumb_1", "thumb_2", "middle_0", "middle_1", "index_0", "index_1")


def _side_joints(parts: Sequence[str], fmt: str) -> tuple[str, ...]:
    return tuple(fmt.format(side=side, part=part) for side in SIDES for part in parts)


LEG_JOINTS = _side_joints(_LEG, "{side}_{part}_joint")
WAIST_JOINTS = ("waist_yaw_joint", "waist_roll_joint", "waist_pitch_joint")
ARM_JOINTS = _side_joints(_ARM, "{side}_{part}_joint")
HAND_JOINTS = _side_joints(_HAND, "{side}_hand_{part}_joint")

LEFT_ARM_JOINTS = tuple(name for name in ARM_JOINTS if name.startswith("left_"))
RIGHT_ARM_JOINTS = tuple(name for name in ARM_JOINTS if name.startswith("right_"))
LEFT_HAND_JOINTS = tuple(name for name in HAND_JOINTS if name.startswith("left_"))
RIGHT_HAND_JOINTS = tuple(name for name in HAND_JOINTS if name.startswith("right_"))

# System-0 drives the legs and the waist; System-1 drives the arms and hands.
LOWER_BODY_JOINTS = LEG_JOINTS + WAIST_JOINTS
UPPER_BODY_JOINTS = ARM_JOINTS + HAND_JOINTS
# The upper body in Psi-0's g1_36 order: hands (left, right), then arms (left, right).
_G1_36_GROUPS = {
    "left_hand": LEFT_HAND_JOINTS,
    "right_hand": RIGHT_HAND_JOINTS,
    "left_arm": LEFT_ARM_JOINTS,
    "right_arm": RIGHT_ARM_JOINTS,
}
UPPER_BODY_JOINTS_G1_36 = tuple(
    joint for field, _ in G1_36.fields if field in _G1_36_GROUPS for joint in _G1_36_GROUPS[field]
)
ALL_ACTUATED_JOINTS = LOWER_BODY_JOINTS + UPPER_BODY_JOINTS

# Gain groups of the PD actuators (the robot config holds one kp/kd pair per group).
GAIN_GROUPS: dict[str, tuple[str, ...]] = {
    "hip": tuple(j for j in LEG_JOINTS if "_hip_" in j),
    "knee": tuple(j for j in LEG_JOINTS if "_knee_" in j),
    "ankle": tuple(j for j in LEG_JOINTS if "_ankle_" in j),
    "waist": WAIST_JOINTS,
    "arm": tuple(j for j in ARM_JOINTS if "_wrist_" not in j),
    "wrist": tuple(j for j in ARM_JOINTS if "_wrist_" in j),
    "hand": HAND_JOINTS,
}

# The joints whose standing pose the robot config sets (same value on both sides).
HIP_PITCH_JOINTS = tuple(f"{side}_hip_pitch_joint" for side in SIDES)
KNEE_JOINTS = tuple(f"{side}_knee_joint" for side in SIDES)
ANKLE_PITCH_JOINTS = tuple(f"{side}_ankle_pitch_joint" for side in SIDES)

# Bodies and sites.
PELVIS_BODY = "pelvis"
TORSO_BODY = "torso_link"
FOOT_BODIES = tuple(f"{side}_ankle_roll_link" for side in SIDES)
FOOT_SITES = tuple(f"{side}_foot" for side in SIDES)
PELVIS_IMU_SITE = "imu_in_pelvis"
TORSO_IMU_SITE = "imu_in_torso"
PALM_BODIES = tuple(f"{side}_wrist_yaw_link" for side in SIDES)  # the palm geom hangs here
HAND_BODIES = tuple(
    f"{side}_hand_{part}_link" for side in SIDES for part in _HAND
)
STAND_KEYFRAME = "stand"
HEAD_CAMERA = "head_camera"  # added by the model builder on the torso link (the XML has none)

# Geoms and sensors the model builder adds (constants so the env finds them by name).
FLOOR_GEOM = "floor"
FOOT_CORNERS = ("heel_inner", "heel_outer", "toe_inner", "toe_outer")


PALM_COLLIDER_PART = "palm"  # `hand_collider_name`'s name for the palm capsule
HAND_PARTS = _HAND  # the Dex3-1 joint parts; each drives one finger link
# A model built with `robot.lock_fingers` welds the finger joints and records, per welded joint,
# (angle it is welded at, range low, range high) in a numeric field of this prefix, so the
# model alone says what the joint was (see `locked_joints`).
LOCKED_JOINT_PREFIX = "locked_joint:"


def hand_collider_name(side: str, part: str) -> str:
    """Geom name of one hand collider the model builder adds: the palm capsule
    (part "palm") or the capsule along the finger link a hand joint part drives."""
    if part == PALM_COLLIDER_PART:
        return f"{side}_palm_collider"
    if part not in _HAND:
        raise KeyError(f"no hand collider part {part!r}; known: {(PALM_COLLIDER_PART,) + _HAND}")
    return f"{side}_hand_{part}_link_collider"


def foot_collider_names(side: str, kind: str) -> tuple[str, ...]:
    """Geom names of one foot's colliders for a `robot.foot_collider` kind."""
    if kind == "box":
        return (f"{side}_foot_box",)
    return tuple(f"{side}_foot_{corner}" for corner in FOOT_CORNERS)


def foot_contact_sensor_names(side: str, kind: str) -> tuple[str, ...]:
    """Contact sensors (found, force) between each foot collider and the floor."""
    return tuple(f"{geom}_floor_contact" for geom in foot_collider_names(side, kind))


# Legs that cross would pass through each other in a model with feet-floor contacts only. A
# capsule along each sole and each shin, paired left-right and each foot with the other shin,
# are the places a narrow G1 gait hits itself (`robot.leg_self_collision`).
SELF_COLLISION_PARTS = ("foot", "shin")
SELF_COLLISION_PAIRS = (("left_foot", "right_foot"), ("left_shin", "right_shin"),
                        ("left_foot", "right_shin"), ("right_foot", "left_shin"))


def self_collider_name(part: str) -> str:
    """Geom name of a leg self-collision capsule, `part` like "left_foot" or "right_shin"."""
    return f"{part}_self_collider"


def self_collision_pair_names() -> tuple[str, ...]:
    """Contact-pair names of the `SELF_COLLISION_PAIRS`, in that order."""
    return tuple(f"{a}_{b}_self" for a, b in SELF_COLLISION_PAIRS)


def self_contact_sensor_names() -> tuple[str, ...]:
    """Contact sensors (found, force) of the `SELF_COLLISION_PAIRS`, in that order."""
    return tuple(f"{a}_{b}_self_contact" for a, b in SELF_COLLISION_PAIRS)


def locked_joint_numeric(joint: str) -> str:
    """Name of the numeric field in which the model builder records a welded joint."""
    return f"{LOCKED_JOINT_PREFIX}{joint}"


def locked_joints(mj_model: mujoco.MjModel) -> dict[str, np.ndarray]:
    """The upper-body joints the model builder welded in place (g1_36 order), each with its
    (welded angle, range low, range high) in rad; empty for the full model."""
    found = {}
    for name in UPPER_BODY_JOINTS_G1_36:
        idx = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_NUMERIC, locked_joint_numeric(name))
        if idx >= 0:
            adr, size = mj_model.numeric_adr[idx], mj_model.numeric_size[idx]
            found[name] = np.asarray(mj_model.numeric_data[adr:adr + size], np.float64)
    return found


def _ids(mj_model: mujoco.MjModel, obj: mujoco.mjtObj, names: Sequence[str]) -> np.ndarray:
    ids = []
    for name in names:
        idx = mujoco.mj_name2id(mj_model, obj, name)
        if idx < 0:
            raise KeyError(f"model has no {obj.name.removeprefix('mjOBJ_').lower()} named {name!r}")
        ids.append(idx)
    return np.asarray(ids, dtype=np.int32)


def joint_ids(mj_model: mujoco.MjModel, names: Sequence[str]) -> np.ndarray:
    return _ids(mj_model, mujoco.mjtObj.mjOBJ_JOINT, names)


def body_ids(mj_model: mujoco.MjModel, names: Sequence[str]) -> np.ndarray:
    return _ids(mj_model, mujoco.mjtObj.mjOBJ_BODY, names)


def site_ids(mj_model: mujoco.MjModel, names: Sequence[str]) -> np.ndarray:
    return _ids(mj_model, mujoco.mjtObj.mjOBJ_SITE, names)


def geom_ids(mj_model: mujoco.MjModel, names: Sequence[str]) -> np.ndarray:
    return _ids(mj_model, mujoco.mjtObj.mjOBJ_GEOM, names)


def sensor_ids(mj_model: mujoco.MjModel, names: Sequence[str]) -> np.ndarray:
    return _ids(mj_model, mujoco.mjtObj.mjOBJ_SENSOR, names)


def joint_indices(mj_model: mujoco.MjModel, names: Sequence[str], kind: str = "qpos") -> np.ndarray:
    """Addresses of hinge/slide joints in qpos, qvel or ctrl.

    kind: "qpos" (into data.qpos), "qvel" (into data.qvel and dof arrays) or "actuator" (into
    data.ctrl, for the actuator driving each joint). Shape [len(names)].
    """
    ids = joint_ids(mj_model, names)
    if kind == "qpos":
        return mj_model.jnt_qposadr[ids].astype(np.int32)
    if kind == "qvel":
        return mj_model.jnt_dofadr[ids].astype(np.int32)
    if kind == "actuator":
        by_joint = {
            int(mj_model.actuator_trnid[a, 0]): a
            for a in range(mj_model.nu)
            if mj_model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT
        }
        missing = [name for name, j in zip(names, ids, strict=True) if int(j) not in by_joint]
        if missing:
            raise KeyError(f"no actuator drives joint(s) {missing}")
        return np.asarray([by_joint[int(j)] for j in ids], dtype=np.int32)
    raise ValueError(f"kind must be 'qpos', 'qvel' or 'actuator', got {kind!r}")


@dataclasses.dataclass(frozen=True)
class G1Addresses:
    """The qpos / qvel / actuator addresses every G1 task slices with, resolved once by name."""

    root_qpos: int  # first qpos entry of the free root joint (position, then quaternion)
    root_qvel: int  # first qvel entry of the free root joint (linear, then angular velocity)
    lower_qpos: np.ndarray  # [15] legs + waist, in LOWER_BODY_JOINTS order
    lower_qvel: np.ndarray  # [15]
    lower_act: np.ndarray  # [15] actuators driving them
    # The upper-body joints the model has, in g1_36 order (hands then arms): all 28, or the 14
    # arm joints where the builder welded the fingers (`robot.lock_fingers`).
    upper_qpos: np.ndarray  # [n_upper]
    upper_qvel: np.ndarray  # [n_upper]
    upper_act: np.ndarray  # [n_upper]
    upper_present: np.ndarray  # [n_upper] where those joints sit among the 28 (g1_36 order)
    upper_locked: np.ndarray  # [28 - n_upper] where the welded ones sit among the 28

    @property
    def fingers_locked(self) -> bool:
        return self.upper_locked.size > 0


def g1_addresses(mj_model: mujoco.MjModel) -> G1Addresses:
    """The addresses of a full or finger-locked G1; any other missing joint is a KeyError."""
    locked = locked_joints(mj_model)
    if not set(locked) <= set(HAND_JOINTS):
        raise KeyError(f"only the finger joints may be welded; the model welds "
                       f"{sorted(set(locked) - set(HAND_JOINTS))}")
    upper = [name for name in UPPER_BODY_JOINTS_G1_36 if name not in locked]
    return G1Addresses(
        root_qpos=int(joint_indices(mj_model, [ROOT_JOINT], "qpos")[0]),
        root_qvel=int(joint_indices(mj_model, [ROOT_JOINT], "qvel")[0]),
        lower_qpos=joint_indices(mj_model, LOWER_BODY_JOINTS, "qpos"),
        lower_qvel=joint_indices(mj_model, LOWER_BODY_JOINTS, "qvel"),
        lower_act=joint_indices(mj_model, LOWER_BODY_JOINTS, "actuator"),
        upper_qpos=joint_indices(mj_model, upper, "qpos"),
        upper_qvel=joint_indices(mj_model, upper, "qvel"),
        upper_act=joint_indices(mj_model, upper, "actuator"),
        upper_present=np.asarray([i for i, name in enumerate(UPPER_BODY_JOINTS_G1_36)
                                  if name not in locked], np.int32),
        upper_locked=np.asarray([i for i, name in enumerate(UPPER_BODY_JOINTS_G1_36)
                                 if name in locked], np.int32),
    )
