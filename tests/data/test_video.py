from __future__ import annotations

import numpy as np
import pytest

from psi0_jax.data.episodes import EpisodeFormatError
from psi0_jax.data.video import (
    VideoFormatError,
    frame_timestamps,
    read_frames,
    read_video,
    write_video,
)

T, H, W, FPS = 6, 32, 32, 30.0


def _frames(num_frames=T, height=H, width=W) -> np.ndarray:
    """Smooth moving gradients (what H.264 codes well), distinct per frame."""
    rows, cols = np.mgrid[0:height, 0:width]
    out = []
    for k in range(num_frames):
        out.append(np.stack([
            (cols * 6 + 25 * k) % 200 + 20,
            rows * 6 + 20,
            np.full_like(rows, 40 + 30 * k),
        ], -1))
    return np.asarray(out, np.uint8)


@pytest.fixture(scope="module")
def video_file(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("video") / "clip.mp4")
    frames = _frames()
    write_video(path, frames, FPS)
    return path, frames


def test_round_trip_is_close_with_exact_count_and_clock(video_file):
    path, frames = video_file
    video = read_video(path)
    assert video.frames.shape == frames.shape and video.frames.dtype == np.uint8
    assert video.num_frames == T
    error = np.abs(video.frames.astype(np.int32) - frames.astype(np.int32))
    assert error.mean() < 8.0, error.mean()  # lossy yuv420p H.264
    # Frame order survives: each decoded frame is nearest to its own original.
    distance = np.abs(video.frames[:, None].astype(np.int32) - frames[None].astype(np.int32))
    assert (distance.mean(axis=(2, 3, 4)).argmin(axis=1) == np.arange(T)).all()
    np.testing.assert_allclose(video.timestamps, np.arange(T) / FPS, atol=1e-9)
    np.testing.assert_allclose(frame_timestamps(path), np.arange(T) / FPS, atol=1e-9)


def test_the_same_frames_give_the_same_file(tmp_path):
    # Small textured frames: where x264's default assembly paths made each write differ.
    rng = np.random.default_rng(0)
    frames = np.clip(_frames(48, 48, 64).astype(np.int16)
                     + rng.integers(-30, 30, (48, 48, 64, 3)), 0, 255).astype(np.uint8)
    files = []
    for k in range(6):
        path = tmp_path / f"{k}.mp4"
        write_video(str(path), frames, FPS)
        files.append(path.read_bytes())
    assert all(f == files[0] for f in files[1:]), sorted({len(f) for f in files})


def test_stream_ends_with_its_last_frame(tmp_path):
    # LeRobot's episode tools start the next file's episodes at a file's stream duration, so it
    # must be exactly frames / fps. These frames are ones where x264's B-pyramid left the MP4 edit
    # list (kept in milliseconds) a few ticks short.
    import av

    rows, cols = np.mgrid[0:48, 0:64]
    frames = np.asarray([np.stack([(cols * 2 + 5 * k) % 180 + 30, rows * 2 + 40,
                                   np.full_like(rows, 60 + 4 * k)], -1) for k in range(40)],
                        np.uint8)
    for n in (40, 13, 2):
        path = str(tmp_path / f"{n}.mp4")
        write_video(path, frames[:n], FPS)
        with av.open(path) as container:
            stream = container.streams.video[0]
            assert stream.duration * stream.time_base == pytest.approx(n / FPS, abs=1e-9), n


def test_other_rates_keep_their_clock(tmp_path):
    path = str(tmp_path / "ntsc.mp4")
    write_video(path, _frames(3, 16, 16), 30000 / 1001)
    np.testing.assert_allclose(frame_timestamps(path), np.arange(3) * 1001 / 30000, atol=1e-9)


def test_index_selection_and_resize(video_file):
    path, _ = video_file
    everything = read_frames(path)
    picked = read_frames(path, [4, 1, 1])
    assert picked.shape == (3, H, W, 3)
    np.testing.assert_array_equal(picked, everything[[4, 1, 1]])
    assert read_frames(path, []).shape == (0, H, W, 3)
    small = read_frames(path, [0, 5], size=(8, 12))
    assert small.shape == (2, 8, 12, 3) and small.dtype == np.uint8
    # Area resizing keeps the mean colour of a smooth frame.
    np.testing.assert_allclose(small.mean(axis=(1, 2)), everything[[0, 5]].mean(axis=(1, 2)),
                               atol=6)
    selected = read_video(path, indices=[2], size=(16, 16))
    assert selected.frames.shape == (1, 16, 16, 3) and selected.num_frames == T


def test_missing_file(tmp_path):
    path = str(tmp_path / "absent.mp4")
    for read in (read_frames, frame_timestamps):
        with pytest.raises(VideoFormatError, match="missing") as err:
            read(path)
        assert err.value.path == path and isinstance(err.value, EpisodeFormatError)


@pytest.mark.parametrize("cut", ["head", "tail", "garbage"])
def test_unreadable_container(video_file, tmp_path, cut):
    data = open(video_file[0], "rb").read()
    broken = {"head": data[: len(data) // 2], "tail": data[len(data) // 2:],
              "garbage": b"not a video " * 64}[cut]
    path = str(tmp_path / "broken.mp4")
    open(path, "wb").write(broken)
    with pytest.raises(VideoFormatError, match="truncated or corrupt") as err:
        read_frames(path)
    assert err.value.path == path and err.value.field == "container"


def test_zero_frames_and_no_video_stream(tmp_path):
    import av

    # AVI keeps an empty video stream (MP4 drops a track without samples).
    empty = str(tmp_path / "empty.avi")
    with av.open(empty, "w") as container:
        stream = container.add_stream("libx264", rate=30)
        stream.width, stream.height, stream.pix_fmt = 16, 16, "yuv420p"
        container.start_encoding()
    with pytest.raises(VideoFormatError, match="at least one frame, got 0") as err:
        read_frames(empty)
    assert err.value.path == empty
    no_video = str(tmp_path / "no_video.mp4")
    with av.open(no_video, "w") as container:
        stream = container.add_stream("aac", rate=16000)
        container.start_encoding()
    with pytest.raises(VideoFormatError, match="video stream"):
        frame_timestamps(no_video)


def test_index_beyond_the_frame_count(video_file):
    path, _ = video_file
    with pytest.raises(VideoFormatError, match=rf"\[0, {T}\) \({T} frames\), got {T + 3}") as err:
        read_frames(path, [0, T + 3])
    assert err.value.path == path
    with pytest.raises(VideoFormatError, match=">= 0"):
        read_frames(path, [-1])


def test_writer_refuses_what_h264_cannot_hold(tmp_path):
    path = str(tmp_path / "bad.mp4")
    cases = [
        (_frames(2, 15, 16), "even height and width"),
        (_frames(2).astype(np.float32), "uint8"),
        (_frames(2)[..., :2], r"\[T, H, W, 3\]"),
        (np.zeros((0, H, W, 3), np.uint8), "at least one frame"),
    ]
    for frames, message in cases:
        with pytest.raises(ValueError, match=message):
            write_video(path, frames, FPS)
    with pytest.raises(ValueError, match="fps"):
        write_video(path, _frames(2), 0.0)
    assert not list(tmp_path.iterdir())  # nothing half-written left behind
