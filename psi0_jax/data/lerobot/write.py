"""Writing a LeRobot dataset: `write_lerobot_dataset` checks the episodes, `_DatasetPlan` works
out the indices, tasks, per-frame tables and stats both versions share, and `_write_v21` /
`_write_v3` lay the files out. Writing is atomic at the dataset level: every file goes into a
sibling staging folder (each file itself under a temporary name, renamed when complete) and the
folder is renamed onto `root` only when everything is written (`commit_staged_dir`), so an interrupted
write never leaves a dataset that looks complete, and an existing dataset being overwritten
stays readable until the new one replaces it.

Episodes that carry head-camera frames (`JointEpisode.images`, all of them or none) also get
LeRobot's video column `observation.images.head`: H.264 MP4s laid out as each version stores
them (see the package docstring), a feature description probed from the first file as LeRobot
does, and per-channel image statistics in [0, 1] of shape [3, 1, 1].
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import uuid
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from psi0_jax.data.episodes import JointEpisode
from psi0_jax.data.layouts import ActionLayout, get_layout
from psi0_jax.data.lerobot.schema import (
    ACTION_KEY,
    ENVIRONMENT_KEY,
    HEAD_IMAGE_KEY,
    INDEX_KEYS,
    INFO_PATH,
    LAYOUT_INFO_KEY,
    OWN_INFO_KEY,
    QUANTILES,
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
from psi0_jax.data.video import VideoWriter, probe_video

# Rough uncompressed bytes per frame beyond the two vectors (5 scalars + 2 list offsets).
_SCALAR_BYTES_PER_FRAME = 5 * 8 + 2 * 4


def write_lerobot_dataset(
    root: str | os.PathLike,
    episodes: Sequence[JointEpisode],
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

    All episodes must share one layout and fps (a LeRobot dataset has one of each). Episode e
    gets index e, and each distinct instruction one task index in order of first use.
    `chunk_size` is LeRobot's `chunks_size` (episode files per chunk folder in v2.1, data files
    per chunk folder in v3.0); `data_file_size_mb` bounds a v3.0 data file (uncompressed
    estimate; an episode never spans two files). An existing non-empty `root` is an error
    unless `overwrite`, and it is replaced only once the new dataset is complete.
    `environment_state_names` names the dims of the episodes' `environment_state` (if any).
    Episodes with camera frames (`images`, all or none, one frame size) get the video column
    `observation.images.head`; `video_file_size_mb` bounds a v3.0 video file (encoded bytes;
    an episode never spans two files).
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
    episodes = list(episodes)
    if not episodes:
        raise ValueError("write_lerobot_dataset needs at least one episode")
    for i, episode in enumerate(episodes):
        if not isinstance(episode, JointEpisode):
            raise TypeError(f"episode {i}: expected a JointEpisode, got {type(episode).__name__}")
    layout = get_layout(episodes[0].layout)
    fps = episodes[0].fps
    for i, episode in enumerate(episodes):
        if episode.layout != layout.name or episode.fps != fps:
            raise ValueError(
                f"episode {i} ({episode.path}): layout {episode.layout!r} at {episode.fps} fps "
                f"differs from episode 0's {layout.name!r} at {fps} fps; one dataset holds one "
                f"layout and one rate"
            )
    scene_dims = {episode.scene_dim for episode in episodes}
    if len(scene_dims) != 1:
        raise ValueError(
            f"episodes disagree on environment_state widths {sorted(scene_dims)} (0 = none); "
            "a dataset records the scene state for every episode, with one width, or for none")
    scene_dim = scene_dims.pop()
    image_shapes = {episode.image_shape for episode in episodes}
    if len(image_shapes) != 1:
        raise ValueError(
            f"episodes disagree on camera frames {sorted(map(str, image_shapes))} (None = "
            "none); a dataset records the head camera for every episode, at one size, or for "
            "none")
    if environment_state_names is not None:
        environment_state_names = [str(n) for n in environment_state_names]
        if len(environment_state_names) != scene_dim:
            raise ValueError(f"environment_state_names: expected {scene_dim} names (one per "
                             f"environment_state dim), got {len(environment_state_names)}")
    if os.path.lexists(root):
        if not os.path.isdir(root):
            raise FileExistsError(f"{root} exists and is not a folder; not writing a dataset there")
        if os.listdir(root) and not overwrite:
            raise FileExistsError(
                f"{root} is not empty; pass overwrite=True to replace the dataset there"
            )

    parent = os.path.dirname(root)
    os.makedirs(parent, exist_ok=True)
    staging = tempfile.mkdtemp(prefix=f".{os.path.basename(root)}.partial-", dir=parent)
    try:
        plan = _DatasetPlan(episodes, layout, fps, environment_state_names)
        if version == "v2.1":
            _write_v21(staging, plan, robot_type, chunk_size)
        else:
            _write_v3(staging, plan, robot_type, chunk_size, data_file_size_mb,
                      video_file_size_mb)
        commit_staged_dir(staging, root)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return root


class _DatasetPlan:
    """Indices, tasks, per-frame tables and stats shared by both version writers."""

    def __init__(self, episodes: list[JointEpisode], layout: ActionLayout, fps: float,
                 environment_state_names: list[str] | None = None):
        self.episodes = episodes
        self.layout = layout
        self.fps = fps
        self.scene_dim = episodes[0].scene_dim  # checked equal for all episodes
        self.image_shape = episodes[0].image_shape  # likewise; None: no video column
        self.video_info: dict[str, Any] | None = None  # probed from the first video written
        self.environment_state_names = environment_state_names
        self.tasks: list[str] = []
        task_of: dict[str, int] = {}
        self.task_index: list[int] = []
        for episode in episodes:
            if episode.instruction not in task_of:
                task_of[episode.instruction] = len(self.tasks)
                self.tasks.append(episode.instruction)
            self.task_index.append(task_of[episode.instruction])
        lengths = np.array([e.num_frames for e in episodes], np.int64)
        self.lengths = lengths
        self.starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
        self.total_frames = int(lengths.sum())

    def frame_columns(self, e: int) -> dict[str, np.ndarray]:
        """Every feature of episode e as a [T, k] matrix (vectors) or [T] column (scalars)."""
        episode = self.episodes[e]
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
            "index": frames + self.starts[e],
            "task_index": np.full(episode.num_frames, self.task_index[e], np.int64),
        }

    def table(self, e: int) -> pa.Table:
        columns = self.frame_columns(e)
        arrays = {}
        for key, values in columns.items():
            arrays[key] = _list_array(values) if values.ndim == 2 else pa.array(values)
        return pa.table(arrays)

    def features(self) -> dict[str, Any]:
        names = layout_feature_names(self.layout)
        vector = {"dtype": "float32", "shape": [self.layout.dim], "names": names}
        features: dict[str, Any] = {key: dict(vector) for key in VECTOR_KEYS}
        if self.scene_dim:
            features[ENVIRONMENT_KEY] = {"dtype": "float32", "shape": [self.scene_dim],
                                         "names": self.environment_state_names}
        if self.image_shape is not None:
            if self.video_info is None:
                raise RuntimeError("the video feature is described after the videos are written")
            features[HEAD_IMAGE_KEY] = {"dtype": "video", "shape": list(self.image_shape),
                                        "names": list(VIDEO_NAMES), "info": self.video_info}
        features["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
        for key in INDEX_KEYS:
            features[key] = {"dtype": "int64", "shape": [1], "names": None}
        return features

    def episode_stats(self, e: int) -> dict[str, dict[str, list]]:
        stats = {key: _feature_stats(values) for key, values in self.frame_columns(e).items()}
        if self.image_shape is not None:
            stats[HEAD_IMAGE_KEY] = _image_stats(*_image_histogram(self.episodes[e].images))
        return stats

    def dataset_stats(self) -> dict[str, dict[str, list]]:
        per_episode = [self.frame_columns(e) for e in range(len(self.episodes))]
        stats = {
            key: _feature_stats(np.concatenate([cols[key] for cols in per_episode], axis=0))
            for key in per_episode[0]
        }
        if self.image_shape is not None:
            # Summed level histograms give the exact dataset-wide pixel statistics.
            histograms = [_image_histogram(e.images) for e in self.episodes]
            stats[HEAD_IMAGE_KEY] = _image_stats(sum(h for h, _ in histograms),
                                                 sum(n for _, n in histograms))
        return stats

    def info(self, version: str, robot_type: str, chunk_size: int) -> dict[str, Any]:
        # LeRobot writes integral rates as ints; keep a fractional rate exact.
        fps = int(self.fps) if float(self.fps).is_integer() else self.fps
        info: dict[str, Any] = {
            "codebase_version": version,
            "robot_type": robot_type,
            "total_episodes": len(self.episodes),
            "total_frames": self.total_frames,
            "total_tasks": len(self.tasks),
        }
        videos = self.image_shape is not None
        if version == "v2.1":
            # v2.1 counts video files: one per episode and camera.
            info.update(total_videos=len(self.episodes) if videos else 0,
                        total_chunks=-(-len(self.episodes) // chunk_size))
        info["chunks_size"] = chunk_size
        info.update(fps=fps, splits={"train": f"0:{len(self.episodes)}"})
        info["data_path"] = V21_DATA_PATH if version == "v2.1" else V3_DATA_PATH
        info["video_path"] = (None if not videos else
                              V21_VIDEO_PATH if version == "v2.1" else V3_VIDEO_PATH)
        info["features"] = self.features()
        info[OWN_INFO_KEY] = {LAYOUT_INFO_KEY: self.layout.name}
        return info


def _list_array(values: np.ndarray) -> pa.ListArray:
    rows, width = values.shape
    offsets = pa.array(np.arange(rows + 1, dtype=np.int32) * width)
    flat = pa.array(np.ascontiguousarray(values).reshape(-1))
    return pa.ListArray.from_arrays(offsets, flat)


def _feature_stats(values: np.ndarray) -> dict[str, list]:
    """LeRobot-style stats of a [T, k] or [T] feature: lists of k floats (count: [T])."""
    matrix = np.asarray(values, np.float64).reshape(values.shape[0], -1)
    stats: dict[str, list] = {
        "min": matrix.min(axis=0).tolist(),
        "max": matrix.max(axis=0).tolist(),
        "mean": matrix.mean(axis=0).tolist(),
        "std": matrix.std(axis=0).tolist(),  # population std, as LeRobot and numpy's default
        "count": [int(matrix.shape[0])],
    }
    quantiles = np.quantile(matrix, list(QUANTILES.values()), axis=0)
    for name, row in zip(QUANTILES, quantiles, strict=True):
        stats[name] = row.tolist()
    return stats


def _image_histogram(frames: np.ndarray) -> tuple[np.ndarray, int]:
    """Per-channel counts of the 256 pixel levels of uint8 frames [T, H, W, 3], and T."""
    channels = frames.reshape(-1, 3)
    histogram = np.stack([np.bincount(channels[:, c], minlength=256) for c in range(3)])
    return histogram.astype(np.int64), int(frames.shape[0])


def _image_stats(histogram: np.ndarray, num_frames: int) -> dict[str, list]:
    """LeRobot's image statistics from level histograms [3, 256]: per channel in [0, 1], each
    shaped [3, 1, 1] (channel-first, broadcastable over a frame), count [frames].

    Exact, since pixels take 256 levels; quantiles are the lowest level reaching the fraction.
    """
    levels = np.arange(256) / 255.0
    total = histogram.sum(axis=1)
    mean = histogram @ levels / total
    var = histogram @ levels**2 / total - mean**2
    cdf = np.cumsum(histogram, axis=1)
    present = histogram > 0
    stats = {
        "min": levels[np.argmax(present, axis=1)],
        "max": levels[255 - np.argmax(present[:, ::-1], axis=1)],
        "mean": mean,
        "std": np.sqrt(np.maximum(var, 0.0)),
    }
    for name, q in QUANTILES.items():
        stats[name] = levels[np.argmax(cdf >= q * total[:, None], axis=1)]
    out: dict[str, list] = {k: v.reshape(3, 1, 1).tolist() for k, v in stats.items()}
    out["count"] = [num_frames]
    return {k: out[k] for k in ("min", "max", "mean", "std", "count", *QUANTILES)}


def _video_info(path: str, fps: float) -> dict[str, Any]:
    """A video feature's `info`, with the keys LeRobot probes from its first file."""
    probe = probe_video(path)
    return {
        "video.height": probe.height,
        "video.width": probe.width,
        "video.codec": probe.codec,
        "video.pix_fmt": probe.pix_fmt,
        "video.is_depth_map": False,
        "video.fps": int(fps) if float(fps).is_integer() else fps,
        "video.channels": 3,
        "has_audio": probe.has_audio,
    }


def _write_v21(staging: str, plan: _DatasetPlan, robot_type: str, chunk_size: int) -> None:
    for e in range(len(plan.episodes)):
        relative = V21_DATA_PATH.format(episode_chunk=e // chunk_size, episode_index=e)
        _write_parquet(os.path.join(staging, relative), plan.table(e))
        if plan.image_shape is not None:
            video = os.path.join(staging, V21_VIDEO_PATH.format(
                episode_chunk=e // chunk_size, video_key=HEAD_IMAGE_KEY, episode_index=e))
            os.makedirs(os.path.dirname(video), exist_ok=True)
            height, width, _ = plan.image_shape
            with VideoWriter(video, height, width, plan.fps) as writer:
                writer.append(plan.episodes[e].images)
            if e == 0:
                plan.video_info = _video_info(video, plan.fps)
    _write_jsonl(os.path.join(staging, V21_TASKS_PATH),
                 ({"task_index": i, "task": task} for i, task in enumerate(plan.tasks)))
    _write_jsonl(os.path.join(staging, V21_EPISODES_PATH), (
        {"episode_index": e, "tasks": [plan.tasks[plan.task_index[e]]],
         "length": int(plan.lengths[e])}
        for e in range(len(plan.episodes))
    ))
    _write_jsonl(os.path.join(staging, V21_EPISODES_STATS_PATH), (
        {"episode_index": e, "stats": plan.episode_stats(e)} for e in range(len(plan.episodes))
    ))
    # Not part of v2.1 proper (it aggregates episodes_stats.jsonl on load), but v2.0 readers
    # and `dataset_stats` use it, and it carries exact dataset-wide quantiles.
    _write_json(os.path.join(staging, STATS_PATH), plan.dataset_stats())
    # Last: info.json is what makes a folder a dataset.
    _write_json(os.path.join(staging, INFO_PATH), plan.info("v2.1", robot_type, chunk_size))


def _write_v3_videos(staging: str, plan: _DatasetPlan, chunk_size: int,
                     video_file_size_mb: float) -> dict[str, np.ndarray]:
    """Encode the episodes' frames in order into files of up to `video_file_size_mb`, each
    episode's frames continuing the file's clock; returns the per-episode meta columns."""
    height, width, _ = plan.image_shape
    budget = video_file_size_mb * 1024 * 1024
    num = len(plan.episodes)
    chunk_index, file_index = np.zeros(num, np.int64), np.zeros(num, np.int64)
    start_frame = np.zeros(num, np.int64)
    writer, number = None, -1
    try:
        for e, episode in enumerate(plan.episodes):
            # Encoded bytes trail the frames by the encoder's lookahead: a file may end a
            # little past the budget, as LeRobot's own (size checked between episodes).
            if writer is None or writer.encoded_bytes >= budget:
                if writer is not None:
                    writer.close()
                number += 1
                chunk, file = divmod(number, chunk_size)
                path = os.path.join(staging, V3_VIDEO_PATH.format(
                    video_key=HEAD_IMAGE_KEY, chunk_index=chunk, file_index=file))
                os.makedirs(os.path.dirname(path), exist_ok=True)
                writer = VideoWriter(path, height, width, plan.fps)
            chunk_index[e], file_index[e] = divmod(number, chunk_size)
            start_frame[e] = writer.num_frames
            writer.append(episode.images)
        writer.close()
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    plan.video_info = _video_info(os.path.join(staging, V3_VIDEO_PATH.format(
        video_key=HEAD_IMAGE_KEY, chunk_index=0, file_index=0)), plan.fps)
    prefix = f"videos/{HEAD_IMAGE_KEY}"
    return {
        f"{prefix}/chunk_index": chunk_index,
        f"{prefix}/file_index": file_index,
        # Seconds into the file: frame k of the episode shows at from_timestamp + k / fps.
        f"{prefix}/from_timestamp": start_frame / plan.fps,
        f"{prefix}/to_timestamp": (start_frame + plan.lengths) / plan.fps,
    }


def _write_v3(staging: str, plan: _DatasetPlan, robot_type: str, chunk_size: int,
              data_file_size_mb: float, video_file_size_mb: float) -> None:
    frame_bytes = 2 * 4 * plan.layout.dim + _SCALAR_BYTES_PER_FRAME
    budget = data_file_size_mb * 1024 * 1024
    # Assign episodes to files in order, starting a new file when the next episode would
    # overflow the current one; after `chunk_size` files the next chunk folder begins.
    files: list[list[int]] = [[]]
    file_bytes = 0.0
    for e, length in enumerate(plan.lengths):
        size = float(length) * frame_bytes
        if files[-1] and file_bytes + size > budget:
            files.append([])
            file_bytes = 0.0
        files[-1].append(e)
        file_bytes += size
    location = {}
    for number, members in enumerate(files):
        chunk_index, file_index = divmod(number, chunk_size)
        relative = V3_DATA_PATH.format(chunk_index=chunk_index, file_index=file_index)
        _write_parquet(os.path.join(staging, relative),
                       pa.concat_tables([plan.table(e) for e in members]))
        location.update({e: (chunk_index, file_index) for e in members})

    tasks = pa.table({
        "task_index": pa.array(np.arange(len(plan.tasks), dtype=np.int64)),
        "task": pa.array(plan.tasks, pa.string()),
    }).replace_schema_metadata({b"pandas": _pandas_index_metadata("task", "task_index")})
    _write_parquet(os.path.join(staging, V3_TASKS_PATH), tasks)

    num = len(plan.episodes)
    columns: dict[str, Any] = {
        "episode_index": pa.array(np.arange(num, dtype=np.int64)),
        "tasks": pa.array([[plan.tasks[plan.task_index[e]]] for e in range(num)],
                          pa.list_(pa.string())),
        "length": pa.array(plan.lengths),
        "data/chunk_index": pa.array(np.array([location[e][0] for e in range(num)], np.int64)),
        "data/file_index": pa.array(np.array([location[e][1] for e in range(num)], np.int64)),
        "dataset_from_index": pa.array(plan.starts),
        "dataset_to_index": pa.array(plan.starts + plan.lengths),
    }
    if plan.image_shape is not None:
        for name, values in _write_v3_videos(staging, plan, chunk_size,
                                             video_file_size_mb).items():
            columns[name] = pa.array(values)
    columns["meta/episodes/chunk_index"] = pa.array(np.zeros(num, np.int64))
    columns["meta/episodes/file_index"] = pa.array(np.zeros(num, np.int64))
    per_episode = [plan.episode_stats(e) for e in range(num)]
    for key, stats in per_episode[0].items():
        for stat in stats:
            kind = pa.int64() if stat == "count" else pa.float64()
            # Image stats are [3, 1, 1]: nested lists, one level per dim.
            for _ in range(np.ndim(stats[stat])):
                kind = pa.list_(kind)
            columns[f"stats/{key}/{stat}"] = pa.array([s[key][stat] for s in per_episode], kind)
    _write_parquet(os.path.join(staging, V3_EPISODES_PATH.format(chunk_index=0, file_index=0)),
                   pa.table(columns))
    _write_json(os.path.join(staging, STATS_PATH), plan.dataset_stats())
    info = plan.info("v3.0", robot_type, chunk_size)
    info["data_files_size_in_mb"] = data_file_size_mb
    info["video_files_size_in_mb"] = video_file_size_mb if plan.image_shape is not None else 0
    # Keep LeRobot's key order (sizes right after chunks_size) for readers that diff info files.
    order = ["codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks",
             "chunks_size", "data_files_size_in_mb", "video_files_size_in_mb"]
    info = {**{k: info[k] for k in order}, **{k: v for k, v in info.items() if k not in order}}
    _write_json(os.path.join(staging, INFO_PATH), info)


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
