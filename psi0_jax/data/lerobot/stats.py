"""Normalisation statistics of a dataset's states or actions: `dataset_stats` takes them from
`meta/stats.json` where it has them, pools v2.1's per-episode stats, and streams over the
episodes for whatever is still missing.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from jaxtyping import Float

from psi0_jax.data.layouts import ActionLayout
from psi0_jax.data.lerobot.meta import (
    check_version,
    load_json,
    read_info,
    read_jsonl,
    resolve_layout,
)
from psi0_jax.data.lerobot.read import read_lerobot_dataset
from psi0_jax.data.lerobot.schema import (
    ACTION_KEY,
    STATS_PATH,
    V21_EPISODES_STATS_PATH,
    VECTOR_KEYS,
    LeRobotFormatError,
)
from psi0_jax.data.normalize import NormStats, StreamingStats


def dataset_stats(
    root: str | os.PathLike, feature: str = ACTION_KEY, expected_layout: str | None = None
) -> NormStats:
    """NormStats (mean, std, q01, q99 per dim) of one vector feature, bound to the layout.

    Read from `meta/stats.json` when it has them for every frame of the dataset (its count
    equal to info.json's `total_frames`; otherwise they are stale); else mean and std are
    pooled from v2.1's `meta/episodes_stats.jsonl`, and whatever is still missing (quantiles)
    is computed by streaming over the episodes (`StreamingStats`: exact moments, quantiles to
    within one histogram bin).
    """
    if feature not in VECTOR_KEYS:
        raise ValueError(f"dataset_stats: feature must be one of {VECTOR_KEYS}, got {feature!r}")
    root = os.fspath(root)
    info, info_path = read_info(root)
    version = check_version(info, info_path)
    layout = resolve_layout(info, info_path, expected_layout)

    found: dict[str, np.ndarray] = {}
    source = ""
    stats_path = os.path.join(root, STATS_PATH)
    if os.path.isfile(stats_path):
        stats_file = load_json(stats_path, "stats")
        entry = stats_file.get(feature) if isinstance(stats_file, dict) else None
        # Stats of another set of frames are stale: a v2.1 tool that appends or deletes
        # episodes updates info.json and episodes_stats.jsonl, not our stats.json.
        if isinstance(entry, dict) and not _counts_all_frames(entry, info):
            entry = None
        if isinstance(entry, dict):
            source = stats_path
            for name in ("mean", "std", "q01", "q99"):
                if name in entry:
                    found[name] = _stat_vector(stats_path, f"{feature}.{name}", entry[name],
                                               layout.dim)
    episodes_stats_path = os.path.join(root, V21_EPISODES_STATS_PATH)
    if (version == "v2.1" and not {"mean", "std"} <= found.keys()
            and os.path.isfile(episodes_stats_path)):
        found["mean"], found["std"] = _pool_episode_stats(episodes_stats_path, feature,
                                                          layout.dim)
        source = episodes_stats_path
    if not {"mean", "std", "q01", "q99"} <= found.keys():
        streamed = _stream_stats(root, feature, layout)
        for name, value in (("mean", streamed.mean), ("std", streamed.std),
                            ("q01", streamed.q01), ("q99", streamed.q99)):
            found.setdefault(name, value)
    try:
        return NormStats(found["mean"], found["std"], found["q01"], found["q99"],
                         layout=layout.name)
    except ValueError as err:
        raise LeRobotFormatError(source or root, feature, f"valid statistics ({err})") from err


def _counts_all_frames(entry: dict[str, Any], info: dict[str, Any]) -> bool:
    """Whether a stats.json entry's frame count is the dataset's (info.json's total_frames);
    an entry without a count, or a dataset without a total, is taken as it is."""
    count, total = entry.get("count"), info.get("total_frames")
    if count is None or not isinstance(total, int):
        return True
    try:
        return int(np.asarray(count).reshape(-1)[0]) == total
    except (TypeError, ValueError, IndexError):
        return False


def _stat_vector(path: str, field: str, value: Any, dim: int) -> Float[np.ndarray, " D"]:
    try:
        vector = np.asarray(value, np.float64).reshape(-1)
    except (TypeError, ValueError) as err:
        raise LeRobotFormatError(path, field, f"a list of {dim} numbers") from err
    if vector.shape != (dim,):
        raise LeRobotFormatError(path, field, f"{dim} values, got {vector.size}")
    if not np.isfinite(vector).all():
        raise LeRobotFormatError(path, field, "finite values, got NaN/inf")
    return vector


def _pool_episode_stats(path: str, feature: str, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Dataset mean and std from per-episode (mean, std, count): the exact pooled moments."""
    counts, means, variances = [], [], []
    for number, row in enumerate(read_jsonl(path), 1):
        entry = (row.get("stats") or {}).get(feature)
        if not isinstance(entry, dict):
            raise LeRobotFormatError(path, f"line {number}: stats.{feature}",
                                     "min/max/mean/std/count of the feature")
        count = np.asarray(entry.get("count"), np.float64).reshape(-1)
        if count.size != 1 or not count[0] > 0:
            raise LeRobotFormatError(path, f"line {number}: stats.{feature}.count",
                                     f"a positive frame count, got {entry.get('count')!r}")
        counts.append(count[0])
        means.append(_stat_vector(path, f"line {number}: stats.{feature}.mean",
                                  entry.get("mean"), dim))
        std = _stat_vector(path, f"line {number}: stats.{feature}.std", entry.get("std"), dim)
        variances.append(std**2)
    if not counts:
        raise LeRobotFormatError(path, "stats", "one line per episode, got none")
    n = np.asarray(counts)[:, None]
    mean_e, var_e = np.stack(means), np.stack(variances)
    mean = (n * mean_e).sum(axis=0) / n.sum()
    var = (n * (var_e + (mean_e - mean) ** 2)).sum(axis=0) / n.sum()
    return mean, np.sqrt(np.maximum(var, 0.0))


def _stream_stats(root: str, feature: str, layout: ActionLayout) -> NormStats:
    accumulator = StreamingStats(layout.dim)
    for episode in read_lerobot_dataset(root, expected_layout=layout.name):
        accumulator.update(episode.actions if feature == ACTION_KEY else episode.states)
    return accumulator.finalize(layout)
