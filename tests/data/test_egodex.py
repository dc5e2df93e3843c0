from __future__ import annotations

import os

import h5py
import numpy as np
import pytest

from psi0_jax.data.egodex import (
    HAND_JOINTS,
    EgoDexFormatError,
    Episode,
    find_episode_files,
    read_episode,
    video_path,
)
from psi0_jax.data.layouts import EGODEX48, FINGERTIPS, HANDS
from psi0_jax.data.synthetic_egodex import (
    TASK_NAMES,
    VIDEO_SIZE,
    project_to_pixels,
    so3_exp,
    write_synthetic_dataset,
)
from psi0_jax.data.video import VideoFormatError, frame_timestamps, read_frames, write_video
from tests.data.conftest import EPISODE_LEN, NUM_EPISODES


def test_generated_files_read_back(dataset_root):
    root, paths = dataset_root
    assert find_episode_files(root) == paths
    assert len(paths) == NUM_EPISODES
    # root/<task>/<i>.hdf5 with one folder per task used.
    assert {os.path.basename(os.path.dirname(p)) for p in paths} <= set(TASK_NAMES)
    for path in paths:
        episode = read_episode(path)
        assert isinstance(episode, Episode)
        assert episode.path == path
        assert episode.states.shape == (EPISODE_LEN, EGODEX48.dim) == (EPISODE_LEN, 48)
        assert episode.states.dtype == np.float32
        assert episode.confidences.shape == (EPISODE_LEN,)
        assert episode.confidences.dtype == np.float32
        assert ((0 <= episode.confidences) & (episode.confidences <= 1)).all()
        assert np.isfinite(episode.states).all()
        assert episode.instruction and episode.instruction == episode.instruction.strip()


def test_file_has_real_format_fields(dataset_root):
    _, paths = dataset_root
    with h5py.File(paths[0], "r") as f:
        for joint in (*HAND_JOINTS, "camera", "leftForearm", "rightForearm"):
            assert f[f"transforms/{joint}"].shape == (EPISODE_LEN, 4, 4)
        for joint in HAND_JOINTS:
            assert f[f"confidences/{joint}"].shape == (EPISODE_LEN,)
        assert "llm_description" in f.attrs


def test_rot6d_columns_are_unit_and_orthogonal(dataset_root):
    _, paths = dataset_root
    for path in paths:
        states = read_episode(path).states
        for side in HANDS:
            rot6d = states[:, EGODEX48.slice(f"{side}_wrist_rot6d")]
            col0, col1 = rot6d[:, :3], rot6d[:, 3:]
            np.testing.assert_allclose(np.linalg.norm(col0, axis=-1), 1.0, atol=1e-5)
            np.testing.assert_allclose(np.linalg.norm(col1, axis=-1), 1.0, atol=1e-5)
            np.testing.assert_allclose(np.sum(col0 * col1, axis=-1), 0.0, atol=1e-5)


def test_motion_is_plausible_and_smooth(dataset_root):
    _, paths = dataset_root
    for path in paths:
        states = read_episode(path).states
        for side in HANDS:
            wrist = states[:, EGODEX48.slice(f"{side}_wrist_pos")]
            # Hands in front of the camera (ARKit cameras look along -z), within arm's reach.
            assert (wrist[:, 2] < 0).all() and (np.linalg.norm(wrist, axis=-1) < 1.2).all()
            for tip in FINGERTIPS:
                tip_pos = states[:, EGODEX48.slice(f"{side}_{tip}_tip")]
                assert (np.linalg.norm(tip_pos - wrist, axis=-1) < 0.25).all()
        # 30 Hz: no state coordinate jumps more than a few cm (or 0.1 of a unit) per frame.
        assert np.abs(np.diff(states, axis=0)).max() < 0.15


def test_generator_is_deterministic_and_tasks_differ(tmp_path):
    a, b, c = (write_synthetic_dataset(tmp_path / name, 5, 30, seed=seed, video=False)
               for name, seed in (("a", 3), ("b", 3), ("c", 4)))
    for pa, pb, pc in zip(a, b, c, strict=True):
        ea, eb, ec = read_episode(pa), read_episode(pb), read_episode(pc)
        np.testing.assert_array_equal(ea.states, eb.states)
        np.testing.assert_array_equal(ea.confidences, eb.confidences)
        assert ea.instruction == eb.instruction
        assert not np.allclose(ea.states, ec.states)
    instructions = {read_episode(p).instruction for p in a}
    assert len(instructions) == 5  # five tasks, five different texts


def _rigid(rotvec, translation) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = so3_exp(np.asarray(rotvec, float))
    out[:3, 3] = translation
    return out


def _write_file(path, poses: dict[str, np.ndarray], attrs=None, confidences=None):
    with h5py.File(path, "w") as f:
        for joint, pose in poses.items():
            f.create_dataset(f"transforms/{joint}", data=pose)
        for joint, conf in (confidences or {}).items():
            f.create_dataset(f"confidences/{joint}", data=conf)
        for key, value in (attrs if attrs is not None else {"llm_description": "x"}).items():
            f.attrs[key] = value


def test_egocentric_transform_on_hand_built_case(tmp_path):
    num_frames = 3
    camera = np.stack([_rigid([0, 0.3 * t, 0.2], [1.0 + t, 2.0, -3.0]) for t in range(num_frames)])
    # Known hand poses in the camera frame, mapped to the world through the camera.
    in_camera = {}
    for k, joint in enumerate(HAND_JOINTS):
        in_camera[joint] = np.stack([
            _rigid([0.1 * k, -0.2, 0.05 * t], [0.01 * k, -0.2 + 0.01 * t, -0.5])
            for t in range(num_frames)
        ])
    world = {joint: camera @ pose for joint, pose in in_camera.items()}
    path = tmp_path / "hand_built.hdf5"
    _write_file(path, {"camera": camera, **world}, attrs={"llm_description": "  Do it.  "})

    episode = read_episode(path)
    assert episode.instruction == "Do it."
    np.testing.assert_allclose(episode.confidences, 1.0)  # no confidences stored
    wrist = in_camera["leftHand"]
    states = episode.states
    np.testing.assert_allclose(states[:, EGODEX48.slice("left_wrist_pos")], wrist[:, :3, 3],
                               atol=1e-6)
    expected_rot6d = np.concatenate([wrist[:, :3, 0], wrist[:, :3, 1]], axis=-1)
    np.testing.assert_allclose(states[:, EGODEX48.slice("left_wrist_rot6d")], expected_rot6d,
                               atol=1e-6)
    np.testing.assert_allclose(states[:, EGODEX48.slice("right_little_tip")],
                               in_camera["rightLittleFingerTip"][:, :3, 3], atol=1e-6)
    # World frame on request: the raw translations.
    world_states = read_episode(path, egocentric=False).states
    np.testing.assert_allclose(world_states[:, EGODEX48.slice("right_wrist_pos")],
                               world["rightHand"][:, :3, 3], atol=1e-5)


def test_reversible_task_picks_described_direction(tmp_path):
    poses = {joint: np.tile(np.eye(4), (2, 1, 1)) for joint in HAND_JOINTS}
    path = tmp_path / "rev.hdf5"
    _write_file(path, poses, attrs={"llm_description": "open it", "llm_description2": "close it",
                                    "which_llm_description": "2", "llm_type": "reversible"})
    assert read_episode(path).instruction == "close it"


@pytest.fixture
def valid_file(tmp_path):
    return write_synthetic_dataset(tmp_path / "src", 1, 20, seed=1)[0]


def _break_missing_joint(path):
    with h5py.File(path, "a") as f:
        del f["transforms/leftThumbTip"]
    return "transforms/leftThumbTip"


def _break_truncated(path):
    with open(path, "rb") as f:
        data = f.read()
    with open(path, "wb") as f:
        f.write(data[: len(data) // 2])
    return "/"


def _break_nan(path):
    with h5py.File(path, "a") as f:
        pose = f["transforms/rightHand"][()]
        pose[5, 0, 3] = np.nan
        f["transforms/rightHand"][...] = pose
    return "transforms/rightHand"


def _break_shape(path):
    with h5py.File(path, "a") as f:
        pose = f["transforms/leftIndexFingerTip"][()]
        del f["transforms/leftIndexFingerTip"]
        f.create_dataset("transforms/leftIndexFingerTip", data=pose[:, :3, :])
    return "transforms/leftIndexFingerTip"


def _break_frames(path):
    with h5py.File(path, "a") as f:
        pose = f["transforms/rightRingFingerTip"][()]
        del f["transforms/rightRingFingerTip"]
        f.create_dataset("transforms/rightRingFingerTip", data=pose[:-3])
    return "transforms/rightRingFingerTip"


def _break_description(path):
    with h5py.File(path, "a") as f:
        del f.attrs["llm_description"]
    return "llm_description"


def _break_camera_frames(path):
    with h5py.File(path, "a") as f:
        pose = f["transforms/camera"][()]
        del f["transforms/camera"]
        f.create_dataset("transforms/camera", data=pose[:-1])
    return "transforms/camera"


def _break_confidence(path):
    # An infinity is corrupt data (a NaN is a missing value, weighted 0 instead).
    with h5py.File(path, "a") as f:
        f["confidences/leftHand"][3] = np.inf
    return "confidences/leftHand"


@pytest.mark.parametrize(
    "breaker",
    [_break_missing_joint, _break_truncated, _break_nan, _break_shape, _break_frames,
     _break_description, _break_camera_frames, _break_confidence],
    ids=lambda fn: fn.__name__.removeprefix("_break_"),
)
def test_broken_file_errors_name_file_and_field(valid_file, breaker):
    field = breaker(valid_file)
    with pytest.raises(EgoDexFormatError) as info:
        read_episode(valid_file)
    message = str(info.value)
    assert os.path.basename(valid_file) in message and valid_file in message
    assert field in message
    assert info.value.field.endswith(field) or info.value.field == field
    assert "expected" in message


def test_wrong_shape_message_says_expected_shape(valid_file):
    _break_shape(valid_file)
    with pytest.raises(EgoDexFormatError, match=r"\(T, 4, 4\)"):
        read_episode(valid_file)


def test_find_episode_files_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no EgoDex episodes"):
        find_episode_files(tmp_path)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        find_episode_files(tmp_path / "nowhere")


# --------------------------------------------------------------------------------------------
# Video beside each episode
# --------------------------------------------------------------------------------------------


def test_generator_writes_one_video_frame_per_pose_sample(dataset_root, tmp_path):
    _, paths = dataset_root
    for path in paths:
        mp4 = video_path(path)
        assert mp4 == path.removesuffix(".hdf5") + ".mp4" and os.path.isfile(mp4)
        with h5py.File(path, "r") as f:
            num_poses = f["transforms/leftHand"].shape[0]
        timestamps = frame_timestamps(mp4)
        assert timestamps.size == num_poses == EPISODE_LEN
        np.testing.assert_allclose(timestamps, np.arange(EPISODE_LEN) / 30.0, atol=1e-9)
    assert read_frames(video_path(paths[0]), [0]).shape == (1, *VIDEO_SIZE, 3)
    without = write_synthetic_dataset(tmp_path / "poses_only", 1, 10, seed=0, video=False)
    assert not os.path.exists(video_path(without[0]))
    with pytest.raises(ValueError, match="even"):
        write_synthetic_dataset(tmp_path / "odd", 1, 10, video_size=(48, 63))


def test_rendered_hands_sit_where_the_egocentric_states_put_them(dataset_root):
    # The wrist discs (left red, right blue) lie at the pixels the states project to, frame
    # by frame: the video shows what the states encode, aligned by index.
    _, paths = dataset_root
    hits = total = 0
    for path in paths:
        episode = read_episode(path, images=True)
        for side, (hue, other) in {"left": (0, 2), "right": (2, 0)}.items():
            wrist = episode.states[:, EGODEX48.slice(f"{side}_wrist_pos")]
            row, column, _ = project_to_pixels(wrist, VIDEO_SIZE)
            row, column = np.round(row).astype(int), np.round(column).astype(int)
            inside = (row >= 0) & (row < VIDEO_SIZE[0]) & (column >= 0) & (column < VIDEO_SIZE[1])
            frames = np.flatnonzero(inside)
            pixel = episode.images[frames, row[frames], column[frames]].astype(int)
            hits += int(np.sum(pixel[:, hue] > pixel[:, other] + 60))
            total += frames.size
    assert total > 0.9 * 2 * NUM_EPISODES * EPISODE_LEN  # hands in view
    assert hits >= 0.97 * total, (hits, total)  # the other hand may pass in front


def _numbered_frames(count: int, size=(16, 16)) -> np.ndarray:
    """Frame k is a flat grey of 10 + 11 k, so its index can be read back from its colour."""
    assert 10 + 11 * (count - 1) <= 255
    grey = (10 + 11 * np.arange(count)).astype(np.uint8)
    return np.broadcast_to(grey[:, None, None, None], (count, *size, 3)).copy()


def _frame_numbers(images: np.ndarray) -> np.ndarray:
    return np.round((images.mean(axis=(1, 2, 3)) - 10) / 11).astype(int)


@pytest.mark.parametrize("extra", [-1, 0, 1])
def test_images_align_with_pose_samples_by_index(valid_file, extra):
    num_poses = read_episode(valid_file).num_frames
    write_video(video_path(valid_file), _numbered_frames(num_poses + extra), 30.0)
    episode = read_episode(valid_file, images=True, image_size=(8, 12))
    count = min(num_poses, num_poses + extra)  # one frame more or less: the tail is dropped
    assert episode.images.shape == (count, 8, 12, 3) and episode.images.dtype == np.uint8
    assert episode.states.shape[0] == episode.confidences.shape[0] == count
    np.testing.assert_array_equal(_frame_numbers(episode.images), np.arange(count))
    np.testing.assert_array_equal(episode.states, read_episode(valid_file).states[:count])
    assert read_episode(valid_file).images is None


@pytest.mark.parametrize("extra", [-2, 3])
def test_frame_count_mismatch_names_both_files_and_counts(valid_file, extra):
    num_poses = read_episode(valid_file).num_frames
    mp4 = video_path(valid_file)
    write_video(mp4, _numbered_frames(num_poses + extra), 30.0)
    with pytest.raises(EgoDexFormatError) as err:
        read_episode(valid_file, images=True)
    message = str(err.value)
    assert valid_file in message and mp4 in message
    assert f"{num_poses} pose samples" in message and f"{num_poses + extra} frames" in message


def test_video_clock_off_30_hz_is_refused(valid_file):
    num_poses = read_episode(valid_file).num_frames
    mp4 = video_path(valid_file)
    write_video(mp4, _numbered_frames(num_poses), 25.0)  # frame 3 shows 1/50 s late
    with pytest.raises(VideoFormatError, match="30 Hz.*frame 3 is at 0.1200 s") as err:
        read_episode(valid_file, images=True)
    assert err.value.path == mp4 and err.value.field == "timestamps"


def test_missing_video_is_an_error_only_when_images_are_asked_for(valid_file):
    os.remove(video_path(valid_file))
    assert read_episode(valid_file).images is None
    with pytest.raises(VideoFormatError, match="missing") as err:
        read_episode(valid_file, images=True)
    assert err.value.path == video_path(valid_file)
