"""Reader for EgoDex HDF5 episodes (30 Hz egocentric hand tracking) into `egodex48` states.

File format (one episode per file, `<root>/<task>/<index>.hdf5`):

- `transforms/<joint>`: float (T, 4, 4) SE(3) poses in the ARKit world frame (y up, metres),
  ARKit joint names (`camera`, `leftHand`, `leftThumbTip`, ...).
- `confidences/<joint>`: float (T,) tracking confidence in [0, 1]; optional in EgoDex, so a
  joint without one counts as fully confident.
- file attributes: `llm_description` (the task text); reversible tasks also carry
  `llm_description2` and `which_llm_description` ("1" or "2") saying which one the clip shows.

Each frame becomes one 48-D vector in `EGODEX48` order: per hand (left, then right) wrist
position (3), wrist rotation as columns 0 and 1 of its rotation matrix (6), and the thumb,
index, middle, ring and little fingertip positions (15).

Frame convention: when `transforms/camera` exists, every pose is expressed in the camera frame
of the same frame, `inverse(camera_T[t]) @ joint_T[t]`. Egocentric coordinates are what a
robot's head camera sees, so they transfer across people, rooms and walking directions, while
ARKit's world origin is arbitrary per recording. Without a camera the world frame is kept.

Every malformed input raises `EgoDexFormatError` naming the file, the HDF5 path of the field
and what was expected, before any array reaches training.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping

import h5py
import numpy as np
from jaxtyping import Float

from psi0_jax.data.episodes import EpisodeFormatError
from psi0_jax.data.layouts import EGODEX48, FINGERTIPS, HANDS

CAMERA_JOINT = "camera"
# ARKit names of the fingertips, in the layout's FINGERTIPS order.
_ARKIT_TIP = {
    "thumb": "ThumbTip",
    "index": "IndexFingerTip",
    "middle": "MiddleFingerTip",
    "ring": "RingFingerTip",
    "little": "LittleFingerTip",
}


def wrist_joint(side: str) -> str:
    """ARKit joint name of a hand's wrist, e.g. `leftHand`."""
    return f"{side}Hand"


def fingertip_joint(side: str, tip: str) -> str:
    """ARKit joint name of a fingertip, e.g. `leftThumbTip`."""
    return f"{side}{_ARKIT_TIP[tip]}"


# The 12 hand joints that feed a state vector (left hand first), in reading order.
HAND_JOINTS: tuple[str, ...] = tuple(
    name
    for side in HANDS
    for name in (wrist_joint(side), *(fingertip_joint(side, tip) for tip in FINGERTIPS))
)

DESCRIPTION_ATTR = "llm_description"
DESCRIPTION2_ATTR = "llm_description2"
WHICH_DESCRIPTION_ATTR = "which_llm_description"


class EgoDexFormatError(EpisodeFormatError):
    """An EgoDex file is unreadable or does not match the format; names file, field, expectation."""


@dataclasses.dataclass(frozen=True, eq=False)  # arrays: compare with np, not ==
class Episode:
    """One EgoDex clip as egodex48 states."""

    path: str
    states: Float[np.ndarray, "T 48"]  # float32, EGODEX48 order, camera frame (see module doc)
    confidences: Float[np.ndarray, " T"]  # float32, min over the 12 hand joints per frame
    instruction: str  # task text from the file's attributes

    @property
    def num_frames(self) -> int:
        return int(self.states.shape[0])


def find_episode_files(root: str | os.PathLike) -> list[str]:
    """All `*.hdf5` files under `root`, recursively, sorted so every run sees the same order."""
    root = os.fspath(root)
    if not os.path.isdir(root):
        raise FileNotFoundError(f"EgoDex data folder {root!r} does not exist or is not a folder")
    files = []
    for folder, _, names in os.walk(root):
        files.extend(os.path.join(folder, n) for n in names if n.endswith(".hdf5"))
    if not files:
        raise FileNotFoundError(
            f"no EgoDex episodes (*.hdf5) found under {root!r}; expected <root>/<task>/<i>.hdf5"
        )
    return sorted(files)


def read_episode(path: str | os.PathLike, egocentric: bool = True) -> Episode:
    """Read one EgoDex file into egodex48 states; `egocentric=False` keeps the world frame."""
    path = os.fspath(path)
    try:
        with h5py.File(path, "r") as f:
            return _read_open_file(f, path, egocentric)
    except EgoDexFormatError:
        raise
    except (OSError, KeyError, RuntimeError) as err:
        # h5py reports truncated or corrupt files as OSError (sometimes KeyError/RuntimeError
        # for damaged object headers), either at open or at the first read of a dataset.
        raise EgoDexFormatError(
            path, "/", f"a readable HDF5 file; it is truncated or corrupt ({err})"
        ) from err


def _read_open_file(f: h5py.File, path: str, egocentric: bool) -> Episode:
    poses = {joint: _read_transform(f, path, joint) for joint in HAND_JOINTS}
    num_frames = poses[HAND_JOINTS[0]].shape[0]
    for joint, pose in poses.items():
        if pose.shape[0] != num_frames:
            raise EgoDexFormatError(
                path,
                f"transforms/{joint}",
                f"{num_frames} frames like transforms/{HAND_JOINTS[0]}, got {pose.shape[0]}",
            )
    if num_frames == 0:
        raise EgoDexFormatError(path, f"transforms/{HAND_JOINTS[0]}", "at least one frame, got 0")

    if egocentric and f"transforms/{CAMERA_JOINT}" in f:
        camera = _read_transform(f, path, CAMERA_JOINT)
        if camera.shape[0] != num_frames:
            raise EgoDexFormatError(
                path,
                f"transforms/{CAMERA_JOINT}",
                f"{num_frames} frames like the hand joints, got {camera.shape[0]}",
            )
        world_to_camera = invert_rigid(camera)
        poses = {joint: world_to_camera @ pose for joint, pose in poses.items()}

    states = poses_to_egodex48(poses)
    confidences = _read_confidences(f, path, num_frames)
    instruction = _read_instruction(f.attrs, path)
    return Episode(path=path, states=states, confidences=confidences, instruction=instruction)


def _read_transform(f: h5py.File, path: str, joint: str) -> Float[np.ndarray, "T 4 4"]:
    field = f"transforms/{joint}"
    if field not in f:
        raise EgoDexFormatError(path, field, "a (T, 4, 4) pose dataset, but it is missing")
    node = f[field]
    if not isinstance(node, h5py.Dataset):
        raise EgoDexFormatError(path, field, "a (T, 4, 4) pose dataset, got a group")
    if node.ndim != 3 or node.shape[1:] != (4, 4):
        raise EgoDexFormatError(path, field, f"shape (T, 4, 4), got {node.shape}")
    if not np.issubdtype(node.dtype, np.floating):
        raise EgoDexFormatError(path, field, f"a float dtype, got {node.dtype}")
    pose = node[()].astype(np.float64)
    finite = np.isfinite(pose).all(axis=(1, 2))
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise EgoDexFormatError(
            path, field,
            f"finite poses, got NaN/inf in {bad.size} frame(s), first at frame {int(bad[0])}",
        )
    return pose


def _read_confidences(f: h5py.File, path: str, num_frames: int) -> Float[np.ndarray, " T"]:
    confidence = np.ones(num_frames, np.float64)
    for joint in HAND_JOINTS:
        field = f"confidences/{joint}"
        if field not in f:
            continue  # EgoDex ships confidences for most but not all clips
        node = f[field]
        if not isinstance(node, h5py.Dataset) or node.shape != (num_frames,):
            shape = getattr(node, "shape", "a group")
            raise EgoDexFormatError(path, field, f"shape ({num_frames},), got {shape}")
        values = node[()].astype(np.float64)
        if not np.isfinite(values).all():
            raise EgoDexFormatError(path, field, "finite confidences, got NaN/inf")
        if values.min() < 0.0 or values.max() > 1.0:
            raise EgoDexFormatError(
                path, field, f"values in [0, 1], got [{values.min():.3g}, {values.max():.3g}]"
            )
        confidence = np.minimum(confidence, values)
    return confidence.astype(np.float32)


def _attr_text(value: object) -> str:
    if isinstance(value, (bytes, np.bytes_)):
        return value.decode("utf-8", errors="replace")
    if isinstance(value, np.ndarray) and value.size == 1:
        return _attr_text(value.reshape(()).item())
    return str(value)


def _read_instruction(attrs: Mapping, path: str) -> str:
    key = DESCRIPTION_ATTR
    if WHICH_DESCRIPTION_ATTR in attrs and DESCRIPTION2_ATTR in attrs:
        # Reversible tasks (open/close, ...) hold both directions; this attribute picks the one
        # the clip actually shows.
        if _attr_text(attrs[WHICH_DESCRIPTION_ATTR]).strip() == "2":
            key = DESCRIPTION2_ATTR
    if key not in attrs:
        raise EgoDexFormatError(
            path, f"/@{key}", "a task description attribute (string), but it is missing"
        )
    text = _attr_text(attrs[key]).strip()
    if not text:
        raise EgoDexFormatError(path, f"/@{key}", "a non-empty task description, got ''")
    return text


def invert_rigid(transform: Float[np.ndarray, "*B 4 4"]) -> Float[np.ndarray, "*B 4 4"]:
    """Inverse of rigid transforms via R^T and -R^T t (exact, unlike a general matrix inverse)."""
    rotation = transform[..., :3, :3]
    translation = transform[..., :3, 3]
    rotation_t = np.swapaxes(rotation, -1, -2)
    inverse = np.zeros_like(transform)
    inverse[..., :3, :3] = rotation_t
    inverse[..., :3, 3] = -np.einsum("...ij,...j->...i", rotation_t, translation)
    inverse[..., 3, 3] = 1.0
    return inverse


def poses_to_egodex48(poses: Mapping[str, np.ndarray]) -> Float[np.ndarray, "T 48"]:
    """Pack per-joint (T, 4, 4) poses (keys: ARKit names in HAND_JOINTS) into egodex48 states."""
    num_frames = poses[HAND_JOINTS[0]].shape[0]
    states = np.zeros((num_frames, EGODEX48.dim), np.float32)
    for side in HANDS:
        wrist = poses[wrist_joint(side)]
        states[:, EGODEX48.slice(f"{side}_wrist_pos")] = wrist[:, :3, 3]
        # Column 0 then column 1 (not rows): the images of the joint's x and y axes.
        rot6d = np.concatenate([wrist[:, :3, 0], wrist[:, :3, 1]], axis=-1)
        states[:, EGODEX48.slice(f"{side}_wrist_rot6d")] = rot6d
        for tip in FINGERTIPS:
            pose = poses[fingertip_joint(side, tip)]
            states[:, EGODEX48.slice(f"{side}_{tip}_tip")] = pose[:, :3, 3]
    return states
