"""Synthetic EgoDex-format episodes: smooth two-hand motion with task-specific styles.

The files follow the real format exactly (see `psi0_jax.data.egodex`), so the same reader,
loader and normaliser run on them; they let every stage train and be tested without the
(non-redistributable) real data.

The generator works in a body frame (ARKit axes: x right, y up, the person faces -z, metres)
and places each episode's body at a random position and heading in the world, as ARKit's world
origin is arbitrary per recording; a head camera sways and looks down at the hands. Each task
has its own motion primitive (reach-grasp-lift, tilt-to-pour, circular wiping, hand-over,
drawer pull or push), on top of per-task bands of low-frequency sinusoids and per-episode
jitter, so that the instruction text tells the model which kind of motion to produce.
Fingertips hang off the wrist through a small kinematic hand model whose fingers curl with a
smooth grasp parameter in [0, 1]. Everything is a deterministic function of `seed`.

Beside each HDF5 file goes the MP4 a real recording has (same stem, 30 Hz, one frame per pose
sample): the head camera's view of the hands, drawn as one filled disc per wrist and fingertip
(left hand red, right hand blue, fingertips lighter than wrists, nearer joints in front), the
keypoints projected with a fixed pinhole camera riding on the episode's head-camera pose. The
images thus show exactly what the egocentric states encode, so a vision model has something
real to read; `video=False` writes the poses alone.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable

import h5py
import numpy as np
from jaxtyping import Float, UInt8

from psi0_jax.data.egodex import (
    CAMERA_JOINT,
    DESCRIPTION2_ATTR,
    DESCRIPTION_ATTR,
    FPS,
    WHICH_DESCRIPTION_ATTR,
    fingertip_joint,
    invert_rigid,
    video_path,
    wrist_joint,
)
from psi0_jax.data.layouts import FINGERTIPS, HANDS
from psi0_jax.data.video import write_video

MIN_TASK_SECONDS = 3.0
# The System-2 tiny preset's camera size (configs.system2); H.264 needs even sizes.
VIDEO_SIZE = (64, 64)  # height, width

# Wrist orientation at rest in the body frame, palm down and fingers pointing forward.
# Hand-local axes: x along the fingers, y out of the back of the hand, z towards the thumb side
# of the right hand (columns are the local axes seen from the body frame).
_REST_WRIST = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])

# Hand model (wrist frame, metres): knuckle offset (along fingers, lateral) and finger length.
_FINGER_GEOMETRY = {
    "index": (0.095, 0.025, 0.075),
    "middle": (0.100, 0.005, 0.082),
    "ring": (0.095, -0.015, 0.076),
    "little": (0.085, -0.033, 0.062),
}
_THUMB_BASE = (0.035, 0.040)  # along fingers, lateral (towards the thumb side)
_THUMB_LENGTH = 0.065


@dataclasses.dataclass(frozen=True)
class _TaskTemplate:
    name: str
    descriptions: tuple[str, ...]  # phrasings of the task, one drawn per episode
    primitive: Callable[..., dict]  # (u [T], t [T] seconds, rng) -> per-hand motion deltas
    reverse_descriptions: tuple[str, ...] = ()  # non-empty: a reversible task (two directions)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _hand(pos=(0.0, 0.0, 0.0), rot=(0.0, 0.0, 0.0), grasp=0.2, length: int = 1) -> dict:
    """Motion of one hand: body-frame position offset, local axis-angle, grasp (each per frame)."""
    def per_frame(value, width):
        value = np.asarray(value, np.float64)
        return np.broadcast_to(value, (length, width) if width else (length,)).copy()

    return {"pos": per_frame(pos, 3), "rot": per_frame(rot, 3), "grasp": per_frame(grasp, 0)}


def _pick_cup_left(u, t, rng, reverse=False):
    del t, reverse
    n = u.size
    onset = rng.uniform(0.05, 0.2)
    reach = _smoothstep((u - onset) / 0.35)[:, None]
    lift = _smoothstep((u - onset - 0.45) / 0.3)[:, None]
    left = _hand(length=n)
    left["pos"] = reach * np.array([0.08, -0.15, -0.18]) + lift * np.array([0.0, 0.22, 0.06])
    left["rot"] = reach * np.array([0.0, 0.0, 0.5])  # wrist turns to wrap the cup
    left["grasp"] = 0.15 + 0.8 * _smoothstep((u - onset - 0.33) / 0.12)
    right = _hand(pos=(0.08, -0.12, 0.15), grasp=0.3, length=n)  # resting by the side
    return {"left": left, "right": right}


def _pour_right(u, t, rng, reverse=False):
    del t, reverse
    n = u.size
    onset = rng.uniform(0.1, 0.25)
    tilt = (_smoothstep((u - onset) / 0.25) - _smoothstep((u - onset - 0.45) / 0.25))[:, None]
    right = _hand(grasp=0.85, length=n)
    right["pos"] = tilt * np.array([-0.12, 0.08, -0.02])
    right["rot"] = tilt * np.array([rng.uniform(1.1, 1.6), 0.0, 0.0])  # roll about the fingers
    left = _hand(pos=(0.1, -0.05, -0.02), rot=(-1.2, 0.0, 0.0), grasp=0.7, length=n)
    return {"left": left, "right": right}


def _wipe_right(u, t, rng, reverse=False):
    del u, reverse
    n = t.size
    freq = rng.uniform(0.6, 1.0)  # circles per second
    radius = rng.uniform(0.06, 0.1)
    phase = rng.uniform(0.0, 2 * np.pi)
    angle = 2 * np.pi * freq * t + phase
    right = _hand(grasp=0.05, length=n)
    right["pos"] = np.stack([radius * np.cos(angle), np.full(n, -0.12), radius * np.sin(angle)], -1)
    left = _hand(pos=(-0.05, -0.12, 0.05), grasp=0.2, length=n)
    return {"left": left, "right": right}


def _handover(u, t, rng, reverse=False):
    del t, reverse
    n = u.size
    onset = rng.uniform(0.05, 0.15)
    meet = (_smoothstep((u - onset) / 0.35) - 0.7 * _smoothstep((u - 0.7) / 0.25))[:, None]
    left = _hand(grasp=0.9, length=n)
    right = _hand(grasp=0.2, length=n)
    left["pos"] = meet * np.array([0.17, 0.06, -0.06])
    right["pos"] = meet * np.array([-0.17, 0.06, -0.06])
    left["rot"] = meet * np.array([-1.4, 0.0, 0.0])  # palms turn to face each other
    right["rot"] = meet * np.array([1.4, 0.0, 0.0])
    swap = _smoothstep((u - onset - 0.4) / 0.15)
    right["grasp"] = 0.2 + 0.7 * swap
    left["grasp"] = 0.9 - 0.75 * _smoothstep((u - onset - 0.5) / 0.12)
    return {"left": left, "right": right}


def _drawer_right(u, t, rng, reverse=False):
    del t
    n = u.size
    onset = rng.uniform(0.05, 0.15)
    near, far = 0.0, -0.22  # handle depth with the drawer open / closed
    start, end = (far, near) if not reverse else (near, far)
    reach = _smoothstep((u - onset) / 0.25)[:, None]
    move = _smoothstep((u - onset - 0.35) / 0.35)
    right = _hand(length=n)
    right["pos"] = reach * np.array([0.0, -0.18, 0.0])
    right["pos"][:, 2] = reach[:, 0] * (start + (end - start) * move)
    right["rot"] = np.array([0.0, 0.0, -0.3]) * reach
    grip = _smoothstep((u - onset - 0.25) / 0.1) - _smoothstep((u - onset - 0.75) / 0.1)
    right["grasp"] = 0.1 + 0.8 * grip
    left = _hand(pos=(-0.02, -0.12, 0.15), grasp=0.3, length=n)
    return {"left": left, "right": right}


TASKS: tuple[_TaskTemplate, ...] = (
    _TaskTemplate(
        "pick_cup_left",
        ("pick up the cup with the left hand", "grab the cup using your left hand",
         "lift the cup off the table with the left hand"),
        _pick_cup_left,
    ),
    _TaskTemplate(
        "pour_right",
        ("pour water from the bottle into the glass", "tilt the bottle with the right hand to pour",
         "pour the drink into the glass held in the left hand"),
        _pour_right,
    ),
    _TaskTemplate(
        "wipe_table_right",
        ("wipe the table with the right hand", "clean the table surface in circles",
         "scrub the table with a cloth in the right hand"),
        _wipe_right,
    ),
    _TaskTemplate(
        "handover_left_to_right",
        ("pass the block from the left hand to the right hand",
         "hand the block over from left to right"),
        _handover,
    ),
    _TaskTemplate(
        "open_close_drawer",
        ("pull the drawer open with the right hand", "open the drawer"),
        _drawer_right,
        reverse_descriptions=("push the drawer closed with the right hand", "close the drawer"),
    ),
)

TASK_NAMES = tuple(task.name for task in TASKS)
# Rest wrist positions in the body frame (left, right): in front of the belly, elbows bent.
_REST_WRIST_POS = {"left": np.array([-0.2, 1.1, -0.38]), "right": np.array([0.2, 1.1, -0.38])}
_SHOULDER_POS = {"left": np.array([-0.18, 1.42, 0.0]), "right": np.array([0.18, 1.42, 0.0])}


def so3_exp(axis_angle: Float[np.ndarray, "*B 3"]) -> Float[np.ndarray, "*B 3 3"]:
    """Rotation matrices from axis-angle vectors (Rodrigues), exact at zero angle."""
    angle = np.linalg.norm(axis_angle, axis=-1)[..., None, None]
    x, y, z = np.moveaxis(axis_angle, -1, 0)
    zero = np.zeros_like(x)
    skew = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*x.shape, 3, 3)
    safe = np.where(angle > 1e-8, angle, 1.0)
    # sin(a)/a and (1 - cos a)/a^2 fall back to their limits 1 and 1/2 near zero.
    a = np.where(angle > 1e-8, np.sin(safe) / safe, 1.0)
    b = np.where(angle > 1e-8, (1.0 - np.cos(safe)) / safe**2, 0.5)
    return np.eye(3) + a * skew + b * (skew @ skew)


def _se3(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    out = np.zeros((*translation.shape[:-1], 4, 4))
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def _sinusoids(rng, t, amplitude, freq_range, width):
    """Sum of 3 random sinusoids per coordinate: smooth, band-limited, never repeating exactly."""
    freqs = rng.uniform(*freq_range, size=(3, width))
    phases = rng.uniform(0, 2 * np.pi, size=(3, width))
    amps = amplitude * rng.uniform(0.3, 1.0, size=(3, width)) / 3.0
    return np.sum(amps * np.sin(2 * np.pi * freqs * t[:, None, None] + phases), axis=1)


def _fingertips(side: str, wrist: np.ndarray, grasp: np.ndarray) -> dict[str, np.ndarray]:
    """World fingertip poses from wrist poses [T, 4, 4] and grasp [T] (0 open, 1 closed)."""
    lateral_sign = 1.0 if side == "right" else -1.0  # mirror the hand model for the left hand
    tips = {}
    curl = 1.7 * grasp  # total flexion angle of a finger, radians
    for tip in FINGERTIPS:
        if tip == "thumb":
            along, lateral = _THUMB_BASE
            # The thumb swings across the palm towards the fingers as the hand closes.
            swing = 0.3 + 0.9 * grasp
            local = np.stack([
                along + _THUMB_LENGTH * np.cos(swing) * 0.8,
                -_THUMB_LENGTH * 0.4 * grasp,
                lateral_sign * (lateral + _THUMB_LENGTH * np.sin(0.5 * np.pi - swing) * 0.6),
            ], -1)
        else:
            along, lateral, length = _FINGER_GEOMETRY[tip]
            # Fingers curl towards the palm (-y); the tip traces a circle around the knuckle.
            local = np.stack([
                along + length * np.cos(curl),
                -length * np.sin(curl),
                np.full_like(curl, lateral_sign * lateral),
            ], -1)
        position = wrist[:, :3, :3] @ local[..., None]
        tips[tip] = _se3(wrist[:, :3, :3], position[..., 0] + wrist[:, :3, 3])
    return tips


def _confidence(rng, t: np.ndarray, dropout: tuple[int, int] | None) -> np.ndarray:
    """High confidence with a slow wobble, lowered over a hand's tracking dropout if any."""
    base = 0.93 + 0.04 * np.sin(2 * np.pi * rng.uniform(0.1, 0.5) * t + rng.uniform(0, 6.3))
    if dropout is not None:
        start, stop = dropout
        base[start:stop] = rng.uniform(0.05, 0.3)
    return np.clip(base, 0.0, 1.0)


def _side_of(joint: str) -> str | None:
    return next((side for side in HANDS if joint.startswith(side)), None)


def _dropouts(rng, num_frames: int) -> dict[str, tuple[int, int] | None]:
    """Per hand, sometimes a short window where tracking fails (e.g. the hand leaves the view)."""
    out: dict[str, tuple[int, int] | None] = {}
    for side in HANDS:
        out[side] = None
        if rng.random() < 0.2 and num_frames > 12:
            start = int(rng.integers(0, num_frames - 8))
            out[side] = (start, start + int(rng.integers(3, 8)))
    return out


def _episode(seed: int, index: int, episode_len: int) -> tuple[_TaskTemplate, dict, dict]:
    """Poses (joint -> [T, 4, 4] world) and attributes of episode `index`."""
    task_id = index % len(TASKS)
    task = TASKS[task_id]
    style_rng = np.random.default_rng([seed, 1, task_id])  # shared by every episode of a task
    rng = np.random.default_rng([seed, 2, index])
    frames = np.arange(episode_len, dtype=np.float64)
    t = frames / FPS
    # Task progress in [0, 1]: the primitive plays over the episode, but never faster than
    # over MIN_TASK_SECONDS, so short episodes show part of a task at a human speed.
    u = t / max(t[-1], MIN_TASK_SECONDS)

    reverse = bool(task.reverse_descriptions) and rng.random() < 0.5
    motion = task.primitive(u, t, rng, reverse=reverse)

    # Body placement: a random spot and heading in the ARKit world frame.
    heading = rng.uniform(-np.pi, np.pi)
    body_to_world = _se3(so3_exp(np.array([0.0, heading, 0.0])),
                         np.array([rng.uniform(-2, 2), rng.uniform(-0.1, 0.1), rng.uniform(-2, 2)]))

    body_poses: dict[str, np.ndarray] = {}
    grasps = {}
    for side in HANDS:
        style_pos = style_rng.uniform(0.01, 0.03)
        style_freq = (style_rng.uniform(0.1, 0.3), style_rng.uniform(0.5, 1.2))
        position = (
            _REST_WRIST_POS[side]
            + rng.uniform(-0.03, 0.03, size=3)
            + motion[side]["pos"]
            + _sinusoids(rng, t, style_pos, style_freq, 3)
        )
        axis_angle = motion[side]["rot"] + _sinusoids(rng, t, 0.12, style_freq, 3)
        rotation = _REST_WRIST @ so3_exp(axis_angle)
        body_poses[wrist_joint(side)] = _se3(rotation, position)
        grasp = motion[side]["grasp"] + _sinusoids(rng, t, 0.08, style_freq, 1)[:, 0]
        grasps[side] = np.clip(grasp, 0.0, 1.0)
        along_fingers = rotation[:, :, 0]
        body_poses[f"{side}Forearm"] = _se3(rotation, position - 0.25 * along_fingers)
        body_poses[f"{side}Shoulder"] = _se3(np.broadcast_to(np.eye(3), rotation.shape),
                                             np.broadcast_to(_SHOULDER_POS[side], position.shape))
    for side in HANDS:
        for tip, pose in _fingertips(side, body_poses[wrist_joint(side)], grasps[side]).items():
            body_poses[fingertip_joint(side, tip)] = pose
        # A knuckle joint as real files have: the fingertip's base on the hand model.
        wrist = body_poses[wrist_joint(side)]
        knuckle = wrist[:, :3, :3] @ np.array([0.095, 0.0, 0.0]) + wrist[:, :3, 3]
        body_poses[f"{side}IndexFingerKnuckle"] = _se3(wrist[:, :3, :3], knuckle)
    hip = np.broadcast_to(np.array([0.0, 1.0, 0.0]), (episode_len, 3))
    body_poses["hip"] = _se3(np.broadcast_to(np.eye(3), (episode_len, 3, 3)), hip)

    # Head camera: looks down at the hands (ARKit cameras look along their -z) and sways.
    cam_angles = np.stack([
        -0.6 + _sinusoids(rng, t, 0.06, (0.1, 0.4), 1)[:, 0],
        _sinusoids(rng, t, 0.2, (0.05, 0.3), 1)[:, 0],
        np.zeros(episode_len),
    ], -1)
    cam_rot = so3_exp(cam_angles * np.array([0.0, 1.0, 0.0])) @ so3_exp(
        cam_angles * np.array([1.0, 0.0, 0.0]))
    cam_pos = np.array([0.0, 1.6, 0.05]) + _sinusoids(rng, t, 0.02, (0.1, 0.5), 3)
    body_poses[CAMERA_JOINT] = _se3(cam_rot, cam_pos)

    world_poses = {joint: body_to_world @ pose for joint, pose in body_poses.items()}
    dropouts = _dropouts(rng, episode_len)
    confidences = {
        joint: _confidence(rng, t, dropouts.get(_side_of(joint)))
        for joint in world_poses if joint != CAMERA_JOINT
    }
    attrs = {
        DESCRIPTION_ATTR: task.descriptions[int(rng.integers(len(task.descriptions)))],
        "task": task.name,
        "llm_type": "reversible" if task.reverse_descriptions else "simple",
        "environment": "synthetic",
    }
    if task.reverse_descriptions:
        attrs[DESCRIPTION2_ATTR] = task.reverse_descriptions[
            int(rng.integers(len(task.reverse_descriptions)))]
        attrs[WHICH_DESCRIPTION_ATTR] = "2" if reverse else "1"
    return task, world_poses, {"confidences": confidences, "attrs": attrs}


# Rendering: a pinhole camera with a 60 degree horizontal field of view, which frames the
# hands' workspace (about 0.4 m wide at 0.6 m) at a few pixels per joint in a 64-pixel frame;
# discs of a fixed metric radius, so that nearer joints look bigger.
_HORIZONTAL_FOV = np.deg2rad(60.0)
# Principal point a quarter of the way down the frame (an off-centre sensor crop): the head
# camera's axis points above the hands, which sit 15 to 30 degrees below it, so a centred
# principal point would cut them at the bottom edge.
_PRINCIPAL_ROW = 0.25
_NEAR = 0.05  # metres; joints closer to (or behind) the camera are not drawn
_DISC_RADIUS = {"wrist": 0.03, "tip": 0.014}  # metres
_HAND_RGB = {"left": np.array([220.0, 50.0, 40.0]), "right": np.array([40.0, 80.0, 220.0])}
_TIP_LIGHTEN = 0.45  # fingertips blend this far towards white, so they read apart from wrists


def _render_joints() -> tuple[list[str], np.ndarray, np.ndarray]:
    """Drawn joints (ARKit names), their disc radii in metres and their colours (uint8 RGB)."""
    names, radii, colours = [], [], []
    for side in HANDS:
        names.append(wrist_joint(side))
        radii.append(_DISC_RADIUS["wrist"])
        colours.append(_HAND_RGB[side])
        for tip in FINGERTIPS:
            names.append(fingertip_joint(side, tip))
            radii.append(_DISC_RADIUS["tip"])
            colours.append(_HAND_RGB[side] + _TIP_LIGHTEN * (255.0 - _HAND_RGB[side]))
    return names, np.array(radii), np.round(np.array(colours)).astype(np.uint8)


def _background(height: int, width: int) -> UInt8[np.ndarray, "H W 3"]:
    """A fixed vertical grey-to-beige gradient: a plain scene the discs stand out from."""
    top, bottom = np.array([150.0, 150.0, 155.0]), np.array([200.0, 185.0, 160.0])
    mix = np.linspace(0.0, 1.0, height)[:, None, None]
    return np.broadcast_to((1 - mix) * top + mix * bottom, (height, width, 3)).astype(np.uint8)


def project_to_pixels(
    points: Float[np.ndarray, "*B 3"], size: tuple[int, int] = VIDEO_SIZE
) -> tuple[Float[np.ndarray, "*B"], Float[np.ndarray, "*B"], Float[np.ndarray, "*B"]]:
    """Row, column and depth of camera-frame points in the rendering camera's image.

    ARKit cameras look along their -z with y up, so a point at (x, y, z) with depth -z lands
    at column cx + f x / -z and row cy - f y / -z. Depths at or behind the camera give
    finite but meaningless pixels; callers test the depth.
    """
    height, width = size
    depth = -points[..., 2]
    safe_depth = np.where(depth > _NEAR, depth, 1.0)
    focal = 0.5 * width / np.tan(0.5 * _HORIZONTAL_FOV)
    column = (width - 1) / 2 + focal * points[..., 0] / safe_depth
    row = _PRINCIPAL_ROW * (height - 1) - focal * points[..., 1] / safe_depth
    return row, column, depth


def render_hand_frames(
    poses: dict[str, Float[np.ndarray, "T 4 4"]], size: tuple[int, int] = VIDEO_SIZE
) -> UInt8[np.ndarray, "T H W 3"]:
    """The head camera's view of the hand keypoints, one RGB frame per pose sample.

    `poses` holds world poses by ARKit name, `camera` included.
    """
    height, width = size
    names, radii, colours = _render_joints()
    world_to_camera = invert_rigid(poses[CAMERA_JOINT])
    points = np.stack([poses[name][:, :3, 3] for name in names], axis=1)  # [T, J, 3]
    camera = (np.einsum("tij,tkj->tki", world_to_camera[:, :3, :3], points)
              + world_to_camera[:, None, :3, 3])
    row, column, depth = project_to_pixels(camera, size)
    visible = depth > _NEAR
    safe_depth = np.where(visible, depth, 1.0)
    focal = 0.5 * width / np.tan(0.5 * _HORIZONTAL_FOV)
    # At least ~one pixel across, so a far joint never vanishes between pixel centres; at most
    # an eighth of the frame, so a joint at the lens stays a bounded patch to draw.
    max_radius = max(1, max(height, width) // 8)
    radius = np.clip(focal * radii / safe_depth, 0.75, max_radius)

    # Each disc covers pixels of a (2R+1)^2 patch around its centre; the patches of all discs
    # at once are far fewer pixels than every disc tested against the whole frame.
    num_frames, num_joints = depth.shape
    offsets = np.arange(-max_radius, max_radius + 1)
    patch_rows = (np.round(row)[..., None, None] + offsets[:, None]).astype(np.int64)
    patch_cols = (np.round(column)[..., None, None] + offsets[None, :]).astype(np.int64)
    covers = (((patch_rows - row[..., None, None]) ** 2 + (patch_cols - column[..., None, None]) ** 2
               <= radius[..., None, None] ** 2)
              & visible[..., None, None]
              & (patch_rows >= 0) & (patch_rows < height) & (patch_cols >= 0) & (patch_cols < width))
    patch_rows, patch_cols = np.broadcast_arrays(patch_rows, patch_cols)
    # A z-buffer of depth ranks (0 = the frame's nearest joint): every pixel keeps the nearest
    # disc that covers it, exactly, whatever order the discs are visited in.
    order = np.argsort(np.where(visible, depth, np.inf), axis=1)  # [T, J] joint of each rank
    rank = np.argsort(order, axis=1)  # [T, J] rank of each joint
    frame = np.broadcast_to(np.arange(num_frames)[:, None, None, None], covers.shape)
    ranks = np.broadcast_to(rank[..., None, None], covers.shape)
    nearest = np.full((num_frames, height, width), num_joints, np.int64)
    np.minimum.at(nearest, (frame[covers], patch_rows[covers], patch_cols[covers]), ranks[covers])
    hit = nearest < num_joints
    joint = np.take_along_axis(order, np.minimum(nearest, num_joints - 1).reshape(num_frames, -1),
                               axis=1).reshape(nearest.shape)
    return np.where(hit[..., None], colours[joint], _background(height, width))


def write_synthetic_dataset(
    root: str | os.PathLike, num_episodes: int, episode_len: int, seed: int = 0,
    video: bool = True, video_size: tuple[int, int] = VIDEO_SIZE,
) -> list[str]:
    """Write `num_episodes` EgoDex-format files under `root/<task>/<i>.hdf5`; sorted paths.

    Episode k belongs to task `k % len(TASKS)`, so every task appears once the count reaches the
    number of tasks. The same arguments always produce the same poses, confidences and text.
    With `video`, each file gets its `<i>.mp4` beside it, `video_size` (height, width; even).
    """
    if num_episodes <= 0 or episode_len <= 1:
        raise ValueError(
            f"need num_episodes > 0 and episode_len > 1, got {num_episodes} and {episode_len}"
        )
    if video and (len(video_size) != 2 or min(video_size) <= 0
                  or any(n % 2 for n in video_size)):
        raise ValueError(f"video_size must be an even (height, width) > 0 (H.264 in yuv420p), "
                         f"got {video_size!r}")
    root = os.fspath(root)
    paths = []
    for index in range(num_episodes):
        task, poses, extra = _episode(seed, index, episode_len)
        folder = os.path.join(root, task.name)
        os.makedirs(folder, exist_ok=True)
        path = os.path.join(folder, f"{index // len(TASKS)}.hdf5")
        if video:
            # Before the HDF5 file: an episode file never appears without its video.
            write_video(video_path(path), render_hand_frames(poses, video_size), FPS)
        # Write to a temporary name and rename, so an interrupted run never leaves a half file
        # that looks like a finished episode.
        partial = path + ".partial"
        with h5py.File(partial, "w") as f:
            for joint, pose in poses.items():
                f.create_dataset(f"transforms/{joint}", data=pose.astype(np.float32))
            for joint, confidence in extra["confidences"].items():
                f.create_dataset(f"confidences/{joint}", data=confidence.astype(np.float32))
            for key, value in extra["attrs"].items():
                f.attrs[key] = value
        os.replace(partial, path)
        paths.append(path)
    return sorted(paths)
