from __future__ import annotations

import dataclasses
import glob
import json
import os

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from psi0_jax.data import lerobot
from psi0_jax.data.episodes import EpisodeFormatError, JointEpisode
from psi0_jax.data.layouts import EGODEX48, G1_36
from psi0_jax.data.lerobot import (
    LeRobotFormatError,
    column_to_numpy,
    dataset_stats,
    layout_feature_names,
    read_lerobot_dataset,
    write_lerobot_dataset,
)
from psi0_jax.data.lerobot import write as lerobot_write

LENGTHS = (7, 12, 1, 20, 9)
INSTRUCTIONS = ("pick up the red cup", "wave", "pick up the red cup", "öffne die Tür", "wave")
VERSIONS = ("v2.1", "v3.0")


def make_episodes(seed: int = 0, lengths=LENGTHS) -> list[JointEpisode]:
    rng = np.random.default_rng(seed)
    return [
        JointEpisode(
            path=f"demo_{i}",
            states=rng.normal(size=(n, G1_36.dim)).astype(np.float32),
            actions=rng.normal(scale=2.0, size=(n, G1_36.dim)).astype(np.float32),
            instruction=INSTRUCTIONS[i % len(INSTRUCTIONS)],
            layout="g1_36",
            fps=30.0,
        )
        for i, n in enumerate(lengths)
    ]


@pytest.fixture(scope="module")
def episodes():
    return make_episodes()


@pytest.fixture(scope="module")
def written(tmp_path_factory, episodes):
    """One dataset per version; chunk_size 2 and tiny v3 files so chunk and file indices roll."""
    out = {}
    for version in VERSIONS:
        root = tmp_path_factory.mktemp(version) / "dataset"
        write_lerobot_dataset(root, episodes, version, chunk_size=2, data_file_size_mb=0.003)
        out[version] = str(root)
    return out


def copy_dataset(src: str, dst) -> str:
    import shutil

    shutil.copytree(src, dst)
    return str(dst)


def assert_same_episodes(got: list[JointEpisode], want: list[JointEpisode]) -> None:
    assert len(got) == len(want)
    for a, b in zip(got, want, strict=True):
        # Bit-identical, not merely close.
        assert a.states.dtype == np.float32 and a.actions.dtype == np.float32
        assert a.states.tobytes() == b.states.tobytes()
        assert a.actions.tobytes() == b.actions.tobytes()
        assert a.instruction == b.instruction
        assert a.fps == b.fps
        assert a.layout == b.layout


# --------------------------------------------------------------------------------------------
# Round trips and on-disk layout
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("version", VERSIONS)
def test_round_trip_is_exact(written, episodes, version):
    assert_same_episodes(read_lerobot_dataset(written[version], expected_layout="g1_36"), episodes)
    # The dataset records its layout, so naming it is optional.
    assert_same_episodes(read_lerobot_dataset(written[version]), episodes)


@pytest.mark.parametrize("version", VERSIONS)
def test_round_trip_default_sizes_and_fractional_fps(tmp_path, version):
    episodes = [JointEpisode(e.path, e.states, e.actions, e.instruction, e.layout, 29.97)
                for e in make_episodes(seed=3, lengths=(5, 3))]
    root = write_lerobot_dataset(tmp_path / "ds", episodes, version)
    assert_same_episodes(read_lerobot_dataset(root), episodes)
    if version == "v3.0":  # default 100 MB files: both episodes share one file
        assert len(glob.glob(os.path.join(root, "data", "*", "*.parquet"))) == 1


def test_v21_files_follow_the_upstream_layout(written, episodes):
    root = written["v2.1"]
    info = json.load(open(os.path.join(root, "meta/info.json")))
    assert info["codebase_version"] == "v2.1"
    assert info["robot_type"] == "unitree_g1"
    assert info["fps"] == 30
    assert info["total_episodes"] == len(LENGTHS)
    assert info["total_frames"] == sum(LENGTHS)
    assert info["total_tasks"] == len(set(INSTRUCTIONS))
    assert info["chunks_size"] == 2 and info["total_chunks"] == 3
    assert info["data_path"] == "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
    for key in ("observation.state", "action"):
        feature = info["features"][key]
        assert feature["dtype"] == "float32" and feature["shape"] == [36]
        assert feature["names"] == layout_feature_names(G1_36)
        assert len(set(feature["names"])) == 36
    assert info["psi0_jax"] == {"layout": "g1_36"}
    for key in ("frame_index", "episode_index", "index", "task_index"):
        assert info["features"][key] == {"dtype": "int64", "shape": [1], "names": None}

    start = 0
    for e, n in enumerate(LENGTHS):
        path = os.path.join(root, info["data_path"].format(episode_chunk=e // 2, episode_index=e))
        table = pq.read_table(path)
        assert table.schema.field("observation.state").type == pa.list_(pa.float32())
        assert table.schema.field("action").type == pa.list_(pa.float32())
        assert table.schema.field("timestamp").type == pa.float32()
        for key in ("frame_index", "episode_index", "index", "task_index"):
            assert table.schema.field(key).type == pa.int64()
        np.testing.assert_array_equal(table["frame_index"].to_numpy(), np.arange(n))
        np.testing.assert_array_equal(table["index"].to_numpy(), start + np.arange(n))
        np.testing.assert_array_equal(table["timestamp"].to_numpy(),
                                      (np.arange(n) / 30.0).astype(np.float32))
        assert set(table["episode_index"].to_pylist()) == {e}
        start += n

    tasks = [json.loads(line) for line in open(os.path.join(root, "meta/tasks.jsonl"))]
    assert tasks == [{"task_index": i, "task": t} for i, t in
                     enumerate(dict.fromkeys(INSTRUCTIONS))]
    listed = [json.loads(line) for line in open(os.path.join(root, "meta/episodes.jsonl"))]
    assert listed == [{"episode_index": e, "tasks": [INSTRUCTIONS[e]], "length": n}
                      for e, n in enumerate(LENGTHS)]
    stats = [json.loads(line) for line in open(os.path.join(root, "meta/episodes_stats.jsonl"))]
    for e, row in enumerate(stats):
        assert row["episode_index"] == e
        action = row["stats"]["action"]
        want = episodes[e].actions.astype(np.float64)
        np.testing.assert_allclose(action["mean"], want.mean(0), rtol=1e-12)
        np.testing.assert_allclose(action["std"], want.std(0), rtol=1e-12)
        np.testing.assert_array_equal(action["min"], want.min(0))
        np.testing.assert_array_equal(action["max"], want.max(0))
        assert action["count"] == [LENGTHS[e]]
        assert row["stats"]["frame_index"]["max"] == [LENGTHS[e] - 1]


def test_v3_files_follow_the_upstream_layout(written):
    root = written["v3.0"]
    info = json.load(open(os.path.join(root, "meta/info.json")))
    assert info["codebase_version"] == "v3.0"
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["data_files_size_in_mb"] == 0.003 and info["chunks_size"] == 2

    episodes_meta = pq.read_table(os.path.join(root, "meta/episodes/chunk-000/file-000.parquet"))
    for key in ("episode_index", "tasks", "length", "data/chunk_index", "data/file_index",
                "dataset_from_index", "dataset_to_index", "stats/action/mean"):
        assert key in episodes_meta.column_names
    rows = episodes_meta.to_pylist()
    files = set()
    for e, row in enumerate(rows):
        assert row["episode_index"] == e and row["length"] == LENGTHS[e]
        assert row["tasks"] == [INSTRUCTIONS[e]]
        assert row["dataset_to_index"] - row["dataset_from_index"] == LENGTHS[e]
        path = os.path.join(root, info["data_path"].format(
            chunk_index=row["data/chunk_index"], file_index=row["data/file_index"]))
        data = pq.read_table(path)
        mine = np.flatnonzero(data["episode_index"].to_numpy() == e)
        assert mine.size == LENGTHS[e]
        # `index` is the row's position in the dataset, as the from/to indices say.
        np.testing.assert_array_equal(
            data["index"].to_numpy()[mine],
            np.arange(row["dataset_from_index"], row["dataset_to_index"]))
        files.add((row["data/chunk_index"], row["data/file_index"]))
    assert len(files) > 2 and max(c for c, _ in files) >= 1  # several files, several chunks

    tasks = pq.read_table(os.path.join(root, "meta/tasks.parquet"))
    assert tasks["task"].to_pylist() == list(dict.fromkeys(INSTRUCTIONS))
    assert tasks["task_index"].to_pylist() == list(range(len(set(INSTRUCTIONS))))
    pandas_meta = json.loads(tasks.schema.metadata[b"pandas"])
    assert pandas_meta["index_columns"] == ["task"]  # pandas sees the text as the index
    stats = json.load(open(os.path.join(root, "meta/stats.json")))
    assert set(stats["action"]) >= {"min", "max", "mean", "std", "count", "q01", "q99"}


# --------------------------------------------------------------------------------------------
# Upstream files written by hand (not by our writer)
# --------------------------------------------------------------------------------------------


def _fixed_list(values: np.ndarray) -> pa.FixedSizeListArray:
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1])


def upstream_info(version: str, episodes, tasks) -> dict:
    motor_names = [f"joint_{i}" for i in range(36)]
    features = {
        "observation.state": {"dtype": "float32", "shape": [36], "names": {"motors": motor_names}},
        "action": {"dtype": "float32", "shape": [36], "names": {"motors": motor_names}},
        "next.done": {"dtype": "bool", "shape": [1], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        **{k: {"dtype": "int64", "shape": [1], "names": None}
           for k in ("frame_index", "episode_index", "index", "task_index")},
    }
    return {
        "codebase_version": version, "robot_type": "unitree_g1", "total_episodes": len(episodes),
        "total_frames": sum(e.num_frames for e in episodes), "total_tasks": len(tasks),
        "total_videos": 0, "total_chunks": 1, "chunks_size": 1000, "fps": 30,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": None, "features": features,
    }


def write_upstream_v21(root, episodes, tasks_by_episode) -> str:
    """A v2.1 dataset as LeRobot's own writer lays it out: fixed-size list columns, a motors
    dict for names, no layout key, no meta/stats.json, an extra column we ignore."""
    os.makedirs(os.path.join(root, "meta"))
    tasks = list(dict.fromkeys(tasks_by_episode))
    info = upstream_info("v2.1", episodes, tasks)
    with open(os.path.join(root, "meta/info.json"), "w") as f:
        json.dump(info, f, indent=4)
    with open(os.path.join(root, "meta/tasks.jsonl"), "w") as f:
        for i, task in enumerate(tasks):
            f.write(json.dumps({"task_index": i, "task": task}) + "\n")
    start = 0
    with open(os.path.join(root, "meta/episodes.jsonl"), "w") as f_ep, \
            open(os.path.join(root, "meta/episodes_stats.jsonl"), "w") as f_st:
        for e, (episode, task) in enumerate(zip(episodes, tasks_by_episode, strict=True)):
            n = episode.num_frames
            frames = np.arange(n)
            table = pa.table({
                "observation.state": _fixed_list(episode.states),
                "action": _fixed_list(episode.actions),
                "next.done": pa.array(frames == n - 1),
                "timestamp": pa.array((frames / 30).astype(np.float32)),
                "frame_index": pa.array(frames.astype(np.int64)),
                "episode_index": pa.array(np.full(n, e, np.int64)),
                "index": pa.array((start + frames).astype(np.int64)),
                "task_index": pa.array(np.full(n, tasks.index(task), np.int64)),
            })
            os.makedirs(os.path.join(root, "data/chunk-000"), exist_ok=True)
            pq.write_table(table, os.path.join(root, f"data/chunk-000/episode_{e:06d}.parquet"))
            f_ep.write(json.dumps({"episode_index": e, "tasks": [task], "length": n}) + "\n")
            stats = {key: {"min": v.min(0).tolist(), "max": v.max(0).tolist(),
                           "mean": v.mean(0).tolist(), "std": v.std(0).tolist(), "count": [n]}
                     for key, v in (("observation.state", episode.states.astype(np.float64)),
                                    ("action", episode.actions.astype(np.float64)))}
            f_st.write(json.dumps({"episode_index": e, "stats": stats}) + "\n")
            start += n
    return str(root)


def test_reads_handwritten_upstream_v21(tmp_path, episodes):
    root = write_upstream_v21(tmp_path / "up", episodes, INSTRUCTIONS)
    assert_same_episodes(read_lerobot_dataset(root, expected_layout="g1_36"), episodes)
    # Upstream files record no layout: reading one without naming it is refused, not guessed.
    with pytest.raises(LeRobotFormatError, match="expected_layout") as err:
        read_lerobot_dataset(root)
    assert "info.json" in str(err.value)
    with pytest.raises(LeRobotFormatError, match=r"\[48\] for layout 'egodex48'"):
        read_lerobot_dataset(root, expected_layout="egodex48")


def test_reads_handwritten_upstream_v3_with_unnamed_task_index(tmp_path, episodes):
    """v3 as pandas writes it for an unnamed index (`__index_level_0__`), rows shuffled."""
    root = tmp_path / "up3"
    os.makedirs(root / "meta/episodes/chunk-000")
    os.makedirs(root / "data/chunk-000")
    chosen = episodes[:3]
    states = np.concatenate([e.states for e in chosen])
    actions = np.concatenate([e.actions for e in chosen])
    episode_index = np.concatenate([np.full(e.num_frames, i) for i, e in enumerate(chosen)])
    frame_index = np.concatenate([np.arange(e.num_frames) for e in chosen])
    order = np.random.default_rng(1).permutation(len(states))
    pq.write_table(pa.table({
        "observation.state": _fixed_list(states[order]),
        "action": _fixed_list(actions[order]),
        "frame_index": pa.array(frame_index[order].astype(np.int64)),
        "episode_index": pa.array(episode_index[order].astype(np.int64)),
        "task_index": pa.array(np.array([[1, 0, 1][i] for i in episode_index[order]], np.int64)),
    }), root / "data/chunk-000/file-000.parquet")
    pq.write_table(pa.table({"task_index": [0, 1], "__index_level_0__": ["wave", "pick"]}),
                   root / "meta/tasks.parquet")
    pq.write_table(pa.table({"episode_index": [0, 1, 2],
                             "length": [e.num_frames for e in chosen]}),
                   root / "meta/episodes/chunk-000/file-000.parquet")
    info = upstream_info("v3.0", chosen, ["wave", "pick"])
    info["data_path"] = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    json.dump(info, open(root / "meta/info.json", "w"))
    got = read_lerobot_dataset(root, expected_layout="g1_36")
    assert [e.instruction for e in got] == ["pick", "wave", "pick"]
    for a, b in zip(got, chosen, strict=True):
        assert a.actions.tobytes() == b.actions.tobytes()
        assert a.states.tobytes() == b.states.tobytes()


# --------------------------------------------------------------------------------------------
# Errors name the file, the field and what was expected
# --------------------------------------------------------------------------------------------


def edit_info(root: str, **changes) -> str:
    path = os.path.join(root, "meta/info.json")
    info = json.load(open(path))
    info.update(changes)
    json.dump(info, open(path, "w"))
    return path


def first_data_file(root: str) -> str:
    return sorted(glob.glob(os.path.join(root, "data", "*", "*.parquet")))[0]


def rewrite_parquet(path: str, edit) -> None:
    table = pq.read_table(path)
    pq.write_table(edit(table), path)


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("bad", ["v1.6", "v2.0", "v4.0", None])
def test_unsupported_version(written, tmp_path, version, bad):
    root = copy_dataset(written[version], tmp_path / "ds")
    info_path = edit_info(root, codebase_version=bad)
    with pytest.raises(LeRobotFormatError, match="codebase_version") as err:
        read_lerobot_dataset(root)
    assert err.value.path == info_path and repr(bad) in str(err.value)
    assert "v2.1" in str(err.value) and "v3.0" in str(err.value)


def test_missing_info(tmp_path, written):
    root = copy_dataset(written["v3.0"], tmp_path / "ds")
    os.remove(os.path.join(root, "meta/info.json"))
    with pytest.raises(LeRobotFormatError, match="meta/info.json") as err:
        read_lerobot_dataset(root)
    assert err.value.path.endswith(os.path.join("meta", "info.json"))
    with pytest.raises(LeRobotFormatError, match="meta/info.json"):
        dataset_stats(root)


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("column", ["action", "observation.state"])
def test_missing_vector_column(written, tmp_path, version, column):
    root = copy_dataset(written[version], tmp_path / "ds")
    path = first_data_file(root)
    rewrite_parquet(path, lambda t: t.drop_columns([column]))
    with pytest.raises(LeRobotFormatError, match="width 36; the file has no such column") as err:
        read_lerobot_dataset(root)
    assert err.value.path == path and err.value.field == column


@pytest.mark.parametrize("version", VERSIONS)
def test_wrong_width_in_parquet(written, tmp_path, version):
    root = copy_dataset(written[version], tmp_path / "ds")
    path = first_data_file(root)

    def narrow(table):
        values = column_to_numpy(table["action"])[:, :35]
        return table.set_column(table.column_names.index("action"), "action",
                                lerobot_write._list_array(values))

    rewrite_parquet(path, narrow)
    with pytest.raises(LeRobotFormatError, match="width 36 in every row, got 35") as err:
        read_lerobot_dataset(root)
    assert err.value.path == path and err.value.field == "action"


def test_ragged_rows_in_parquet(written, tmp_path):
    root = copy_dataset(written["v2.1"], tmp_path / "ds")
    path = first_data_file(root)

    def ragged(table):
        rows = table["action"].to_pylist()
        rows[3] = rows[3][:-1]
        return table.set_column(table.column_names.index("action"), "action",
                                pa.array(rows, pa.list_(pa.float32())))

    rewrite_parquet(path, ragged)
    with pytest.raises(LeRobotFormatError, match="row 3 has 35 values") as err:
        read_lerobot_dataset(root)
    assert err.value.path == path and err.value.field == "action"


@pytest.mark.parametrize("version", VERSIONS)
def test_layout_mismatch(written, tmp_path, version):
    root = written[version]
    with pytest.raises(LeRobotFormatError, match="layout 'egodex48', got 'g1_36'") as err:
        read_lerobot_dataset(root, expected_layout="egodex48")
    assert err.value.path.endswith("info.json") and err.value.field == "psi0_jax.layout"
    with pytest.raises(LeRobotFormatError, match="layout 'egodex48'"):
        dataset_stats(root, expected_layout="egodex48")

    # A dataset whose info claims another layout than its names and width describe.
    copy = copy_dataset(root, tmp_path / "ds")
    info_path = os.path.join(copy, "meta/info.json")
    info = json.load(open(info_path))
    info["psi0_jax"]["layout"] = "egodex48"
    json.dump(info, open(info_path, "w"))
    with pytest.raises(LeRobotFormatError, match=r"\[48\] for layout 'egodex48', got \[36\]"):
        read_lerobot_dataset(copy)  # the recorded layout disagrees with the width
    for bad in ("g1_99", 36):
        info["psi0_jax"]["layout"] = bad
        json.dump(info, open(info_path, "w"))
        with pytest.raises(LeRobotFormatError, match="registered layout") as err:
            read_lerobot_dataset(copy)
        assert err.value.field == "psi0_jax.layout"
    info["psi0_jax"] = "g1_36"
    json.dump(info, open(info_path, "w"))
    with pytest.raises(LeRobotFormatError, match="an object of psi0_jax metadata") as err:
        read_lerobot_dataset(copy)
    assert err.value.field == "psi0_jax"


@pytest.mark.parametrize("version", VERSIONS)
def test_layout_lives_outside_the_feature_descriptions(written, tmp_path, version):
    # LeRobot's tools read a feature description as dtype, shape and names only.
    root = written[version]
    info = json.load(open(os.path.join(root, "meta/info.json")))
    for key, feature in info["features"].items():
        assert set(feature) <= {"dtype", "shape", "names"}, key
    assert info["psi0_jax"]["layout"] == "g1_36"
    assert read_lerobot_dataset(root)[0].layout == "g1_36"

    # Without our key the layout still follows from the per-dim names, or from the caller.
    copy = copy_dataset(root, tmp_path / "ds")
    del info["psi0_jax"]
    json.dump(info, open(os.path.join(copy, "meta/info.json"), "w"))
    assert read_lerobot_dataset(copy)[0].layout == "g1_36"
    for key in ("observation.state", "action"):
        info["features"][key]["names"] = None
    json.dump(info, open(os.path.join(copy, "meta/info.json"), "w"))
    with pytest.raises(LeRobotFormatError, match="one recorded action layout, got none"):
        read_lerobot_dataset(copy)
    assert read_lerobot_dataset(copy, expected_layout="g1_36")[0].layout == "g1_36"


def test_layout_names_mismatch(written, tmp_path):
    root = copy_dataset(written["v2.1"], tmp_path / "ds")
    info = json.load(open(os.path.join(root, "meta/info.json")))
    names = info["features"]["action"]["names"]
    names[3], names[20] = names[20], names[3]  # recorded as g1_36 but dims swapped
    json.dump(info, open(os.path.join(root, "meta/info.json"), "w"))
    with pytest.raises(LeRobotFormatError, match="features.action.names.*dim 3") as err:
        read_lerobot_dataset(root)
    assert err.value.path.endswith("info.json")


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("column", ["action", "observation.state"])
def test_nan_values(written, tmp_path, version, column):
    root = copy_dataset(written[version], tmp_path / "ds")
    path = first_data_file(root)

    def poison(table):
        values = column_to_numpy(table[column]).copy()
        values[4, 17] = np.nan
        return table.set_column(table.column_names.index(column), column,
                                lerobot_write._list_array(values))

    rewrite_parquet(path, poison)
    with pytest.raises(LeRobotFormatError, match="NaN/inf.*frame 4, dim 17") as err:
        read_lerobot_dataset(root)
    assert err.value.path == path and err.value.field == column


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("damage", ["truncate", "garbage", "empty"])
def test_truncated_or_corrupt_parquet(written, tmp_path, version, damage):
    root = copy_dataset(written[version], tmp_path / "ds")
    path = first_data_file(root)
    data = open(path, "rb").read()
    with open(path, "wb") as f:
        if damage == "truncate":
            f.write(data[: len(data) // 2])
        elif damage == "garbage":
            f.write(data[:4] + bytes(len(data) - 8) + data[-4:])  # magic bytes kept, body zeroed
    with pytest.raises(LeRobotFormatError, match="truncated or corrupt") as err:
        read_lerobot_dataset(root)
    assert err.value.path == path and err.value.field == "<parquet>"
    assert isinstance(err.value.__cause__, (pa.ArrowException, OSError))


def test_missing_data_file_and_length_mismatch(written, tmp_path):
    root = copy_dataset(written["v2.1"], tmp_path / "ds")
    path = os.path.join(root, "data/chunk-001/episode_000003.parquet")
    os.remove(path)
    with pytest.raises(LeRobotFormatError, match="missing") as err:
        read_lerobot_dataset(root)
    assert err.value.path == path

    root = copy_dataset(written["v3.0"], tmp_path / "ds3")
    meta_path = os.path.join(root, "meta/episodes/chunk-000/file-000.parquet")
    rewrite_parquet(meta_path, lambda t: t.set_column(
        t.column_names.index("length"), "length", pa.array(np.array(LENGTHS) + 1)))
    with pytest.raises(LeRobotFormatError, match="8 rows for episode 0") as err:
        read_lerobot_dataset(root)
    assert err.value.field == "action" and meta_path in str(err.value)


def test_frame_index_gaps_are_refused(written, tmp_path):
    root = copy_dataset(written["v2.1"], tmp_path / "ds")
    path = first_data_file(root)
    rewrite_parquet(path, lambda t: t.set_column(
        t.column_names.index("frame_index"), "frame_index",
        pa.array(np.array([0, 1, 2, 3, 5, 6, 7], np.int64))))
    with pytest.raises(LeRobotFormatError, match="frames 0..6 once each") as err:
        read_lerobot_dataset(root)
    assert err.value.path == path and err.value.field == "frame_index"


# --------------------------------------------------------------------------------------------
# Statistics
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("feature", ["action", "observation.state"])
def test_stats_match_numpy(written, episodes, version, feature):
    stats = dataset_stats(written[version], feature=feature)
    values = np.concatenate([e.actions if feature == "action" else e.states for e in episodes])
    values = values.astype(np.float64)
    assert stats.layout == "g1_36" and stats.dim == 36
    np.testing.assert_allclose(stats.mean, values.mean(0), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(stats.std, values.std(0), rtol=1e-6)
    np.testing.assert_allclose(stats.q01, np.quantile(values, 0.01, axis=0), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(stats.q99, np.quantile(values, 0.99, axis=0), rtol=1e-6, atol=1e-7)


def test_stats_without_stats_file(tmp_path):
    """Upstream v2.1 (episodes_stats only) and a v3 without stats.json: moments stay exact
    (pooled or streamed), quantiles come from the streaming histogram, which inverts the
    empirical CDF (numpy's "inverted_cdf"; the default "linear" differs by up to one order
    statistic in the sparse tails)."""
    episodes = make_episodes(seed=5, lengths=(400, 300, 500))
    values = np.concatenate([e.actions for e in episodes]).astype(np.float64)
    span = values.max(0) - values.min(0)
    upstream = write_upstream_v21(tmp_path / "up", episodes, INSTRUCTIONS[:3])
    v3 = write_lerobot_dataset(tmp_path / "v3", episodes, "v3.0")
    os.remove(os.path.join(v3, "meta/stats.json"))
    for root in (upstream, v3):
        stats = dataset_stats(root, expected_layout="g1_36")
        np.testing.assert_allclose(stats.mean, values.mean(0), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(stats.std, values.std(0), rtol=1e-6)
        for got, q in ((stats.q01, 0.01), (stats.q99, 0.99)):
            want = np.quantile(values, q, axis=0, method="inverted_cdf")
            assert (np.abs(got - want) <= 0.01 * span).all()


@pytest.mark.parametrize("version", VERSIONS)
def test_stats_file_of_other_frames_is_not_used(tmp_path, version):
    """A tool that appends an episode to a v2.1 dataset updates info.json and
    episodes_stats.jsonl but not our stats.json: stats whose count is not the dataset's frame
    count are stale, and the statistics come from the frames instead."""
    episodes = make_episodes(seed=6, lengths=(200, 300, 250))
    values = np.concatenate([e.actions for e in episodes]).astype(np.float64)
    full = write_lerobot_dataset(tmp_path / "full", episodes, version)
    before = write_lerobot_dataset(tmp_path / "before", episodes[:2], version)
    stale = json.load(open(os.path.join(before, "meta/stats.json")))
    json.dump(stale, open(os.path.join(full, "meta/stats.json"), "w"))
    assert not np.allclose(stale["action"]["mean"], values.mean(0), atol=1e-4)
    stats = dataset_stats(full, expected_layout="g1_36")
    np.testing.assert_allclose(stats.mean, values.mean(0), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(stats.std, values.std(0), rtol=1e-6)
    span = values.max(0) - values.min(0)
    want = np.quantile(values, 0.99, axis=0, method="inverted_cdf")
    assert (np.abs(stats.q99 - want) <= 0.01 * span).all()


def test_bad_stats_file_names_it(written, tmp_path):
    root = copy_dataset(written["v3.0"], tmp_path / "ds")
    path = os.path.join(root, "meta/stats.json")
    stats = json.load(open(path))
    stats["action"]["mean"] = stats["action"]["mean"][:30]
    json.dump(stats, open(path, "w"))
    with pytest.raises(LeRobotFormatError, match="36 values, got 30") as err:
        dataset_stats(root)
    assert err.value.path == path and err.value.field == "action.mean"


# --------------------------------------------------------------------------------------------
# Atomic writes
# --------------------------------------------------------------------------------------------


def test_refuses_to_overwrite_without_flag(written, episodes):
    with pytest.raises(FileExistsError, match="overwrite=True"):
        write_lerobot_dataset(written["v2.1"], episodes)


@pytest.mark.parametrize("version", VERSIONS)
def test_interrupted_overwrite_keeps_the_old_dataset(tmp_path, monkeypatch, episodes, version):
    root = write_lerobot_dataset(tmp_path / "ds", episodes, version)
    calls = []
    real = lerobot_write._write_parquet

    def fail_on_third(path, table):
        calls.append(path)
        if len(calls) == 3:
            raise KeyboardInterrupt("killed mid-write")
        real(path, table)

    monkeypatch.setattr(lerobot_write, "_write_parquet", fail_on_third)
    new = make_episodes(seed=9, lengths=(4, 4, 4, 4))
    with pytest.raises(KeyboardInterrupt):
        write_lerobot_dataset(root, new, version, data_file_size_mb=0.001, overwrite=True)
    assert_same_episodes(read_lerobot_dataset(root), episodes)
    assert os.listdir(tmp_path) == ["ds"]  # no staging folder or temporary file left behind

    monkeypatch.setattr(lerobot_write, "_write_parquet", real)
    write_lerobot_dataset(root, new[:2], version, overwrite=True)
    assert_same_episodes(read_lerobot_dataset(root), new[:2])  # no stale episodes remain
    assert os.listdir(tmp_path) == ["ds"]


def test_writer_rejects_mixed_episodes(tmp_path, episodes):
    other_rate = JointEpisode("x", episodes[0].states, episodes[0].actions, "t", "g1_36", 50)
    with pytest.raises(ValueError, match="one layout and one rate"):
        write_lerobot_dataset(tmp_path / "a", [episodes[0], other_rate])
    with pytest.raises(ValueError, match="cannot be written"):
        write_lerobot_dataset(tmp_path / "b", episodes, version="v2.0")
    with pytest.raises(ValueError, match="at least one episode"):
        write_lerobot_dataset(tmp_path / "c", [])
    assert not os.path.exists(tmp_path / "a")


# --------------------------------------------------------------------------------------------
# JointEpisode validation
# --------------------------------------------------------------------------------------------


def test_joint_episode_validates():
    good = np.zeros((5, 36), np.float64)
    episode = JointEpisode("p", good, good + 1, "go", "g1_36", 30)
    assert episode.states.dtype == np.float32 and episode.num_frames == 5 and episode.dim == 36
    assert not episode.states.flags.writeable and good.flags.writeable  # caller's copy untouched
    nan = good.copy()
    nan[2, 7] = np.nan
    cases = [
        (dict(states=good[:, :35], actions=good[:, :35]), "states", "width 36"),
        (dict(actions=good[:4]), "actions", "one row per state frame"),
        (dict(states=good[0], actions=good[0]), "states", "2-D"),
        (dict(actions=nan), "actions", "frame 2, dim 7"),
        (dict(actions=np.full((5, 36), 1e39)), "actions", "NaN/inf"),  # overflows float32
        (dict(states=good[:0], actions=good[:0]), "states", "at least one frame"),
        (dict(layout="g1_99"), "layout", "registered"),
        (dict(states=np.zeros((5, 48)), actions=np.zeros((5, 48))), "states", "width 36"),
        (dict(fps=0), "fps", "> 0"),
        (dict(fps=float("nan")), "fps", "> 0"),
        (dict(instruction=None), "instruction", "a str"),
        (dict(states=np.full((5, 36), "a")), "states", "real-valued"),
    ]
    for change, field, message in cases:
        kwargs = dict(path="demo.parquet", states=good, actions=good, instruction="go",
                      layout="g1_36", fps=30)
        kwargs.update(change)
        with pytest.raises(EpisodeFormatError, match=message) as err:
            JointEpisode(**kwargs)
        assert err.value.field == field and err.value.path == "demo.parquet", change
    JointEpisode("p", np.zeros((2, 48)), np.zeros((2, 48)), "", EGODEX48.name, 30)


# --------------------------------------------------------------------------------------------
# Column objects (datasets >= 4 returns lazy Column objects from ds["action"])
# --------------------------------------------------------------------------------------------


class FakeColumn:
    """Mimics `datasets.Column`: len, int and slice indexing, iteration; no `__array__`,
    `ndim` or `shape`, and each access returns Python rows, not one array."""

    def __init__(self, rows, slice_returns_list: bool = True, rows_as_numpy: bool = False):
        self._rows = [np.asarray(r) if rows_as_numpy else list(r) if np.ndim(r) else r
                      for r in rows]
        self._slice_returns_list = slice_returns_list
        self.accesses = 0

    def __len__(self):
        return len(self._rows)

    def __getitem__(self, key):
        self.accesses += 1
        if isinstance(key, int):
            return self._rows[key]
        if isinstance(key, slice):
            if not self._slice_returns_list:
                raise TypeError("slicing not supported by this column")
            return self._rows[key]
        raise TypeError(f"column indices must be int or slice, not {type(key).__name__}")

    def __iter__(self):
        return iter(self._rows)


def test_fake_column_mimics_the_breaking_api():
    column = FakeColumn(np.ones((3, 2)))
    assert not hasattr(column, "__array__") and not hasattr(column, "ndim")
    with pytest.raises(TypeError):
        column[:, 0]  # the numpy-style indexing code relied on before the change


@pytest.mark.parametrize("variant", [
    dict(), dict(slice_returns_list=False), dict(rows_as_numpy=True),
    dict(slice_returns_list=False, rows_as_numpy=True),
])
def test_column_to_numpy_accepts_lazy_columns(variant):
    values = np.random.default_rng(0).normal(size=(6, 36)).astype(np.float32)
    column = FakeColumn(values, **variant)
    got = column_to_numpy(column)
    assert got.shape == (6, 36) and got.dtype == np.float32
    assert got.tobytes() == values.tobytes()
    if variant.get("slice_returns_list", True):
        assert column.accesses == 1  # one slice, not one call per row
    scalars = column_to_numpy(FakeColumn(np.arange(4)), np.int64)
    np.testing.assert_array_equal(scalars, np.arange(4))


def test_column_to_numpy_accepts_plain_and_arrow_columns():
    values = np.random.default_rng(1).normal(size=(7, 3)).astype(np.float32)
    list_array = lerobot_write._list_array(values)
    sources = {
        "list of lists": values.tolist(),
        "numpy": values,
        "numpy object rows": np.array(list(values) + [None], dtype=object)[:-1],
        "ListArray": list_array,
        "FixedSizeListArray": _fixed_list(values),
        "LargeListArray": pa.array(values.tolist(), pa.large_list(pa.float32())),
        "ChunkedArray": pa.chunked_array([list_array.slice(0, 3), list_array.slice(3)]),
        "generator": (row for row in values.tolist()),
    }
    for name, source in sources.items():
        got = column_to_numpy(source)
        assert got.shape == (7, 3), name
        np.testing.assert_array_equal(got, values, err_msg=name)
    # A sliced arrow array keeps its offset: only the sliced rows come back.
    np.testing.assert_array_equal(column_to_numpy(list_array.slice(2, 3)), values[2:5])
    assert column_to_numpy([]).shape == (0,)


@pytest.mark.parametrize("source", [
    FakeColumn([[1.0, 2.0], [3.0]]),
    [[1.0, 2.0], [3.0]],
    pa.array([[1.0, 2.0], [3.0]]),
])
def test_column_to_numpy_refuses_ragged_rows(source):
    with pytest.raises(ValueError, match="row 1"):
        column_to_numpy(source)


def test_column_to_numpy_refuses_null_rows():
    with pytest.raises(ValueError, match="row 1 is null"):
        column_to_numpy(pa.array([[1.0], None, [2.0]]))
    with pytest.raises(ValueError, match="row 1 is null"):
        column_to_numpy(FakeColumn([[1.0], None]))


def test_column_to_numpy_with_real_datasets():
    import datasets  # a dev dependency: the library whose Column objects changed the API

    values = np.random.default_rng(2).normal(size=(5, 36)).astype(np.float32)
    ds = datasets.Dataset.from_dict({"action": values.tolist()})
    np.testing.assert_array_equal(column_to_numpy(ds["action"]), values)
    np.testing.assert_array_equal(column_to_numpy(ds.with_format("numpy")["action"]), values)


# --------------------------------------------------------------------------------------------
# Scene state (observation.environment_state)
# --------------------------------------------------------------------------------------------

SCENE_NAMES = ("target_x", "target_y", "target_z", "box_x", "box_y", "box_z")


def with_scene(episodes: list[JointEpisode], seed: int = 1) -> list[JointEpisode]:
    rng = np.random.default_rng(seed)
    return [dataclasses.replace(e, environment_state=rng.normal(size=(e.num_frames, 6)))
            for e in episodes]


@pytest.mark.parametrize("version", VERSIONS)
def test_environment_state_round_trip_is_exact(tmp_path, episodes, version):
    scened = with_scene(episodes)
    root = write_lerobot_dataset(tmp_path / "d", scened, version, chunk_size=2,
                                 data_file_size_mb=0.003, environment_state_names=SCENE_NAMES)
    got = read_lerobot_dataset(root)
    assert_same_episodes(got, scened)
    for a, b in zip(got, scened, strict=True):
        assert a.environment_state.dtype == np.float32
        assert a.environment_state.tobytes() == b.environment_state.tobytes()
    assert lerobot.environment_state_names(root) == list(SCENE_NAMES)
    info = json.load(open(os.path.join(root, lerobot.INFO_PATH)))
    assert info["features"][lerobot.ENVIRONMENT_KEY]["shape"] == [6]


def test_environment_state_absent_reads_as_none(written):
    assert all(e.environment_state is None for e in read_lerobot_dataset(written["v3.0"]))
    assert lerobot.environment_state_names(written["v3.0"]) is None


def test_environment_state_for_some_episodes_only_is_refused(tmp_path, episodes):
    mixed = with_scene(episodes[:2]) + list(episodes[2:])
    with pytest.raises(ValueError, match="environment_state"):
        write_lerobot_dataset(tmp_path / "d", mixed)
    with pytest.raises(ValueError, match="6 names"):
        write_lerobot_dataset(tmp_path / "d", with_scene(episodes),
                              environment_state_names=("x", "y"))
    assert not (tmp_path / "d").exists()


def test_environment_state_rows_must_match_frames():
    with pytest.raises(EpisodeFormatError, match="environment_state"):
        JointEpisode("e", np.zeros((4, 36)), np.zeros((4, 36)), "wave", "g1_36", 30.0,
                     environment_state=np.zeros((3, 6)))


@pytest.mark.parametrize("version", VERSIONS)
def test_nan_environment_state_names_file_and_column(tmp_path, episodes, version):
    root = write_lerobot_dataset(tmp_path / "d", with_scene(episodes), version)

    def poison(table):
        rows = column_to_numpy(table.column(lerobot.ENVIRONMENT_KEY)).copy()
        rows[0, 2] = np.nan
        return table.set_column(table.column_names.index(lerobot.ENVIRONMENT_KEY),
                                lerobot.ENVIRONMENT_KEY, lerobot_write._list_array(rows))

    rewrite_parquet(first_data_file(root), poison)
    with pytest.raises(LeRobotFormatError, match="observation.environment_state.*NaN"):
        read_lerobot_dataset(root)
