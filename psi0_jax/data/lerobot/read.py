"""Reading a LeRobot dataset: `read_lerobot_dataset` checks `meta/info.json` (see `meta`) and
hands over to `_read_v21` or `_read_v3`, which read the episode metadata and the parquet data,
check every column (width, dtype, NaN/inf, frame order, episode and task indices) and return
`JointEpisode`s; `environment_state_names` reads the scene-state dims' names. Reading needs
pyarrow only (no `datasets`, `lerobot` or pandas), and every malformed input raises
`LeRobotFormatError` naming the file, the field and what was expected.
"""

from __future__ import annotations

import glob
import json
import os
from collections.abc import Sequence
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
    resolve_layout,
)
from psi0_jax.data.lerobot.schema import (
    ACTION_KEY,
    ENVIRONMENT_KEY,
    STATE_KEY,
    V3_TASKS_PATH,
    V21_DATA_PATH,
    V21_EPISODES_PATH,
    V21_TASKS_PATH,
    VECTOR_KEYS,
    LeRobotFormatError,
)


def read_lerobot_dataset(
    root: str | os.PathLike, expected_layout: str | None = None
) -> list[JointEpisode]:
    """Every episode of a LeRobot v2.1 or v3.0 dataset, in episode-index order.

    `expected_layout` names the layout the caller trains on: a dataset that records another
    layout, or whose vectors have another width, is refused. Without it the dataset's recorded
    layout is used (or the registered layout its per-dim names match). Episode paths are the
    parquet file, with `#episode_index=<e>` for v3.0's shared files.
    """
    root = os.fspath(root)
    info, info_path = read_info(root)
    version = check_version(info, info_path)
    fps = read_fps(info, info_path)
    layout = resolve_layout(info, info_path, expected_layout)
    scene_dim = environment_width(info, info_path)
    if version == "v2.1":
        return _read_v21(root, info, info_path, layout, fps, scene_dim)
    return _read_v3(root, layout, fps, scene_dim)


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
              fps: float, scene_dim: int) -> list[JointEpisode]:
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
    wanted = (*VECTOR_KEYS, ENVIRONMENT_KEY, "frame_index", "episode_index", "task_index")
    out = []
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
        out.append(JointEpisode(path, states, actions, instruction, layout.name, fps, scene))
    return out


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


def _read_v3(root: str, layout: ActionLayout, fps: float, scene_dim: int) -> list[JointEpisode]:
    tasks = _read_v3_tasks(root)
    episodes_dir = os.path.join(root, "meta", "episodes")
    meta_files = sorted(glob.glob(os.path.join(episodes_dir, "*", "*.parquet")))
    if not meta_files:
        raise LeRobotFormatError(
            episodes_dir, "meta/episodes",
            "episode metadata files chunk-XXX/file-YYY.parquet, found none",
        )
    meta: dict[int, tuple[int, Any, str]] = {}  # episode -> (length, tasks, metadata file)
    for meta_path in meta_files:
        table = _read_parquet(meta_path, ("episode_index", "length", "tasks"))
        episode_index = _int_column(table, meta_path, "episode_index")
        lengths = _int_column(table, meta_path, "length")
        if episode_index is None or lengths is None:
            raise LeRobotFormatError(meta_path, "episode_index" if episode_index is None
                                     else "length", "int64 columns episode_index and length")
        task_lists = (table.column("tasks").to_pylist() if "tasks" in table.column_names
                      else [None] * len(episode_index))
        for e, length, task_list in zip(episode_index, lengths, task_lists, strict=True):
            meta[int(e)] = (int(length), task_list, meta_path)

    data_dir = os.path.join(root, "data")
    data_files = sorted(glob.glob(os.path.join(data_dir, "*", "*.parquet")))
    if not data_files:
        raise LeRobotFormatError(data_dir, "data",
                                 "data files chunk-XXX/file-YYY.parquet, found none")
    wanted = (*VECTOR_KEYS, ENVIRONMENT_KEY, "frame_index", "episode_index", "task_index")
    # episode -> (data file, states, actions, frame_index, task_index, scene rows), unsorted
    found: dict[int, tuple[str, np.ndarray, np.ndarray, Any, Any, Any]] = {}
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
                        None if scene is None else scene[rows])

    out = []
    for e in sorted(meta):
        length, task_list, meta_path = meta[e]
        if e not in found:
            raise LeRobotFormatError(
                data_dir, "episode_index",
                f"rows of episode {e} (listed in {meta_path}) in some data file, found none",
            )
        path, states, actions, frame_index, task_index, scene = found[e]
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
        out.append(JointEpisode(f"{path}#episode_index={e}", states, actions, instruction,
                                layout.name, fps, scene))
    return out
