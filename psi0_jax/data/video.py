"""MP4 video on the host: RGB frames to H.264 and back, and each frame's clock, via PyAV.

Frames are uint8 RGB arrays [T, H, W, 3]. The writer encodes H.264 in yuv420p (the pixel format
every player and decoder reads), which halves chroma in both directions and so needs even sizes;
frame k gets the presentation time k / fps exactly. Depth goes as 16-bit gray levels [T, H, W]
uint16 into FFV1 (`DEPTH_FFV1`), which is lossless, so every level reads back as written. The
readers decode with PyAV (FFmpeg), so they read whatever codec a real recording uses, convert to
RGB (or 16-bit gray, `gray16_frames`), and optionally resize to a target (H, W) with FFmpeg's
scaler, which keeps a 1080p recording from ever living in memory at full size. Frame indices
count decoded frames in presentation order, the index EgoDex aligns with its 30 Hz pose
samples. `VideoWriter` appends frames in batches to one file (LeRobot v3.0 concatenates
episodes per file) on one continuous clock; `FrameCursor` reads a file forward by presentation
time, a window at a time; `probe_video` reads a stream's size, codec, pixel format and rate
without decoding.

A file that is missing, unreadable, has no video stream, holds no frames, or lacks a requested
frame raises `VideoFormatError` naming the file and what was wrong.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import os
from collections.abc import Callable, Iterator, Sequence
from fractions import Fraction
from typing import TYPE_CHECKING

import numpy as np
from jaxtyping import Float, UInt8

from psi0_jax.data.episodes import EpisodeFormatError

if TYPE_CHECKING:
    import av

CODEC = "libx264"
PIXEL_FORMAT = "yuv420p"
DEFAULT_CRF = 18  # x264 quality (0 lossless .. 51); 18 is visually lossless on natural frames


@dataclasses.dataclass(frozen=True)
class VideoEncoding:
    """How a stream is coded: the encoder, its pixel format, and the frames it takes."""

    codec: str  # FFmpeg encoder name
    pix_fmt: str  # the stream's pixel format
    input_format: str  # PyAV's format of the frames appended ("rgb24", "gray16le")
    channels: int  # 3 for [T, H, W, 3] RGB frames, 1 for [T, H, W] gray frames
    dtype: str  # numpy dtype of the frames appended
    lossy: bool  # whether `crf` applies (a quality setting of lossy encoders)
    options: tuple[tuple[str, str], ...] = ()  # further encoder options (FFmpeg's -name value)


# x264's assembly paths read memory whose contents vary from run to run on small frames (a
# 64x48 episode written twice gave files of different sizes), so the same frames could give a
# different file each time; `cpu-independent` selects the paths that do not, at no measurable
# cost, and makes a dataset reproducible byte for byte. `b-pyramid=none` keeps the B-frame
# reorder delay at one frame: with x264's default pyramid the MP4 muxer's edit list, kept in
# milliseconds, can end the stream a few ticks before its last frame does, and LeRobot's episode
# tools place the next file's episodes at that stream duration, so in a merged file every later
# frame sat off the 1/fps grid and its decoder failed to find them.
RGB_H264 = VideoEncoding(CODEC, PIXEL_FORMAT, "rgb24", 3, "uint8", lossy=True,
                         options=(("x264-params", "cpu-independent=1:b-pyramid=none"),))
# Depth needs every 16-bit level back exactly, which H.264 in yuv420p cannot give; FFV1 is
# lossless, codes 16-bit gray natively and muxes into MP4 with the FFmpeg PyAV ships.
DEPTH_FFV1 = VideoEncoding("ffv1", "gray16le", "gray16le", 1, "uint16", lossy=False)


class VideoFormatError(EpisodeFormatError):
    """A video file is missing, unreadable, or lacks what was asked of it; names the file."""


@dataclasses.dataclass(frozen=True, eq=False)  # arrays: compare with np, not ==
class Video:
    """What one decoding pass over a file gives."""

    path: str
    frames: UInt8[np.ndarray, "N H W 3"]  # the requested frames, in the order requested
    timestamps: Float[np.ndarray, " T"]  # seconds (pts * time_base) of every frame in the file

    @property
    def num_frames(self) -> int:
        """Frames in the file (all decoded, whether requested or not)."""
        return int(self.timestamps.size)


class VideoWriter:
    """An MP4 being written: frames are appended in batches (an episode at a time), encoded as
    `encoding` says (H.264 in yuv420p by default) at `fps`, frame k shown at k / fps counting
    over every batch.

    The file appears under its name only at `close()` (written aside, then renamed), so an
    interrupted write never leaves a truncated video that looks finished; `abort()` (or
    leaving a `with` block by an exception) discards it.
    """

    def __init__(self, path: str | os.PathLike, height: int, width: int, fps: float,
                 crf: int = DEFAULT_CRF, encoding: VideoEncoding = RGB_H264):
        import av  # FFmpeg's libraries load only when a video is touched (~0.1 s)

        self.path = os.fspath(path)
        self.encoding = encoding
        if height <= 0 or width <= 0:
            raise ValueError(f"{self.path}: need a frame of non-zero size, got {height}x{width}")
        if encoding.pix_fmt == "yuv420p" and (height % 2 or width % 2):
            raise ValueError(f"{self.path}: {PIXEL_FORMAT} halves chroma in both directions, so "
                             f"H.264 needs an even height and width, got {height}x{width}")
        if not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"{self.path}: fps must be a finite rate > 0, got {fps!r}")
        try:
            av.codec.Codec(encoding.codec, "w")
        except av.FFmpegError as err:  # an FFmpeg built without the encoder
            raise ValueError(f"{self.path}: the installed PyAV/FFmpeg has no {encoding.codec} "
                             f"encoder ({err})") from err
        self.height, self.width = int(height), int(width)
        # NTSC-style rates (30000/1001) stay exact; a plain float rate becomes a small fraction.
        self._rate = Fraction(fps).limit_denominator(1001)
        self._partial = self.path + ".partial"
        self._av = av
        self._container = av.open(self._partial, "w", format="mp4")
        try:
            options = dict(encoding.options)
            if encoding.lossy:
                options["crf"] = str(int(crf))
            self._stream = self._container.add_stream(encoding.codec, rate=self._rate,
                                                      options=options)
            self._stream.width, self._stream.height = self.width, self.height
            self._stream.pix_fmt = encoding.pix_fmt
        except BaseException:
            self.abort()
            raise
        self.num_frames = 0
        self.encoded_bytes = 0  # packets muxed so far (the encoder holds a lookahead back)

    def append(self, frames: np.ndarray) -> None:
        """Frames [T, H, W, 3] uint8 RGB, or [T, H, W] uint16 for a gray encoding."""
        frames = np.asarray(frames)
        encoding = self.encoding
        pixel = (3,) if encoding.channels == 3 else ()
        expected = (self.height, self.width, *pixel)
        if (frames.dtype != np.dtype(encoding.dtype) or frames.ndim != 1 + len(expected)
                or frames.shape[1:] != expected):
            shown = ", ".join(map(str, ("T", *expected)))
            raise ValueError(f"{self.path}: frames must be {encoding.dtype} [{shown}] "
                             f"({encoding.input_format}), got {frames.dtype} {frames.shape}")
        for image in frames:
            frame = self._av.VideoFrame.from_ndarray(np.ascontiguousarray(image),
                                                     format=encoding.input_format)
            frame.pts, frame.time_base = self.num_frames, 1 / self._rate
            self._mux(self._stream.encode(frame))
            self.num_frames += 1

    def _mux(self, packets: list) -> None:
        self.encoded_bytes += sum(packet.size for packet in packets)
        self._container.mux(packets)

    def close(self) -> str:
        """Flush the encoder, finish the file and give it its name; returns the path."""
        if self.num_frames == 0:
            self.abort()
            raise ValueError(f"{self.path}: need at least one frame, got none")
        try:
            self._mux(self._stream.encode())  # the frames the encoder still holds
            self._container.close()
            os.replace(self._partial, self.path)
        finally:
            self.abort()  # a no-op once renamed
        return self.path

    def abort(self) -> None:
        with contextlib.suppress(Exception):
            self._container.close()
        if os.path.exists(self._partial):
            os.remove(self._partial)

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, kind: object, *rest: object) -> None:
        if kind is None:
            self.close()
        else:
            self.abort()


def write_video(
    path: str | os.PathLike, frames: UInt8[np.ndarray, "T H W 3"], fps: float,
    crf: int = DEFAULT_CRF,
) -> str:
    """Encode `frames` as H.264 (yuv420p) at `fps` into the MP4 `path`; returns the path.

    The file appears under its name only once complete (written aside, then renamed), so an
    interrupted write never leaves a truncated video that looks finished.
    """
    path = os.fspath(path)
    frames = np.asarray(frames)
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"{path}: frames must be uint8 [T, H, W, 3] RGB, got {frames.dtype} "
                         f"{frames.shape}")
    num_frames, height, width = frames.shape[:3]
    if num_frames == 0 or height == 0 or width == 0:
        raise ValueError(f"{path}: need at least one frame of non-zero size, got {frames.shape}")
    with VideoWriter(path, height, width, fps, crf) as writer:
        writer.append(frames)
    return path


@dataclasses.dataclass(frozen=True)
class StreamInfo:
    """What a file's first video stream says about itself (no frame is decoded)."""

    height: int
    width: int
    codec: str  # FFmpeg's canonical codec name, e.g. "h264"
    pix_fmt: str  # e.g. "yuv420p"
    fps: float  # the stream's base frame rate
    has_audio: bool


def probe_video(path: str | os.PathLike) -> StreamInfo:
    """The size, codec, pixel format and rate of a file's first video stream."""
    import av

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise VideoFormatError(path, "file", "a video file, but it is missing")
    try:
        with av.open(path) as container:
            if not container.streams.video:
                raise VideoFormatError(path, "streams", "a video stream, found none")
            stream = container.streams.video[0]
            rate = stream.base_rate or stream.average_rate
            return StreamInfo(height=int(stream.height), width=int(stream.width),
                              codec=stream.codec_context.codec.canonical_name,
                              pix_fmt=str(stream.pix_fmt),
                              fps=float(rate) if rate else 0.0,
                              has_audio=bool(container.streams.audio))
    except av.FFmpegError as err:
        raise VideoFormatError(
            path, "container", f"a readable video file; it is truncated or corrupt ({err})"
        ) from err


def _check_indices(path: str, indices: Sequence[int] | np.ndarray) -> np.ndarray:
    indices = np.asarray(indices)
    if indices.ndim != 1 or not (indices.size == 0 or np.issubdtype(indices.dtype, np.integer)):
        raise ValueError(f"{path}: frame indices must be a 1-D sequence of ints, got {indices!r}")
    if indices.size and indices.min() < 0:
        raise VideoFormatError(path, "frame index",
                               f"indices >= 0, got {int(indices.min())}")
    return indices.astype(np.int64)


def _decoded(path: str) -> Iterator[av.VideoFrame]:
    """Every frame of the file's first video stream, in presentation order."""
    import av  # FFmpeg's libraries load only when a video is touched (~0.1 s)

    if not os.path.isfile(path):
        raise VideoFormatError(path, "file", "a video file, but it is missing")
    try:
        with av.open(path) as container:
            if not container.streams.video:
                raise VideoFormatError(path, "streams", "a video stream, found none")
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"  # frame-parallel decoding of long recordings
            yield from container.decode(stream)
    except av.FFmpegError as err:  # also FFmpeg's OSError kin; a missing file is caught above
        raise VideoFormatError(
            path, "container", f"a readable video file; it is truncated or corrupt ({err})"
        ) from err


def _to_rgb(frame: av.VideoFrame, size: tuple[int, int] | None) -> np.ndarray:
    if size is None:
        return frame.to_ndarray(format="rgb24")
    height, width = size
    # Area averaging: the right filter for the large downscales from camera to model size.
    return frame.reformat(width=width, height=height, format="rgb24",
                          interpolation="AREA").to_ndarray()


def _timestamp(path: str, index: int, frame: av.VideoFrame) -> float:
    if frame.pts is None or frame.time_base is None:
        raise VideoFormatError(path, f"frame {index}", "a presentation timestamp, got none")
    return float(frame.pts * frame.time_base)


def _decode(
    path: str, indices: Sequence[int] | np.ndarray | None, size: tuple[int, int] | None,
    stop_after_last: bool,
) -> tuple[np.ndarray, list[float]]:
    """The requested frames and the timestamps of the frames decoded (all of them unless
    `stop_after_last`, which ends decoding at the last requested frame)."""
    if size is not None and (len(size) != 2 or min(size) <= 0):
        raise ValueError(f"{path}: size must be (height, width) > 0, got {size!r}")
    wanted = None if indices is None else _check_indices(path, indices)
    wanted_set = None if wanted is None else set(wanted.tolist())
    last = None if wanted is None or not stop_after_last else int(wanted.max(initial=0))
    kept: dict[int, np.ndarray] = {}
    timestamps: list[float] = []
    shape = size
    with contextlib.closing(_decoded(path)) as decoded:
        for index, frame in enumerate(decoded):
            shape = shape or (frame.height, frame.width)
            timestamps.append(_timestamp(path, index, frame))
            if wanted_set is None or index in wanted_set:
                kept[index] = _to_rgb(frame, size)  # only requested frames pay for conversion
            if last is not None and index >= last:
                break
    count = len(timestamps)
    if count == 0:
        raise VideoFormatError(path, "frames", "at least one frame, got 0")
    order = list(range(count)) if wanted is None else wanted.tolist()
    beyond = [i for i in order if i >= count]
    if beyond:
        raise VideoFormatError(path, "frame index",
                               f"indices in [0, {count}) ({count} frames), got {max(beyond)}")
    # np.stack of no frames would lose the frame shape an empty selection still has.
    frames = np.zeros((len(order), *shape, 3), np.uint8)
    for row, index in enumerate(order):
        frames[row] = kept[index]
    return frames, timestamps


def read_video(
    path: str | os.PathLike, indices: Sequence[int] | np.ndarray | None = None,
    size: tuple[int, int] | None = None,
) -> Video:
    """Decode the whole file once: the frames at `indices` (None: all) resized to `size`
    (height, width; None: as stored), and the timestamp of every frame."""
    path = os.fspath(path)
    frames, timestamps = _decode(path, indices, size, stop_after_last=False)
    return Video(path=path, frames=frames, timestamps=np.asarray(timestamps, np.float64))


def read_frames(
    path: str | os.PathLike, indices: Sequence[int] | np.ndarray | None = None,
    size: tuple[int, int] | None = None,
) -> UInt8[np.ndarray, "N H W 3"]:
    """The frames at `indices` (None: all), uint8 RGB, resized to `size` (height, width) if given.

    Decoding stops at the last requested frame, so a few early frames of a long recording cost
    only their own decode.
    """
    return _decode(os.fspath(path), indices, size, stop_after_last=True)[0]


def frame_timestamps(path: str | os.PathLike) -> Float[np.ndarray, " T"]:
    """Presentation time in seconds (pts * time_base) of every frame, in presentation order."""
    return read_video(path, indices=[]).timestamps


def rgb_frames(size: tuple[int, int] | None = None) -> Callable[[av.VideoFrame], np.ndarray]:
    """A decoded frame as uint8 RGB [H, W, 3], resized to `size` (height, width) if given."""
    if size is not None and (len(size) != 2 or min(size) <= 0):
        raise ValueError(f"size must be (height, width) > 0, got {size!r}")
    return functools.partial(_to_rgb, size=None if size is None else tuple(size))


def gray16_frames(frame: av.VideoFrame) -> np.ndarray:
    """A decoded 16-bit gray frame as uint16 [H, W] levels (depth videos)."""
    return frame.to_ndarray(format="gray16le")


@dataclasses.dataclass(frozen=True)
class FrameWindow:
    """The frames of a file inside one span of presentation time, and their neighbours' times
    (for saying how far off a missing frame is)."""

    timestamps: Float[np.ndarray, " M"]  # seconds, increasing
    frames: list  # the decoded frames, converted only when `FrameCursor.convert` is asked
    previous: float | None  # the latest frame before the span (None: none decoded)
    following: float | None  # the first frame after the span (None: the file ends)


class FrameCursor:
    """One file's frames, decoded forward by presentation time: `window(lo, hi)` gives the
    frames with lo <= t <= hi, decoding just far enough. Frames before a window are dropped
    once it is asked for, so reading a file's episodes in order holds one episode's frames at
    a time; a window that starts before what was dropped reopens the file."""

    def __init__(self, path: str | os.PathLike, convert: Callable[[av.VideoFrame], np.ndarray]):
        self.path = os.fspath(path)
        self._convert = convert
        self._decoder: Iterator[av.VideoFrame] | None = None
        self._buffer: list[tuple[float, av.VideoFrame]] = []
        self._dropped: float | None = None  # time of the latest frame dropped
        self._index = 0  # frames decoded so far from the start of the file
        self._ended = False

    def _restart(self) -> None:
        self.close()
        self._decoder = _decoded(self.path)
        self._buffer, self._dropped, self._index, self._ended = [], None, 0, False

    def _decode_one(self, lo: float) -> None:
        """Decode the next frame into the buffer, or note it as dropped if it is before lo."""
        try:
            frame = next(self._decoder)
        except StopIteration:
            self._ended = True
            if self._index == 0:
                raise VideoFormatError(self.path, "frames", "at least one frame, got 0") from None
            return
        time = _timestamp(self.path, self._index, frame)
        latest = self._buffer[-1][0] if self._buffer else self._dropped
        if latest is not None and time <= latest:
            raise VideoFormatError(
                self.path, f"frame {self._index}",
                f"presentation times that increase frame by frame, got {time:.6f} s after "
                f"{latest:.6f} s")
        self._index += 1
        if time < lo:
            self._dropped = time  # never converted, never kept
        else:
            self._buffer.append((time, frame))

    def window(self, lo: float, hi: float) -> FrameWindow:
        if self._decoder is None or (self._dropped is not None and lo <= self._dropped):
            self._restart()
        while self._buffer and self._buffer[0][0] < lo:
            self._dropped = self._buffer.pop(0)[0]
        while not self._ended and (not self._buffer or self._buffer[-1][0] <= hi):
            self._decode_one(lo)
        inside = [(t, f) for t, f in self._buffer if t <= hi]
        after = [t for t, _ in self._buffer if t > hi]
        return FrameWindow(timestamps=np.asarray([t for t, _ in inside], np.float64),
                           frames=[f for _, f in inside], previous=self._dropped,
                           following=after[0] if after else None)

    def convert(self, frame: av.VideoFrame) -> np.ndarray:
        return self._convert(frame)

    def close(self) -> None:
        if self._decoder is not None:
            self._decoder.close()
            self._decoder = None
        self._buffer = []
