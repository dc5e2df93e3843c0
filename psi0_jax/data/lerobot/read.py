"""Reading a LeRobot dataset: `iter_lerobot_dataset` checks `meta/info.json` (see `meta`) and
hands over to `_read_v21` or `_read_v3`, which read the episode metadata and the parquet data,
check every column (width, dtype, NaN/inf, frame order, episode and task indices) and yield
`JointEpisode`s one at a time; `read_lerobot_dataset` is the same as a list, and
`environment_state_names` reads the scene-state dims' names. Reading needs pyarrow only (no
`datasets`, `lerobot` or pandas), and every malformed input raises `LeRobotFormatError` naming
the file, the field and what was expected.

Camera frames (`images=True`): the head camera's video column is decoded with PyAV an episode
at a time, forward through each file (`FrameCursor`), so iterating holds one episode's frames
however many a v3.0 file concatenates. The parquet rows are the clock: each row gets the
video frame nearest its timestamp (`from_timestamp + timestamp` in v3.0's shared files, the
row's `timestamp` in v2.1's own), as LeRobot finds frames, so a video recorded at another rate
or with jittered timestamps is resampled onto the rows. The nearest frame must lie within
`tolerance_s` (by default half the dataset's frame period, which a frame of a regular stream
covering the episode always does); a gap (dropped frames, a video that ends early) further
than that is refused, naming the file, the frame and both timestamps, as are a missing or
corrupt MP4 and frames of another size than the feature describes.
"""

from __future__ import annotations

import glob
import json
import math
import os
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from psi0_jax.data.episodes import JointEpisode
from psi0_jax.data.layouts import ActionLayout
from psi0_jax.data.lerobot.columns import column_to_numpy
from psi0_jax.data.lerobot.meta import (
    check_version,
    environment_width,
    names_list,
    read_fps,
    read_info,
    read_jsonl,
    recorded_depth_scale,
    resolve_layout,
)
from psi0_jax.data.lerobot.schema import (
    ACTION_KEY,
    ENVIRONMENT_KEY,
    HEAD_DEPTH_KEY,
    HEAD_IMAGE_KEY,
    STATE_KEY,
    V3_TASKS_PATH,
    V3_VIDEO_PATH,
    V21_DATA_PATH,
    V21_EPISODES_PATH,
    V21_TASKS_PATH,
    V21_VIDEO_PATH,
    VECTOR_KEYS,
    LeRobotFormatError,
)
from psi0_jax.data.video import (
    FrameCursor,
    VideoFormatError,
    gray16_frames,
    probe_video,
    rgb_frames,
)

# The pixel formats a depth video may have: 16-bit gray levels, either byte order.
DEPTH_PIXEL_FORMATS = ("gray16le", "gray16be")


def read_lerobot_dataset(
    root: str | os.PathLike, expected_layout: str | None = None, images: bool = False,
    image_size: tuple[int, int] | None = None, *, depth: bool = False,
    tolerance_s: float | None = None,
) -> list[JointEpisode]:
    """Every episode of a LeRobot v2.1 or v3.0 dataset, in episode-index order.

    `expected_layout` names the layout the caller trains on: a dataset that records another
    layout, or whose vectors have another width, is refused. Without it the dataset's recorded
    layout is used (or the registered layout its per-dim names match). Episode paths are the
    parquet file, with `#episode_index=<e>` for v3.0's shared files. `images` also decodes the
    head camera's video (`observation.images.head`) into `JointEpisode.images`, resized to
    `image_size` (height, width) if given; `depth` decodes its depth video
    (`observation.images.head_depth`) into `JointEpisode.depth`, in metres, at `image_size`
    too if given (nearest pixel: averaging depths across an object's edge would put points in
    mid-air), else at the stored size.
    A dataset without the column asked for is refused. Each parquet row gets the video frame
    nearest its timestamp, which must lie within `tolerance_s` seconds (None: half the
    dataset's frame period). All of it is held at once: `iter_lerobot_dataset` gives the
    episodes one at a time.
    """
    return list(iter_lerobot_dataset(root, expected_layout, images, image_size, depth=depth,
                                     tolerance_s=tolerance_s))


def iter_lerobot_dataset(
    root: str | os.PathLike, expected_layout: str | None = None, images: bool = False,
    image_size: tuple[int, int] | None = None, *, depth: bool = False,
    tolerance_s: float | None = None,
) -> Iterator[JointEpisode]:
    """`read_lerobot_dataset`'s episodes one at a time, each episode's frames decoded when it
    is reached: memory holds the dataset's vectors and one episode's frames. The metadata
    (`meta/info.json`, the layout, the camera features) is checked before this returns; a
    malformed episode raises when it is reached."""
    root = os.fspath(root)
    info, info_path = read_info(root)
    version = check_version(info, info_path)
    fps = read_fps(info, info_path)
    layout = resolve_layout(info, info_path, expected_layout)
    scene_dim = environment_width(info, info_path)
    if tolerance_s is None:
        tolerance_s = 0.5 / fps
    elif not (isinstance(tolerance_s, (int, float)) and math.isfinite(tolerance_s)
              and tolerance_s > 0):
        raise ValueError(f"tolerance_s must be a time > 0 in seconds, got {tolerance_s!r}")
    cameras = []
    if images:
        cameras.append(_Camera(root, info, info_path, version, fps, tolerance_s, image_size))
    if depth:
        cameras.append(_Camera(root, info, info_path, version, fps, tolerance_s, image_size,
                               depth=True))
    if version == "v2.1":
        episodes = _read_v21(root, info, info_path, layout, fps, scene_dim, cameras)
    else:
        episodes = _read_v3(root, layout, fps, scene_dim, cameras)
    return _closing(episodes, cameras)


def _closing(episodes: Iterator[JointEpisode], cameras: list[_Camera]
             ) -> Iterator[JointEpisode]:
    try:
        yield from episodes
    finally:
        for camera in cameras:
            camera.close()  # the open decoder of an iteration stopped early


def image_keys(root: str | os.PathLike) -> list[str]:
    """The dataset's video (camera) features, e.g. ["observation.images.head"]."""
    info, _ = read_info(os.fspath(root))
    features = info.get("features")
    if not isinstance(features, dict):
        return []
    return [key for key, feature in features.items()
            if isinstance(feature, dict) and feature.get("dtype") == "video"]


def _nearest_resized(convert: Callable[[Any], np.ndarray], size: tuple[int, int] | None
                     ) -> Callable[[Any], np.ndarray]:
    """`convert`, then a nearest-pixel resize of its [H, W] result to `size` (None: as is)."""
    if size is None:
        return convert

    def resized(frame: Any) -> np.ndarray:
        levels = convert(frame)
        rows = ((np.arange(size[0]) + 0.5) * levels.shape[0] / size[0]).astype(np.int64)
        cols = ((np.arange(size[1]) + 0.5) * levels.shape[1] / size[1]).astype(np.int64)
        return levels[rows[:, None], cols[None, :]]

    return resized


class _Camera:
    """One of the head camera's video columns (RGB, or with `depth` its depth): where its
    files are and how to take an episode's frames out of a decoded file."""

    def __init__(self, root: str, info: dict[str, Any], info_path: str, version: str,
                 fps: float, tolerance_s: float, image_size: tuple[int, int] | None = None,
                 depth: bool = False):
        self.key = HEAD_DEPTH_KEY if depth else HEAD_IMAGE_KEY
        self.field = "depth" if depth else "images"  # the JointEpisode field it fills
        self.depth = depth
        channels = 1 if depth else 3
        field = f"features.{self.key}"
        feature = info["features"].get(self.key)
        if not isinstance(feature, dict) or feature.get("dtype") != "video":
            videos = [k for k, f in info["features"].items()
                      if isinstance(f, dict) and f.get("dtype") == "video"]
            what = ("depth to read (record it with make demos ARGS=\"--camera --depth\")"
                    if depth else "camera frames to read")
            raise LeRobotFormatError(
                info_path, field,
                f"a video feature (dtype 'video', shape [H, W, {channels}]) of {what}; the "
                f"dataset records no head camera {'depth' if depth else 'video'} (its video "
                f"features: {videos})")
        shape = feature.get("shape")
        if not (isinstance(shape, list) and len(shape) == 3 and shape[2] == channels
                and all(isinstance(n, int) and n > 0 for n in shape)):
            raise LeRobotFormatError(info_path, f"{field}.shape",
                                     f"[H, W, {channels}], got {shape!r}")
        if image_size is not None and (len(image_size) != 2 or min(image_size) <= 0):
            raise ValueError(f"image_size must be (height, width) > 0, got {image_size!r}")
        self.root = root
        self.info_path = info_path
        self.shape = (shape[0], shape[1])
        self.fps = fps
        self.tolerance = float(tolerance_s)
        self.image_size = None if image_size is None else tuple(int(n) for n in image_size)
        default = V21_VIDEO_PATH if version == "v2.1" else V3_VIDEO_PATH
        self.template = info.get("video_path") or default
        self.scale = recorded_depth_scale(info, info_path, self.key) if depth else None
        self._convert = (_nearest_resized(gray16_frames, self.image_size) if depth else
                         rgb_frames(self.image_size))
        self._cursor: FrameCursor | None = None

    def path(self, **indices: int) -> str:
        try:
            relative = self.template.format(video_key=self.key, **indices)
        except (AttributeError, KeyError, IndexError, ValueError) as err:
            raise LeRobotFormatError(
                self.info_path, "video_path",
                f"a template with {{video_key}} and the fields {sorted(indices)}, "
                f"got {self.template!r}") from err
        return os.path.join(self.root, relative)

    def cursor(self, path: str) -> FrameCursor:
        """The file's decoder; only the latest file's is kept open, since episodes are read
        in index order, which is file order."""
        if self._cursor is None or self._cursor.path != path:
            self.close()
            probe = probe_video(path)
            if (probe.height, probe.width) != self.shape:
                raise LeRobotFormatError(
                    path, self.key,
                    f"{self.shape[0]}x{self.shape[1]} frames (the feature's shape in "
                    f"{self.info_path}), got {probe.height}x{probe.width}")
            if self.depth and probe.pix_fmt not in DEPTH_PIXEL_FORMATS:
                raise LeRobotFormatError(
                    path, f"{self.key} (pix_fmt)",
                    f"16-bit gray frames {DEPTH_PIXEL_FORMATS} of depth levels, got "
                    f"{probe.pix_fmt!r}")
            self._cursor = FrameCursor(path, self._convert)
        return self._cursor

    def frames(self, path: str, start: float, row_times: np.ndarray, episode: int
               ) -> np.ndarray:
        """Episode `episode`'s frames, one per row: the file's frame nearest each row's time,
        start + the row's timestamp."""
        try:
            return self._frames(path, start, row_times, episode)
        except VideoFormatError as err:
            raise LeRobotFormatError(err.path, f"{self.key} ({err.field})",
                                     err.expected) from err

    def _frames(self, path: str, start: float, row_times: np.ndarray, episode: int
                ) -> np.ndarray:
        tolerance = self.tolerance
        wanted = start + row_times
        window = self.cursor(path).window(float(wanted.min()) - tolerance,
                                          float(wanted.max()) + tolerance)
        times = window.timestamps
        if times.size:
            after = np.searchsorted(times, wanted)
            before = np.clip(after - 1, 0, times.size - 1)
            after = np.clip(after, 0, times.size - 1)
            nearest = np.where(np.abs(times[before] - wanted)
                               <= np.abs(times[after] - wanted), before, after)
            off = np.abs(times[nearest] - wanted) > tolerance
        else:
            nearest = np.zeros(len(wanted), np.int64)
            off = np.ones(len(wanted), bool)
        if off.any():
            k = int(np.argmax(off))
            candidates = [t for t in (window.previous, window.following) if t is not None]
            if times.size:
                candidates.append(float(times[nearest[k]]))
            closest = min(candidates, key=lambda t: abs(t - wanted[k]), default=None)
            found = ("the file has no frame near it" if closest is None else
                     f"the nearest frame of the file is at {closest:.4f} s, "
                     f"{abs(closest - wanted[k]):.4f} s away")
            raise LeRobotFormatError(
                path, f"{self.key} frame {k} of episode {episode}",
                f"a frame within {tolerance:g} s of {wanted[k]:.4f} s (the row's timestamp "
                f"{row_times[k]:.4f} s + the episode's start {start:.4f} s in the file; "
                f"tolerance_s, by default half the dataset's {self.fps:g} Hz frame period); "
                f"{found}")
        # Only the frames chosen pay for conversion, each once.
        chosen = {int(i): self._cursor.convert(window.frames[i]) for i in np.unique(nearest)}
        frames = np.stack([chosen[int(i)] for i in nearest])
        if self.depth:
            return frames.astype(np.float32) * np.float32(self.scale)  # levels to metres
        return frames

    def close(self) -> None:
        if self._cursor is not None:
            self._cursor.close()
            self._cursor = None


def environment_state_names(root: str | os.PathLike) -> list[str] | None:
    """The per-dim names of a dataset's `observation.environment_state` (None if unnamed or
    absent)."""
    info, info_path = read_info(os.fspath(root))
    if not environment_width(info, info_path):
        return None
    return names_list(info["features"][ENVIRONMENT_KEY].get("names"))


def _read_parquet(path: str, wanted: Sequence[str]) -> pa.Table:
    """The `wanted` columns that the file has (absent ones are the caller's to report)."""
    if not os.path.isfile(path):
        raise LeRobotFormatError(path, "<file>", "a parquet file, but it is missing")
    try:
        parquet = pq.ParquetFile(path)
        present = [c for c in wanted if c in parquet.schema_arrow.names]
        return parquet.read(columns=present)
    except (pa.ArrowException, OSError) as err:
        # Truncated files fail at the footer ("magic bytes not found"), damaged pages while
        # decoding; either way the file cannot be trusted.
        raise LeRobotFormatError(
            path, "<parquet>", f"a readable parquet file; it is truncated or corrupt ({err})"
        ) from err


def _vector_column(table: pa.Table, path: str, key: str, width: int) -> np.ndarray:
    if key not in table.column_names:
        raise LeRobotFormatError(
            path, key,
            f"a list<float32> column of width {width}; the file has no such column "
            f"(columns: {table.column_names})",
        )
    column = table.column(key)
    kind = column.type
    if not (pa.types.is_list(kind) or pa.types.is_large_list(kind)
            or pa.types.is_fixed_size_list(kind)) or not pa.types.is_floating(kind.value_type):
        raise LeRobotFormatError(path, key, f"a list<float32> column of width {width}, got {kind}")
    try:
        matrix = column_to_numpy(column, np.float32)
    except ValueError as err:
        raise LeRobotFormatError(path, key, f"{width} values in every row ({err})") from err
    if matrix.ndim != 2 or matrix.shape[1] != width:
        got = matrix.shape[1] if matrix.ndim == 2 else matrix.shape
        raise LeRobotFormatError(path, key, f"width {width} in every row, got {got}")
    return matrix


def _int_column(table: pa.Table, path: str, key: str) -> np.ndarray | None:
    if key not in table.column_names:
        return None
    column = table.column(key)
    if not pa.types.is_integer(column.type):
        raise LeRobotFormatError(path, key, f"an int64 column, got {column.type}")
    try:
        return column_to_numpy(column, np.int64)
    except ValueError as err:
        raise LeRobotFormatError(path, key, f"a value in every row ({err})") from err


def _check_finite(path: str, key: str, values: np.ndarray, episode: int) -> None:
    finite = np.isfinite(values)
    if not finite.all():
        rows, cols = np.nonzero(~finite)
        raise LeRobotFormatError(
            path, key,
            f"finite values, got NaN/inf in {rows.size} entries of episode {episode}, first at "
            f"frame {int(rows[0])}, dim {int(cols[0])}",
        )


def _frame_order(path: str, frame_index: np.ndarray | None, length: int, episode: int) -> Any:
    """Row order that sorts an episode's frames, after checking they are exactly 0..T-1."""
    if frame_index is None:
        return slice(None)  # no frame_index column: rows are in frame order by convention
    order = np.argsort(frame_index, kind="stable")
    if not np.array_equal(frame_index[order], np.arange(length)):
        raise LeRobotFormatError(
            path, "frame_index",
            f"frames 0..{length - 1} once each for episode {episode}, got "
            f"{length} rows with frame indices in [{frame_index.min()}, {frame_index.max()}]",
        )
    return order


def _timestamp_column(table: pa.Table, path: str) -> np.ndarray | None:
    """The `timestamp` column in seconds (LeRobot's clock, relative to each episode's start),
    or None when the file has none."""
    if "timestamp" not in table.column_names:
        return None
    column = table.column("timestamp")
    if not pa.types.is_floating(column.type):
        raise LeRobotFormatError(path, "timestamp",
                                 f"a float32 column (seconds), got {column.type}")
    try:
        return column_to_numpy(column, np.float64)
    except ValueError as err:
        raise LeRobotFormatError(path, "timestamp", f"a value in every row ({err})") from err


def _row_times(timestamps: np.ndarray | None, path: str, order: Any, length: int, fps: float,
               episode: int) -> np.ndarray:
    """The seconds of an episode's rows in frame order (frame k at k / fps in a file without
    a `timestamp` column)."""
    if timestamps is None:
        return np.arange(length) / fps
    times = timestamps[order]
    if not np.isfinite(times).all():
        k = int(np.argmax(~np.isfinite(times)))
        raise LeRobotFormatError(
            path, "timestamp", f"finite seconds, got {times[k]} at frame {k} of episode {episode}")
    return times


class _Tasks:
    """task_index -> text, plus the per-episode task lists from the episode metadata."""

    def __init__(self, path: str, by_index: dict[int, str]):
        self.path = path
        self.by_index = by_index

    def instruction(self, data_path: str, task_index: np.ndarray | None,
                    episode_tasks: Any, episode: int) -> str:
        if task_index is not None and len(task_index):
            # One instruction per episode: the task of its first frame (LeRobot allows a task
            # per frame, but the humanoid demonstrations carry one each).
            index = int(task_index[0])
            if index in self.by_index:
                return self.by_index[index]
            if self.by_index or not episode_tasks:
                raise LeRobotFormatError(
                    self.path, "task_index",
                    f"an entry for task {index} used by episode {episode} in {data_path}; "
                    f"known task indices: {sorted(self.by_index)[:10]}",
                )
        if isinstance(episode_tasks, list) and episode_tasks and isinstance(episode_tasks[0], str):
            return episode_tasks[0]
        raise LeRobotFormatError(
            data_path, "task_index",
            f"a task for episode {episode} (a task_index column and {self.path}, or the "
            f"episode's tasks list)",
        )


def _int_field(path: str, row: dict[str, Any], key: str, where: str) -> int:
    value = row.get(key)
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise LeRobotFormatError(path, key, f"an integer >= 0 in {where}, got {value!r}")
    return value


def _read_v21(root: str, info: dict[str, Any], info_path: str, layout: ActionLayout,
              fps: float, scene_dim: int, cameras: list[_Camera]) -> Iterator[JointEpisode]:
    tasks_path = os.path.join(root, V21_TASKS_PATH)
    by_index = {}
    if os.path.isfile(tasks_path):
        for row in read_jsonl(tasks_path):
            index = _int_field(tasks_path, row, "task_index", "every line")
            if not isinstance(row.get("task"), str):
                raise LeRobotFormatError(tasks_path, "task", f"a string for task {index}")
            by_index[index] = row["task"]
    tasks = _Tasks(tasks_path, by_index)

    episodes_path = os.path.join(root, V21_EPISODES_PATH)
    if not os.path.isfile(episodes_path):
        raise LeRobotFormatError(episodes_path, V21_EPISODES_PATH,
                                 "the episode list of a v2.1 dataset, but it is missing")
    rows = read_jsonl(episodes_path)
    if not rows:
        raise LeRobotFormatError(episodes_path, "episode_index", "at least one episode, got none")
    template = info.get("data_path", V21_DATA_PATH)
    chunks_size = info.get("chunks_size", 1000)
    if isinstance(chunks_size, bool) or not isinstance(chunks_size, int) or chunks_size < 1:
        raise LeRobotFormatError(info_path, "chunks_size", f"an integer >= 1, got {chunks_size!r}")

    listed = sorted(
        (_int_field(episodes_path, row, "episode_index", "every line"), i) for i, row in
        enumerate(rows)
    )
    for (a, _), (b, _) in zip(listed, listed[1:], strict=False):
        if a == b:
            raise LeRobotFormatError(episodes_path, "episode_index",
                                     f"each episode listed once, got episode {a} twice")
    wanted = (*VECTOR_KEYS, ENVIRONMENT_KEY, "timestamp", "frame_index", "episode_index",
              "task_index")
    for episode, i in listed:
        row = rows[i]
        length = _int_field(episodes_path, row, "length", f"episode {episode}")
        try:
            relative = template.format(episode_chunk=episode // chunks_size, episode_index=episode)
        except (AttributeError, KeyError, IndexError, ValueError) as err:
            raise LeRobotFormatError(
                info_path, "data_path",
                f"a template with {{episode_chunk}} and {{episode_index}}, got {template!r}",
            ) from err
        path = os.path.join(root, relative)
        table = _read_parquet(path, wanted)
        states = _vector_column(table, path, STATE_KEY, layout.dim)
        actions = _vector_column(table, path, ACTION_KEY, layout.dim)
        if len(states) != length:
            raise LeRobotFormatError(
                path, ACTION_KEY,
                f"{length} rows (episode {episode}'s length in {episodes_path}), got {len(states)}",
            )
        episode_index = _int_column(table, path, "episode_index")
        if episode_index is not None and (episode_index != episode).any():
            raise LeRobotFormatError(
                path, "episode_index",
                f"{episode} in every row (the file of episode {episode}), got "
                f"{sorted(set(episode_index.tolist()))[:5]}",
            )
        order = _frame_order(path, _int_column(table, path, "frame_index"), length, episode)
        states, actions = states[order], actions[order]
        _check_finite(path, STATE_KEY, states, episode)
        _check_finite(path, ACTION_KEY, actions, episode)
        scene = _scene_column(table, path, scene_dim, order, episode)
        task_index = _int_column(table, path, "task_index")
        instruction = tasks.instruction(
            path, None if task_index is None else task_index[order], row.get("tasks"), episode)
        # The frames go straight into the episode, bound to no local: this generator keeps
        # no reference to them while it waits to be asked for the next episode.
        row_times = (_row_times(_timestamp_column(table, path), path, order, length, fps,
                                episode) if cameras else None)
        yield JointEpisode(path, states, actions, instruction, layout.name, fps, scene, **{
            camera.field: camera.frames(camera.path(episode_chunk=episode // chunks_size,
                                                    episode_index=episode), 0.0, row_times,
                                        episode)
            for camera in cameras})


def _scene_column(table: pa.Table, path: str, scene_dim: int, order: Any, episode: int
                  ) -> np.ndarray | None:
    """An episode's `observation.environment_state` rows in frame order (None if not recorded)."""
    if not scene_dim:
        return None
    scene = _vector_column(table, path, ENVIRONMENT_KEY, scene_dim)[order]
    _check_finite(path, ENVIRONMENT_KEY, scene, episode)
    return scene


def _read_v3_tasks(root: str) -> _Tasks:
    path = os.path.join(root, V3_TASKS_PATH)
    if not os.path.isfile(path):
        return _Tasks(path, {})
    try:
        parquet = pq.ParquetFile(path)
        table = parquet.read()
    except (pa.ArrowException, OSError) as err:
        raise LeRobotFormatError(
            path, "<parquet>", f"a readable parquet file; it is truncated or corrupt ({err})"
        ) from err
    # The task text is the pandas index: a "task" column, or whatever column the pandas
    # metadata names as index (an unnamed index is stored as `__index_level_0__`).
    candidates = ["task"]
    metadata = (table.schema.metadata or {}).get(b"pandas")
    if metadata:
        try:
            candidates += [c for c in json.loads(metadata).get("index_columns", [])
                           if isinstance(c, str)]
        except (json.JSONDecodeError, AttributeError):
            pass
    candidates.append("__index_level_0__")
    text_column = next((c for c in candidates if c in table.column_names), None)
    if text_column is None or "task_index" not in table.column_names:
        raise LeRobotFormatError(
            path, "task_index" if "task_index" not in table.column_names else "task",
            f"columns task_index and task (or a pandas index of task text); got "
            f"{table.column_names}",
        )
    indices = _int_column(table, path, "task_index")
    texts = table.column(text_column).to_pylist()
    return _Tasks(path, {int(i): str(t) for i, t in zip(indices, texts, strict=True)})


def _v3_video_columns(key: str) -> tuple[str, str, str, str]:
    return tuple(f"videos/{key}/{name}" for name in
                 ("chunk_index", "file_index", "from_timestamp", "to_timestamp"))


def _v3_video_spans(table: pa.Table, path: str, rows: int, key: str
                    ) -> list[tuple[int, int, float, float]]:
    """(chunk, file, from_timestamp, to_timestamp) in `key`'s videos of each row of an
    episodes metadata file."""
    names = _v3_video_columns(key)
    for name in names:
        if name not in table.column_names:
            raise LeRobotFormatError(path, name,
                                     "a column locating each episode in its video file; "
                                     "it is missing")
    chunk = _int_column(table, path, names[0])
    file = _int_column(table, path, names[1])
    spans = [column_to_numpy(table.column(name), np.float64) for name in names[2:]]
    for name, values in zip(names[2:], spans, strict=True):
        if not np.isfinite(values).all() or (values < 0).any():
            raise LeRobotFormatError(path, name, "finite timestamps >= 0 (seconds)")
    return [(int(chunk[i]), int(file[i]), float(spans[0][i]), float(spans[1][i]))
            for i in range(rows)]


def _read_v3(root: str, layout: ActionLayout, fps: float, scene_dim: int,
             cameras: list[_Camera]) -> Iterator[JointEpisode]:
    tasks = _read_v3_tasks(root)
    episodes_dir = os.path.join(root, "meta", "episodes")
    meta_files = sorted(glob.glob(os.path.join(episodes_dir, "*", "*.parquet")))
    if not meta_files:
        raise LeRobotFormatError(
            episodes_dir, "meta/episodes",
            "episode metadata files chunk-XXX/file-YYY.parquet, found none",
        )
    meta: dict[int, tuple[int, Any, str]] = {}  # episode -> (length, tasks, metadata file)
    # camera key -> episode -> its span in that camera's videos
    spans: dict[str, dict[int, tuple[int, int, float, float]]] = {c.key: {} for c in cameras}
    for meta_path in meta_files:
        table = _read_parquet(meta_path, ("episode_index", "length", "tasks",
                                          *(name for c in cameras
                                            for name in _v3_video_columns(c.key))))
        episode_index = _int_column(table, meta_path, "episode_index")
        lengths = _int_column(table, meta_path, "length")
        if episode_index is None or lengths is None:
            raise LeRobotFormatError(meta_path, "episode_index" if episode_index is None
                                     else "length", "int64 columns episode_index and length")
        task_lists = (table.column("tasks").to_pylist() if "tasks" in table.column_names
                      else [None] * len(episode_index))
        for e, length, task_list in zip(episode_index, lengths, task_lists, strict=True):
            meta[int(e)] = (int(length), task_list, meta_path)
        for camera in cameras:
            located = _v3_video_spans(table, meta_path, len(lengths), camera.key)
            for e, span in zip(episode_index, located, strict=True):
                spans[camera.key][int(e)] = span

    data_dir = os.path.join(root, "data")
    data_files = sorted(glob.glob(os.path.join(data_dir, "*", "*.parquet")))
    if not data_files:
        raise LeRobotFormatError(data_dir, "data",
                                 "data files chunk-XXX/file-YYY.parquet, found none")
    wanted = (*VECTOR_KEYS, ENVIRONMENT_KEY, "timestamp", "frame_index", "episode_index",
              "task_index")
    # episode -> (data file, states, actions, frame_index, task_index, scene rows,
    # timestamps), unsorted
    found: dict[int, tuple[str, np.ndarray, np.ndarray, Any, Any, Any, Any]] = {}
    for path in data_files:
        table = _read_parquet(path, wanted)
        states = _vector_column(table, path, STATE_KEY, layout.dim)
        actions = _vector_column(table, path, ACTION_KEY, layout.dim)
        episode_index = _int_column(table, path, "episode_index")
        if episode_index is None:
            raise LeRobotFormatError(path, "episode_index",
                                     "an int64 column (v3.0 files hold several episodes)")
        frame_index = _int_column(table, path, "frame_index")
        task_index = _int_column(table, path, "task_index")
        scene = (_vector_column(table, path, ENVIRONMENT_KEY, scene_dim) if scene_dim
                 else None)
        timestamps = _timestamp_column(table, path) if cameras else None
        for e in dict.fromkeys(episode_index.tolist()):  # unique, in order of appearance
            rows = np.flatnonzero(episode_index == e)
            if e in found:
                raise LeRobotFormatError(
                    path, "episode_index",
                    f"each episode in one data file, but episode {e} is also in {found[e][0]}",
                )
            found[e] = (path, states[rows], actions[rows],
                        None if frame_index is None else frame_index[rows],
                        None if task_index is None else task_index[rows],
                        None if scene is None else scene[rows],
                        None if timestamps is None else timestamps[rows])

    for e in sorted(meta):
        length, task_list, meta_path = meta[e]
        if e not in found:
            raise LeRobotFormatError(
                data_dir, "episode_index",
                f"rows of episode {e} (listed in {meta_path}) in some data file, found none",
            )
        path, states, actions, frame_index, task_index, scene, timestamps = found[e]
        if len(states) != length:
            raise LeRobotFormatError(
                path, ACTION_KEY,
                f"{length} rows for episode {e} (its length in {meta_path}), got {len(states)}",
            )
        order = _frame_order(path, frame_index, length, e)
        states, actions = states[order], actions[order]
        _check_finite(path, STATE_KEY, states, e)
        _check_finite(path, ACTION_KEY, actions, e)
        if scene is not None:
            scene = scene[order]
            _check_finite(path, ENVIRONMENT_KEY, scene, e)
        instruction = tasks.instruction(
            path, None if task_index is None else task_index[order], task_list, e)
        videos = {}
        for camera in cameras:
            chunk, file, start, end = spans[camera.key][e]
            if abs((end - start) - length / fps) > camera.tolerance:
                raise LeRobotFormatError(
                    meta_path, _v3_video_columns(camera.key)[3],
                    f"from_timestamp + length / fps = {start + length / fps:.4f} s for "
                    f"episode {e} ({length} frames at {fps:g} Hz) within {camera.tolerance:g} "
                    f"s, got {end:.4f} s")
            videos[camera.key] = (camera.path(chunk_index=chunk, file_index=file), start)
        row_times = _row_times(timestamps, path, order, length, fps, e) if cameras else None
        # The frames go straight into the episode, bound to no local: this generator keeps
        # no reference to them while it waits to be asked for the next episode.
        yield JointEpisode(f"{path}#episode_index={e}", states, actions, instruction,
                           layout.name, fps, scene, **{
                               camera.field: camera.frames(*videos[camera.key], row_times, e)
                               for camera in cameras})
