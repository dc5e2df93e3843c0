"""Where the G1's two hands are, in the torso link's frame, from the 14 arm joint angles alone.

Forward kinematics along each arm's chain torso_link -> shoulder pitch, roll, yaw -> elbow ->
wrist roll, pitch, yaw, ending at the palm body (`constants.PALM_BODIES`, the wrist-yaw link
that carries the palm). The chain's constants (each link's offset and orientation in its
parent, its hinge's axis and anchor, the joint's reference angle) are read once from a G1
`MjModel`, so the function follows whatever model the project builds; the computation itself is
pure JAX and runs on the host (the loader) and inside the jitted closed loop alike.

Why the torso link's frame: the points3d System-2 expresses its scene points there (its camera
is mounted on that link), and the arms hang off that link, so neither the waist joints nor the
floating base enter: a hand position and a scene point are then directly comparable, which is
what 3D relative attention in System-1 (`MMDiTConfig.rope_3d`) needs.

A hinge turns its link about its axis through its anchor by (angle - reference), exactly as
MuJoCo's `mj_kinematics` does, so the result equals MuJoCo's `xpos` of the palm body expressed
in the torso frame (tests check this for random poses).
"""

from __future__ import annotations

import dataclasses
import functools

import jax.numpy as jnp
import mujoco
import numpy as np
from jaxtyping import Array, Float

from psi0_jax.configs.envs import G1RobotConfig
from psi0_jax.data.layouts import G1_36
from psi0_jax.envs.g1 import constants as c
from psi0_jax.envs.g1.model import build_g1_model

# The arm joints of both sides in g1_36's order (left arm 7, then right arm 7).
G1_36_ARMS = G1_36.span("left_arm", "right_arm")
ARM_JOINTS_BY_SIDE = (c.LEFT_ARM_JOINTS, c.RIGHT_ARM_JOINTS)


@dataclasses.dataclass(frozen=True, eq=False)
class ArmChain:
    """One arm's links from the torso link's child down to the palm body, as constants."""

    joint_names: tuple[str, ...]  # one hinge per link, shoulder to wrist
    link_position: np.ndarray  # [L, 3] each link's origin in its parent's frame
    link_rotation: np.ndarray  # [L, 3, 3] each link's orientation in its parent's frame
    joint_axis: np.ndarray  # [L, 3] the hinge axis in the link's frame (unit)
    joint_anchor: np.ndarray  # [L, 3] a point on that axis in the link's frame
    joint_reference: np.ndarray  # [L] the angle at which the link sits as placed (qpos0)


@dataclasses.dataclass(frozen=True, eq=False)
class HandKinematics:
    """Both arms' chains (left, right), read from a G1 model by `from_model`."""

    chains: tuple[ArmChain, ArmChain]

    @classmethod
    def from_model(cls, mj_model: mujoco.MjModel) -> HandKinematics:
        """The chains torso_link -> palm body of a G1 model; refuses a model whose chain is
        not one hinge per link named as `constants` spells the arm joints."""
        return cls(tuple(_read_chain(mj_model, palm, joints) for palm, joints in
                         zip(c.PALM_BODIES, ARM_JOINTS_BY_SIDE, strict=True)))


def _read_chain(mj_model: mujoco.MjModel, palm_body: str, joints: tuple[str, ...]) -> ArmChain:
    torso = int(c.body_ids(mj_model, [c.TORSO_BODY])[0])
    body = int(c.body_ids(mj_model, [palm_body])[0])
    links = []
    while body != torso:
        if body == 0:
            raise ValueError(f"G1 model: {palm_body!r} does not hang off {c.TORSO_BODY!r}")
        links.append(body)
        body = int(mj_model.body_parentid[body])
    links.reverse()
    names, positions, rotations, axes, anchors, references = [], [], [], [], [], []
    for link in links:
        link_name = mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_BODY, link)
        if mj_model.body_jntnum[link] != 1:
            raise ValueError(f"G1 model: arm link {link_name!r} has "
                             f"{mj_model.body_jntnum[link]} joints, the chain needs one hinge")
        joint = int(mj_model.body_jntadr[link])
        if mj_model.jnt_type[joint] != mujoco.mjtJoint.mjJNT_HINGE:
            raise ValueError(f"G1 model: the joint of arm link {link_name!r} is not a hinge")
        names.append(mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_JOINT, joint))
        rotation = np.zeros(9)
        mujoco.mju_quat2Mat(rotation, mj_model.body_quat[link])
        positions.append(mj_model.body_pos[link])
        rotations.append(rotation.reshape(3, 3))
        axes.append(mj_model.jnt_axis[joint] / np.linalg.norm(mj_model.jnt_axis[joint]))
        anchors.append(mj_model.jnt_pos[joint])
        references.append(mj_model.qpos0[mj_model.jnt_qposadr[joint]])
    if tuple(names) != joints:
        raise ValueError(f"G1 model: the chain {c.TORSO_BODY!r} -> {palm_body!r} has joints "
                         f"{names}, expected {list(joints)}")
    return ArmChain(tuple(names), *(np.asarray(x, np.float64) for x in (
        positions, rotations, axes, anchors, references)))


@functools.lru_cache(maxsize=1)
def default_hand_kinematics() -> HandKinematics:
    """The chains of the G1 the project builds by default (`build_g1_model(G1RobotConfig())`).
    The arm links are the same whatever the robot config (colliders, locked fingers and the
    camera change none of them), so training and every task's model agree."""
    return HandKinematics.from_model(build_g1_model(G1RobotConfig()))


def _axis_angle_rotation(axis: Float[Array, "3"], angle: Float[Array, "*b"]
                         ) -> Float[Array, "*b 3 3"]:
    """Rodrigues: the rotation by `angle` about the unit `axis`."""
    cross = jnp.asarray([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]],
                         [-axis[1], axis[0], 0.0]], jnp.float32)
    angle = angle[..., None, None]
    return (jnp.eye(3, dtype=jnp.float32) + jnp.sin(angle) * cross
            + (1.0 - jnp.cos(angle)) * (cross @ cross))


def chain_end_position(chain: ArmChain, angles: Float[Array, "*b 7"]) -> Float[Array, "*b 3"]:
    """The chain's last link's origin in the torso frame at these joint angles (rad)."""
    angles = jnp.asarray(angles, jnp.float32)
    batch = angles.shape[:-1]
    position = jnp.zeros((*batch, 3), jnp.float32)
    rotation = jnp.broadcast_to(jnp.eye(3, dtype=jnp.float32), (*batch, 3, 3))
    for index in range(len(chain.joint_names)):
        position = position + jnp.einsum("...ij,j->...i", rotation,
                                         chain.link_position[index].astype(np.float32))
        rotation = rotation @ chain.link_rotation[index].astype(np.float32)
        hinge = _axis_angle_rotation(chain.joint_axis[index].astype(np.float32),
                                     angles[..., index] - np.float32(chain.joint_reference[index]))
        anchor = jnp.asarray(chain.joint_anchor[index], jnp.float32)
        # Turning about an axis through the anchor: the anchor stays where it is.
        offset = anchor - jnp.einsum("...ij,j->...i", hinge, anchor)
        position = position + jnp.einsum("...ij,...j->...i", rotation, offset)
        rotation = rotation @ hinge
    return position


def hand_positions(kinematics: HandKinematics, arm_angles: Float[Array, "*b 14"]
                   ) -> Float[Array, "*b 2 3"]:
    """Both palm bodies' positions (left, right) in the torso link's frame, metres, from the
    14 arm joint angles in g1_36's order (left shoulder pitch .. wrist yaw, then right)."""
    if arm_angles.shape[-1] != 14:
        raise ValueError(f"hand_positions: expected 14 arm joint angles (left 7, right 7) on the "
                         f"last axis, got shape {tuple(arm_angles.shape)}")
    left, right = (chain_end_position(chain, arm_angles[..., 7 * side:7 * side + 7])
                   for side, chain in enumerate(kinematics.chains))
    return jnp.stack([left, right], axis=-2)


def hand_positions_of_g1_36(kinematics: HandKinematics, states: Float[Array, "*b 36"]
                            ) -> Float[Array, "*b 2 3"]:
    """`hand_positions` of raw (physical, not normalised) g1_36 vectors."""
    if states.shape[-1] != G1_36.dim:
        raise ValueError(f"hand_positions_of_g1_36: expected raw g1_36 vectors [..., "
                         f"{G1_36.dim}], got shape {tuple(states.shape)}")
    return hand_positions(kinematics, states[..., G1_36_ARMS])
