"""Writing a LeRobot dataset, one episode at a time: `write_lerobot_dataset` takes any iterable
of episodes (a generator included) and hands each to `_V21Writer` or `_V3Writer`, which write
its rows, encode its frames into its video file and fold its statistics in before the next
episode is asked for. Memory holds one episode (the recorder hands over one rollout's batch),
plus in v3.0 the rows of the data file being filled (at most `data_file_size_mb`, written in one
piece, as LeRobot writes its own); the dataset-wide statistics are merged as the episodes pass
(`write_stats`).

Writing is atomic at the dataset level: every file goes into a sibling staging folder (each
file itself under a temporary name, renamed when complete) and the folder is renamed onto
`root` only when everything is written (`commit_staged_dir`), so an interrupted write never
leaves a dataset that looks complete, and an existing dataset being overwritten stays readable
until the new one replaces it.

Episodes that carry head-camera frames (`JointEpisode.images`, all of them or none) also get
LeRobot's video column `observation.images.head`: H.264 MP4s laid out as each version stores
them (see the package docstring), a feature description probed from the first file as LeRobot
does, and per-channel image statistics in [0, 1] of shape [3, 1, 1]. Episodes that carry the
camera's depth (`JointEpisode.depth`, all or none) get `observation.images.head_depth` the same
way: 16-bit gray levels in millimetres (`DEPTH_SCALE_M`; depths beyond 65.535 m are stored as
65.535 m), FFV1-coded (lossless) MP4s, LeRobot's `video.is_depth_map` true, statistics in
metres of shape [1, 1, 1], and the scale under our own key (`psi0_jax.depth_scale_m`), never in
the feature description.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
import uuid
from collections.abc import Callable, Iterable, Sequence
from typing import IO, Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from psi0_jax.data.episodes import JointEpisode
from psi0_jax.data.layouts import ActionLayout, get_layout
from psi0_jax.data.lerobot.schema import (
    ACTION_KEY,
    DEPTH_SCALE_INFO_KEY,
    DEPTH_SCALE_M,
    ENVIRONMENT_KEY,
    HEAD_DEPTH_KEY,
    HEAD_IMAGE_KEY,
    INDEX_KEYS,
    INFO_PATH,
    LAYOUT_INFO_KEY,
    OWN_INFO_KEY,
    STATE_KEY,
    STATS_PATH,
    SUPPORTED_VERSIONS,
    V3_DATA_PATH,
    V3_EPISODES_PATH,
    V3_TASKS_PATH,
    V3_VIDEO_FILE_SIZE_MB,
    V3_VIDEO_PATH,
    V21_DATA_PATH,
    V21_EPISODES_PATH,
    V21_EPISODES_STATS_PATH,
    V21_TASKS_PATH,
    V21_VIDEO_PATH,
    VECTOR_KEYS,
    VIDEO_NAMES,
    layout_feature_names,
)
from psi0_jax.data.lerobot.write_stats import (
    RunningStats,
    feature_stats,
    level_histogram,
    level_stats,
)
from psi0_jax.data.video import DEPTH_FFV1, RGB_H264, VideoEncoding, VideoWriter, probe_video

# Rough uncompressed bytes per frame beyond the two vectors (5 scalars + 2 list offsets).
_SCALAR_BYTES_PER_FRAME = 5 * 8 + 2 * 4
_SPILL_DIR = ".stats-spill"  # inside the staging folder; removed before the commit


def write_lerobot_dataset(
    root: str | os.PathLike,
    episodes: Iterable[JointEpisode],
    version: str = "v2.1",
    robot_type: str = "unitree_g1",
    chunk_size: int = 1000,
    *,
    data_file_size_mb: float = 100.0,
    overwrite: bool = False,
    environment_state_names: Sequence[str] | None = None,
    video_file_size_mb: float = V3_VIDEO_FILE_SIZE_MB,
) -> str:
    """Write `episodes` as a LeRobot dataset at `root` ("v2.1" or "v3.0"); returns `root`.

    `episodes` may be any iterable, a generator included: each episode is written before the
    next is asked for, and none is kept. All episodes must share one layout and fps (a LeRobot
    dataset has one of each); an episode that differs from the first stops the write, and
    nothing is left behind. Episode e gets index e, and each distinct instruction one task
    index in order of first use. `chunk_size` is LeRobot's `chunks_size` (episode files per
    chunk folder in v2.1, data files per chunk folder in v3.0); `data_file_size_mb` bounds a
    v3.0 data file (uncompressed estimate; an episode never spans two files). An existing
    non-empty `root` is an error unless `overwrite`, and it is replaced only once the new
    dataset is complete. `environment_state_names` names the dims of the episodes'
    `environment_state` (if any). Episodes with camera frames (`images`, all or none, one
    frame size) get the video column `observation.images.head`; `video_file_size_mb` bounds a
    v3.0 video file (encoded bytes; an episode never spans two files).
    """
    root = os.path.abspath(os.fspath(root))
    if version not in SUPPORTED_VERSIONS:
        raise ValueError(f"LeRobot version {version!r} cannot be written; expected one of "
                         f"{SUPPORTED_VERSIONS}")
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    if not data_file_size_mb > 0:
        raise ValueError(f"data_file_size_mb must be > 0, got {data_file_size_mb}")
    if not video_file_size_mb > 0:
        raise ValueError(f"video_file_size_mb must be > 0, got {video_file_size_mb}")
    if os.path.lexists(root):
        if not os.path.isdir(root):
            raise FileExistsError(f"{root} exists and is not a folder; not writing a dataset there")
        if os.listdir(root) and not overwrite:
            raise FileExistsError(
                f"{root} is not empty; pass overwrite=True to replace the dataset there"
            )
    names = None if environment_state_names is None else [str(n) for n in
                                                           environment_state_names]

    parent = os.path.dirname(root)
    os.makedirs(parent, exist_ok=True)
    staging = tempfile.mkdtemp(prefix=f".{os.path.basename(root)}.partial-", dir=parent)
    writer: _DatasetWriter | None = None
    try:
        if version == "v2.1":
            writer = _V21Writer(staging, robot_type, chunk_size, names)
        else:
            writer = _V3Writer(staging, robot_type, chunk_size, names, data_file_size_mb,
                               video_file_size_mb)
        for episode in episodes:
            writer.add(episode)
            # Freed before the next is made, so a generator's episodes never overlap.
            del episode
        if not writer.num_episodes:
            raise ValueError("write_lerobot_dataset needs at least one episode")
        writer.finish()
        commit_staged_dir(staging, root)
    except BaseException:
        if writer is not None:
            writer.abort()
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return root


@dataclasses.dataclass(frozen=True)
class _CameraKind:
    """What a camera column stores: which frames of an episode, coded how, with which stats."""

    key: str
    encoding: VideoEncoding
    level_values: np.ndarray  # the value of each stored pixel level, in the stats' unit
    is_depth_map: bool
    levels: Callable[[JointEpisode], np.ndarray]  # the episode's frames as stored levels


def _depth_levels(episode: JointEpisode) -> np.ndarray:
    millimetres = np.rint(episode.depth / DEPTH_SCALE_M)
    return np.minimum(millimetres, np.iinfo(np.uint16).max).astype(np.uint16)


_RGB = _CameraKind(HEAD_IMAGE_KEY, RGB_H264, np.arange(256) / 255.0, is_depth_map=False,
                   levels=lambda episode: episode.images)
_DEPTH = _CameraKind(HEAD_DEPTH_KEY, DEPTH_FFV1, np.arange(2**16) * DEPTH_SCALE_M,
                     is_depth_map=True, levels=_depth_levels)


class _VideoColumn:
    """One camera column's MP4s, filled an episode at a time: one file per episode (v2.1) or
    episodes concatenated into files of up to `file_size_mb` (v3.0), and its statistics."""

    def __init__(self, kind: _CameraKind, staging: str, version: str, shape: tuple[int, ...],
                 fps: float, chunk_size: int, file_size_mb: float):
        self.kind, self.staging, self.version = kind, staging, version
        self.shape, self.fps, self.chunk_size = shape, fps, chunk_size
        self.budget = file_size_mb * 1024 * 1024
        self.histogram = np.zeros((kind.encoding.channels, kind.level_values.size), np.int64)
        self.num_frames = 0
        self.info: dict[str, Any] | None = None  # probed from the first file, at finish()
        self._first_path: str | None = None
        self._writer: VideoWriter | None = None  # v3.0: the file being filled
        self._number = -1  # v3.0: files started so far, minus one
        # v3.0: where each episode lies, for the episodes metadata.
        self.chunk_index: list[int] = []
        self.file_index: list[int] = []
        self.start_frame: list[int] = []

    def _open(self, relative: str) -> VideoWriter:
        path = os.path.join(self.staging, relative)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        self._first_path = self._first_path or path
        height, width = self.shape[:2]
        return VideoWriter(path, height, width, self.fps, encoding=self.kind.encoding)

    def add(self, e: int, frames: np.ndarray) -> dict[str, Any]:
        """Encode episode e's frames; returns its image statistics."""
        if self.version == "v2.1":
            relative = V21_VIDEO_PATH.format(episode_chunk=e // self.chunk_size,
                                             video_key=self.kind.key, episode_index=e)
            with self._open(relative) as writer:
                writer.append(frames)
        else:
            # Encoded bytes trail the frames by the encoder's lookahead: a file may end a
            # little past the budget, as LeRobot's own (size checked between episodes).
            if self._writer is None or self._writer.encoded_bytes >= self.budget:
                if self._writer is not None:
                    self._writer.close()
                    self._writer = None
                self._number += 1
                chunk, file = divmod(self._number, self.chunk_size)
                self._writer = self._open(V3_VIDEO_PATH.format(
                    video_key=self.kind.key, chunk_index=chunk, file_index=file))
            chunk, file = divmod(self._number, self.chunk_size)
            self.chunk_index.append(chunk)
            self.file_index.append(file)
            self.start_frame.append(self._writer.num_frames)
            self._writer.append(frames)
        histogram = level_histogram(frames, self.kind.encoding.channels,
                                    self.kind.level_values.size)
        self.histogram += histogram
        self.num_frames += len(frames)
        return level_stats(histogram, len(frames), self.kind.level_values)

    def finish(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        self.info = _video_info(self._first_path, self.fps, self.kind)

    def abort(self) -> None:
        if self._writer is not None:
            self._writer.abort()
            self._writer = None

    def dataset_stats(self) -> dict[str, Any]:
        return level_stats(self.histogram, self.num_frames, self.kind.level_values)

    def feature(self) -> dict[str, Any]:
        return {"dtype": "video", "shape": list(self.shape), "names": list(VIDEO_NAMES),
                "info": self.info}

    def meta_columns(self, lengths: np.ndarray) -> dict[str, np.ndarray]:
        """v3.0's per-episode columns locating each episode in its file."""
        prefix = f"videos/{self.kind.key}"
        start = np.asarray(self.start_frame, np.int64)
        return {
            f"{prefix}/chunk_index": np.asarray(self.chunk_index, np.int64),
            f"{prefix}/file_index": np.asarray(self.file_index, np.int64),
            # Seconds into the file: frame k of the episode shows at from_timestamp + k / fps.
            f"{prefix}/from_timestamp": start / self.fps,
            f"{prefix}/to_timestamp": (start + lengths) / self.fps,
        }


class _DatasetWriter:
    """What both versions share: the checks of each episode against the first, task indices,
    per-frame tables, statistics and the camera columns. Subclasses place the files."""

    version = ""

    def __init__(self, staging: str, robot_type: str, chunk_size: int,
                 environment_state_names: list[str] | None, video_file_size_mb: float):
        self.staging = staging
        self.robot_type = robot_type
        self.chunk_size = chunk_size
        self.environment_state_names = environment_state_names
        self.video_file_size_mb = video_file_size_mb
        self.num_episodes = 0
        self.total_frames = 0
        self.lengths: list[int] = []
        self.tasks: list[str] = []
        self._task_of: dict[str, int] = {}
        self.task_index: list[int] = []
        self.layout: ActionLayout | None = None
        self.fps = 0.0
        self.scene_dim = 0
        self.image_shape: tuple[int, int, int] | None = None
        self.depth_shape: tuple[int, int] | None = None
        self.stats: dict[str, RunningStats] = {}
        self.videos: list[_VideoColumn] = []

    def add(self, episode: JointEpisode) -> None:
        e = self.num_episodes
        self._check(e, episode)
        if episode.instruction not in self._task_of:
            self._task_of[episode.instruction] = len(self.tasks)
            self.tasks.append(episode.instruction)
        self.task_index.append(self._task_of[episode.instruction])
        columns = self._frame_columns(e, episode)
        episode_stats = {key: feature_stats(values) for key, values in columns.items()}
        for key, values in columns.items():
            if key not in self.stats:
                spill = os.path.join(self.staging, _SPILL_DIR, f"{len(self.stats)}.bin")
                self.stats[key] = RunningStats(spill)
            self.stats[key].update(values)
        self._write_rows(e, _table(columns), episode.num_frames)
        for column in self.videos:
            episode_stats[column.kind.key] = column.add(e, column.kind.levels(episode))
        self.lengths.append(episode.num_frames)
        self._record_episode(e, episode_stats)
        self.total_frames += episode.num_frames
        self.num_episodes += 1

    def _check(self, e: int, episode: JointEpisode) -> None:
        if not isinstance(episode, JointEpisode):
            raise TypeError(f"episode {e}: expected a JointEpisode, got {type(episode).__name__}")
        if e == 0:
            self.layout = get_layout(episode.layout)
            self.fps = episode.fps
            self.scene_dim = episode.scene_dim
            self.image_shape = episode.image_shape
            self.depth_shape = episode.depth_shape
            names = self.environment_state_names
            if names is not None and len(names) != self.scene_dim:
                raise ValueError(f"environment_state_names: expected {self.scene_dim} names (one "
                                 f"per environment_state dim), got {len(names)}")
            for kind, shape in ((_RGB, self.image_shape), (_DEPTH, self.depth_shape)):
                if shape is not None:
                    shape = (*shape[:2], kind.encoding.channels)
                    self.videos.append(_VideoColumn(kind, self.staging, self.version, shape,
                                                    self.fps, self.chunk_size,
                                                    self.video_file_size_mb))
            return
        if episode.layout != self.layout.name or episode.fps != self.fps:
            raise ValueError(
                f"episode {e} ({episode.path}): layout {episode.layout!r} at {episode.fps} fps "
                f"differs from episode 0's {self.layout.name!r} at {self.fps} fps; one dataset "
                f"holds one layout and one rate")
        if episode.scene_dim != self.scene_dim:
            raise ValueError(
                f"episode {e} ({episode.path}): environment_state width {episode.scene_dim} "
                f"differs from episode 0's {self.scene_dim} (0 = none); a dataset records the "
                "scene state for every episode, with one width, or for none")
        if episode.image_shape != self.image_shape:
            raise ValueError(
                f"episode {e} ({episode.path}): camera frames {episode.image_shape} differ from "
                f"episode 0's {self.image_shape} (None = none); a dataset records the head "
                "camera for every episode, at one size, or for none")
        if episode.depth_shape != self.depth_shape:
            raise ValueError(
                f"episode {e} ({episode.path}): depth frames {episode.depth_shape} differ from "
                f"episode 0's {self.depth_shape} (None = none); a dataset records the head "
                "camera's depth for every episode, at one size, or for none")

    def _frame_columns(self, e: int, episode: JointEpisode) -> dict[str, np.ndarray]:
        """Every feature of episode e as a [T, k] matrix (vectors) or [T] column (scalars)."""
        frames = np.arange(episode.num_frames, dtype=np.int64)
        scene = {} if episode.environment_state is None else {
            ENVIRONMENT_KEY: episode.environment_state}
        return {
            STATE_KEY: episode.states,
            ACTION_KEY: episode.actions,
            **scene,
            # Divided in float64 then rounded once, so timestamp * fps recovers frame_index.
            "timestamp": (frames / self.fps).astype(np.float32),
            "frame_index": frames,
            "episode_index": np.full(episode.num_frames, e, np.int64),
            "index": frames + self.total_frames,
            "task_index": np.full(episode.num_frames, self.task_index[e], np.int64),
        }

    def _write_rows(self, e: int, table: pa.Table, length: int) -> None:
        raise NotImplementedError

    def _record_episode(self, e: int, stats: dict[str, dict[str, Any]]) -> None:
        raise NotImplementedError

    def finish(self) -> None:
        raise NotImplementedError

    def abort(self) -> None:
        for column in self.videos:
            column.abort()
        for running in self.stats.values():
            running.close()

    def _finish_common(self) -> dict[str, Any]:
        """Close the videos and the running stats; returns the dataset-wide stats."""
        for column in self.videos:
            column.finish()
        stats = {key: running.finalize() for key, running in self.stats.items()}
        for column in self.videos:
            stats[column.kind.key] = column.dataset_stats()
        spill = os.path.join(self.staging, _SPILL_DIR)
        if os.path.isdir(spill):
            os.rmdir(spill)
        return stats

    def features(self) -> dict[str, Any]:
        names = layout_feature_names(self.layout)
        vector = {"dtype": "float32", "shape": [self.layout.dim], "names": names}
        features: dict[str, Any] = {key: dict(vector) for key in VECTOR_KEYS}
        if self.scene_dim:
            features[ENVIRONMENT_KEY] = {"dtype": "float32", "shape": [self.scene_dim],
                                         "names": self.environment_state_names}
        for column in self.videos:
            features[column.kind.key] = column.feature()
        features["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
        for key in INDEX_KEYS:
            features[key] = {"dtype": "int64", "shape": [1], "names": None}
        return features

    def info(self) -> dict[str, Any]:
        # LeRobot writes integral rates as ints; keep a fractional rate exact.
        fps = int(self.fps) if float(self.fps).is_integer() else self.fps
        info: dict[str, Any] = {
            "codebase_version": self.version,
            "robot_type": self.robot_type,
            "total_episodes": self.num_episodes,
            "total_frames": self.total_frames,
            "total_tasks": len(self.tasks),
        }
        if self.version == "v2.1":
            # v2.1 counts video files: one per episode and camera.
            info.update(total_videos=self.num_episodes * len(self.videos),
                        total_chunks=-(-self.num_episodes // self.chunk_size))
        info["chunks_size"] = self.chunk_size
        info.update(fps=fps, splits={"train": f"0:{self.num_episodes}"})
        info["data_path"] = V21_DATA_PATH if self.version == "v2.1" else V3_DATA_PATH
        info["video_path"] = (None if not self.videos else
                              V21_VIDEO_PATH if self.version == "v2.1" else V3_VIDEO_PATH)
        info["features"] = self.features()
        info[OWN_INFO_KEY] = {LAYOUT_INFO_KEY: self.layout.name}
        depth = {c.kind.key: DEPTH_SCALE_M for c in self.videos if c.kind.is_depth_map}
        if depth:
            info[OWN_INFO_KEY][DEPTH_SCALE_INFO_KEY] = depth
        return info


class _V21Writer(_DatasetWriter):
    """One parquet file (and MP4 per camera) per episode; the episode lists and their stats as
    JSON lines, appended as each episode is written."""

    version = "v2.1"

    def __init__(self, staging: str, robot_type: str, chunk_size: int,
                 environment_state_names: list[str] | None):
        super().__init__(staging, robot_type, chunk_size, environment_state_names,
                         V3_VIDEO_FILE_SIZE_MB)
        self._episodes = _JsonLines(os.path.join(staging, V21_EPISODES_PATH))
        self._episodes_stats = _JsonLines(os.path.join(staging, V21_EPISODES_STATS_PATH))

    def _write_rows(self, e: int, table: pa.Table, length: int) -> None:
        relative = V21_DATA_PATH.format(episode_chunk=e // self.chunk_size, episode_index=e)
        _write_parquet(os.path.join(self.staging, relative), table)

    def _record_episode(self, e: int, stats: dict[str, dict[str, Any]]) -> None:
        self._episodes.write({"episode_index": e, "tasks": [self.tasks[self.task_index[e]]],
                              "length": self.lengths[e]})
        self._episodes_stats.write({"episode_index": e, "stats": stats})

    def finish(self) -> None:
        stats = self._finish_common()
        _write_jsonl(os.path.join(self.staging, V21_TASKS_PATH),
                     ({"task_index": i, "task": task} for i, task in enumerate(self.tasks)))
        self._episodes.close()
        self._episodes_stats.close()
        # Not part of v2.1 proper (it aggregates episodes_stats.jsonl on load), but v2.0
        # readers and `dataset_stats` use it, and it carries exact dataset-wide quantiles
        # (`dataset_stats` ignores it once its count is not the dataset's: a tool appended).
        _write_json(os.path.join(self.staging, STATS_PATH), stats)
        # Last: info.json is what makes a folder a dataset.
        _write_json(os.path.join(self.staging, INFO_PATH), self.info())

    def abort(self) -> None:
        super().abort()
        self._episodes.abort()
        self._episodes_stats.abort()


class _V3Writer(_DatasetWriter):
    """Episodes concatenated into data files of up to `data_file_size_mb` (each written whole
    when the next episode would overflow it) and into video files of up to
    `video_file_size_mb`; the episodes metadata and stats at the end."""

    version = "v3.0"

    def __init__(self, staging: str, robot_type: str, chunk_size: int,
                 environment_state_names: list[str] | None, data_file_size_mb: float,
                 video_file_size_mb: float):
        super().__init__(staging, robot_type, chunk_size, environment_state_names,
                         video_file_size_mb)
        self.data_file_size_mb = data_file_size_mb
        self._budget = data_file_size_mb * 1024 * 1024
        self._file_tables: list[pa.Table] = []
        self._file_bytes = 0.0
        self._file_number = 0
        self.data_chunk: list[int] = []
        self.data_file: list[int] = []
        self._episode_stats: dict[tuple[str, str], list[Any]] = {}

    def _write_rows(self, e: int, table: pa.Table, length: int) -> None:
        # Episodes fill files in order; a new file starts when the next episode would
        # overflow the current one, and after `chunk_size` files the next chunk folder begins.
        size = float(length) * (2 * 4 * self.layout.dim + _SCALAR_BYTES_PER_FRAME)
        if self._file_tables and self._file_bytes + size > self._budget:
            self._flush_data_file()
            self._file_number += 1
        chunk, file = divmod(self._file_number, self.chunk_size)
        self.data_chunk.append(chunk)
        self.data_file.append(file)
        self._file_tables.append(table)
        self._file_bytes += size

    def _flush_data_file(self) -> None:
        chunk, file = divmod(self._file_number, self.chunk_size)
        relative = V3_DATA_PATH.format(chunk_index=chunk, file_index=file)
        _write_parquet(os.path.join(self.staging, relative),
                       pa.concat_tables(self._file_tables))
        self._file_tables, self._file_bytes = [], 0.0

    def _record_episode(self, e: int, stats: dict[str, dict[str, Any]]) -> None:
        # As arrays, not nested lists: Python floats would cost several times the bytes.
        for key, entry in stats.items():
            for stat, value in entry.items():
                self._episode_stats.setdefault((key, stat), []).append(np.asarray(value))

    def finish(self) -> None:
        self._flush_data_file()
        stats = self._finish_common()
        tasks = pa.table({
            "task_index": pa.array(np.arange(len(self.tasks), dtype=np.int64)),
            "task": pa.array(self.tasks, pa.string()),
        }).replace_schema_metadata({b"pandas": _pandas_index_metadata("task", "task_index")})
        _write_parquet(os.path.join(self.staging, V3_TASKS_PATH), tasks)

        num = self.num_episodes
        lengths = np.asarray(self.lengths, np.int64)
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
        columns: dict[str, Any] = {
            "episode_index": pa.array(np.arange(num, dtype=np.int64)),
            "tasks": pa.array([[self.tasks[self.task_index[e]]] for e in range(num)],
                              pa.list_(pa.string())),
            "length": pa.array(lengths),
            "data/chunk_index": pa.array(np.asarray(self.data_chunk, np.int64)),
            "data/file_index": pa.array(np.asarray(self.data_file, np.int64)),
            "dataset_from_index": pa.array(starts),
            "dataset_to_index": pa.array(starts + lengths),
        }
        for column in self.videos:
            for name, values in column.meta_columns(lengths).items():
                columns[name] = pa.array(values)
        columns["meta/episodes/chunk_index"] = pa.array(np.zeros(num, np.int64))
        columns["meta/episodes/file_index"] = pa.array(np.zeros(num, np.int64))
        for (key, stat), values in self._episode_stats.items():
            kind = pa.int64() if stat == "count" else pa.float64()
            # Image stats are [C, 1, 1]: nested lists, one level per dim.
            for _ in range(values[0].ndim):
                kind = pa.list_(kind)
            columns[f"stats/{key}/{stat}"] = pa.array([v.tolist() for v in values], kind)
        _write_parquet(os.path.join(self.staging, V3_EPISODES_PATH.format(chunk_index=0,
                                                                          file_index=0)),
                       pa.table(columns))
        _write_json(os.path.join(self.staging, STATS_PATH), stats)
        info = self.info()
        info["data_files_size_in_mb"] = self.data_file_size_mb
        info["video_files_size_in_mb"] = self.video_file_size_mb if self.videos else 0
        # Keep LeRobot's key order (sizes right after chunks_size) for readers that diff info
        # files.
        order = ["codebase_version", "robot_type", "total_episodes", "total_frames",
                 "total_tasks", "chunks_size", "data_files_size_in_mb", "video_files_size_in_mb"]
        info = {**{k: info[k] for k in order}, **{k: v for k, v in info.items() if k not in order}}
        _write_json(os.path.join(self.staging, INFO_PATH), info)


def _table(columns: dict[str, np.ndarray]) -> pa.Table:
    return pa.table({key: _list_array(values) if values.ndim == 2 else pa.array(values)
                     for key, values in columns.items()})


def _list_array(values: np.ndarray) -> pa.ListArray:
    rows, width = values.shape
    offsets = pa.array(np.arange(rows + 1, dtype=np.int32) * width)
    flat = pa.array(np.ascontiguousarray(values).reshape(-1))
    return pa.ListArray.from_arrays(offsets, flat)


def _video_info(path: str, fps: float, kind: _CameraKind) -> dict[str, Any]:
    """A video feature's `info`, with the keys LeRobot probes from its first file."""
    probe = probe_video(path)
    return {
        "video.height": probe.height,
        "video.width": probe.width,
        "video.codec": probe.codec,
        "video.pix_fmt": probe.pix_fmt,
        "video.is_depth_map": kind.is_depth_map,
        "video.fps": int(fps) if float(fps).is_integer() else fps,
        "video.channels": kind.encoding.channels,
        "has_audio": probe.has_audio,
    }


class _JsonLines:
    """A JSON-lines file written a row at a time under a temporary name, renamed at close()."""

    def __init__(self, path: str):
        self.path = path
        self._tmp = f"{path}.tmp-{uuid.uuid4().hex[:8]}"
        self._file: IO[str] | None = None

    def write(self, row: Any) -> None:
        if self._file is None:
            os.makedirs(os.path.dirname(self.path), exist_ok=True)
            self._file = open(self._tmp, "w", encoding="utf-8")  # noqa: SIM115
        self._file.write(json.dumps(row, ensure_ascii=False) + "\n")

    def close(self) -> None:
        if self._file is None:
            _write_text(self.path, "")
            return
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        self._file = None
        os.replace(self._tmp, self.path)

    def abort(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
        if os.path.exists(self._tmp):
            os.remove(self._tmp)


def _pandas_index_metadata(index_column: str, value_column: str) -> bytes:
    # LeRobot v3 reads tasks with pandas and looks tasks up by the frame's index (the task
    # text); this schema metadata is what makes `pandas.read_parquet` restore that index.
    return json.dumps({
        "index_columns": [index_column],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": value_column, "field_name": value_column, "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": index_column, "field_name": index_column, "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }).encode()


def _atomic_write(path: str, write: Callable[[str], None]) -> None:
    """`write(tmp)` then rename onto `path`: a reader never sees a half-written file."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = f"{path}.tmp-{uuid.uuid4().hex[:8]}"
    try:
        write(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def _write_parquet(path: str, table: pa.Table) -> None:
    _atomic_write(path, lambda tmp: pq.write_table(table, tmp))


def _write_text(path: str, text: str) -> None:
    def write(tmp: str) -> None:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
    _atomic_write(path, write)


def _write_json(path: str, data: Any) -> None:
    _write_text(path, json.dumps(data, indent=4, ensure_ascii=False) + "\n")


def _write_jsonl(path: str, rows: Iterable[Any]) -> None:
    _write_text(path, "".join(json.dumps(row, ensure_ascii=False) + "\n" for row in rows))


def commit_staged_dir(staging: str, root: str) -> None:
    """Move the complete staging folder onto `root`, replacing what was there."""
    if os.path.lexists(root):
        # Two renames: between them `root` is briefly absent (never half-written); a crash
        # there leaves the old dataset whole under the `.old-` name.
        old = f"{root}.old-{uuid.uuid4().hex[:8]}"
        os.rename(root, old)
        os.rename(staging, root)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(staging, root)
    try:
        fd = os.open(os.path.dirname(root), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)  # make the rename itself durable
    except OSError:
        pass
    finally:
        os.close(fd)
