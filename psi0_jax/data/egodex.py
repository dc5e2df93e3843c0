"""Reader for EgoDex HDF5 episodes (30 Hz egocentric hand tracking) into `egodex48` states.

File format (one episode per file, `<root>/<task>/<index>.hdf5`):

- `transforms/<joint>`: float (T, 4, 4) SE(3) poses in the ARKit world frame (y up, metres),
  ARKit joint names (`camera`, `leftHand`, `leftThumbTip`, ...).
- `confidences/<joint>`: float (T,) tracking confidence in [0, 1]; optional in EgoDex, so a
  joint without one counts as fully confident. A NaN value (a frame without a confidence)
  counts as confidence 0 and loss weight 0 (`Episode.frame_weights`): the frame stays, so the
  file is not refused, but it teaches nothing as an action target.
- file attributes: `llm_description` (the task text); reversible tasks also carry
  `llm_description2` and `which_llm_description` ("1" or "2") saying which one the clip shows.

Each frame becomes one 48-D vector in `EGODEX48` order: per hand (left, then right) wrist
position (3), wrist rotation as columns 0 and 1 of its rotation matrix (6), and the thumb,
index, middle, ring and little fingertip positions (15).

Frame convention: when `transforms/camera` exists, every pose is expressed in the camera frame
of the same frame, `inverse(camera_T[t]) @ joint_T[t]`. Egocentric coordinates are what a
robot's head camera sees, so they transfer across people, rooms and walking directions, while
ARKit's world origin is arbitrary per recording. Without a camera the world frame is kept.

Video: beside each HDF5 file lies an MP4 of the egocentric camera with the same stem
(`<task>/<index>.mp4`), at the same 30 Hz, aligned by frame index (video frame k shows pose
sample k). `read_episode(..., images=True)` decodes it (optionally resized) into `images`,
one frame per returned pose sample. Recordings may differ by one frame at the end (the two
streams stop a sample apart), so up to one extra frame on either side is dropped; a larger
difference, or a video clock that strays from 30 Hz by more than half a frame, means the two
files do not belong together, and reading stops with an error naming them.

Every malformed input raises `EgoDexFormatError` (or, for the video file, `VideoFormatError`)
naming the file, the field and what was expected, before any array reaches training.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping

import h5py
import numpy as np
from jaxtyping import Float, UInt8

from psi0_jax.data.episodes import EpisodeFormatError
from psi0_jax.data.layouts import EGODEX48, FINGERTIPS, HANDS
from psi0_jax.data.video import VideoFormatError, read_video

FPS = 30.0  # EgoDex samples poses and video frames at 30 Hz
VIDEO_SUFFIX = ".mp4"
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
    # float32 loss weight per frame: 0 where a hand joint's confidence is NaN (the tracker
    # gave none), else 1; None reads as all ones.
    frame_weights: Float[np.ndarray, " T"] | None = None
    # Egocentric RGB frame per pose sample (uint8), or None unless read with images=True.
    images: UInt8[np.ndarray, "T H W 3"] | None = None

    @property
    def num_frames(self) -> int:
        return int(self.states.shape[0])


def video_path(path: str | os.PathLike) -> str:
    """The MP4 beside an episode's HDF5 file: same folder, same stem."""
    return os.path.splitext(os.fspath(path))[0] + VIDEO_SUFFIX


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


def read_episode(
    path: str | os.PathLike, egocentric: bool = True, images: bool = False,
    image_size: tuple[int, int] | None = None,
) -> Episode:
    """Read one EgoDex file into egodex48 states; `egocentric=False` keeps the world frame.

    `images=True` also decodes the MP4 beside it into `Episode.images`, resized to
    `image_size` (height, width; None keeps the recorded size, 1080p for real EgoDex, so pass
    one for anything longer than a clip). The episode then holds the pose samples that have a
    frame (see the module doc on alignment).
    """
    path = os.fspath(path)
    try:
        with h5py.File(path, "r") as f:
            episode = _read_open_file(f, path, egocentric)
    except EgoDexFormatError:
        raise
    except (OSError, KeyError, RuntimeError) as err:
        # h5py reports truncated or corrupt files as OSError (sometimes KeyError/RuntimeError
        # for damaged object headers), either at open or at the first read of a dataset.
        raise EgoDexFormatError(
            path, "/", f"a readable HDF5 file; it is truncated or corrupt ({err})"
        ) from err
    return _with_images(episode, image_size) if images else episode


def _with_images(episode: Episode, image_size: tuple[int, int] | None) -> Episode:
    mp4 = video_path(episode.path)
    video = read_video(mp4, size=image_size)
    poses, frames = episode.num_frames, video.num_frames
    if abs(poses - frames) > 1:
        raise EgoDexFormatError(
            episode.path, "video",
            f"one frame per pose sample (give or take one) in {mp4}: the HDF5 file has {poses} "
            f"pose samples, the video {frames} frames",
        )
    count = min(poses, frames)
    check_video_clock(mp4, video.timestamps[:count])
    weights = None if episode.frame_weights is None else episode.frame_weights[:count]
    return dataclasses.replace(episode, states=episode.states[:count],
                               confidences=episode.confidences[:count],
                               frame_weights=weights, images=video.frames[:count])


def check_video_clock(path: str, timestamps: Float[np.ndarray, " T"], fps: float = FPS) -> None:
    """Frame k must show at t_0 + k / fps within half a frame: index alignment assumes it."""
    expected = timestamps[0] + np.arange(timestamps.size) / fps
    drift = np.abs(timestamps - expected)
    late = np.flatnonzero(drift > 0.5 / fps)
    if late.size:
        k = int(late[0])
        raise VideoFormatError(
            path, "timestamps",
            f"a {fps:g} Hz clock (frame k at t0 + k/{fps:g} s, within half a frame) to align "
            f"frames with pose samples by index; frame {k} is at {timestamps[k]:.4f} s, not "
            f"{expected[k]:.4f} s",
        )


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
    confidences, frame_weights = _read_confidences(f, path, num_frames)
    instruction = _read_instruction(f.attrs, path)
    return Episode(path=path, states=states, confidences=confidences, instruction=instruction,
                   frame_weights=frame_weights)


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


def _read_confidences(
    f: h5py.File, path: str, num_frames: int
) -> tuple[Float[np.ndarray, " T"], Float[np.ndarray, " T"]]:
    """Per frame: the lowest hand-joint confidence, and the loss weight (0 where one is NaN)."""
    confidence = np.ones(num_frames, np.float64)
    known = np.ones(num_frames, bool)
    for joint in HAND_JOINTS:
        field = f"confidences/{joint}"
        if field not in f:
            continue  # EgoDex ships confidences for most but not all clips
        node = f[field]
        if not isinstance(node, h5py.Dataset) or node.shape != (num_frames,):
            shape = getattr(node, "shape", "a group")
            raise EgoDexFormatError(path, field, f"shape ({num_frames},), got {shape}")
        values = node[()].astype(np.float64)
        # A NaN is a frame the tracker gave no confidence for: trust it least (confidence 0,
        # loss weight 0) rather than refuse a file whose poses are fine. An infinity is no
        # such gap, and is refused below.
        missing = np.isnan(values)
        known &= ~missing
        values = np.where(missing, 0.0, values)
        if not np.isfinite(values).all():
            raise EgoDexFormatError(path, field, "finite confidences, got inf")
        if values.min() < 0.0 or values.max() > 1.0:
            raise EgoDexFormatError(
                path, field, f"values in [0, 1], got [{values.min():.3g}, {values.max():.3g}]"
            )
        confidence = np.minimum(confidence, values)
    return confidence.astype(np.float32), known.astype(np.float32)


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
