"""Our LeRobot datasets against the `lerobot` package itself (slow, optional: `make lerobot-check`).

LeRobot needs torch, so it lives in a virtualenv of its own (`.venv-lerobot`, built by the
Makefile target with the CPU torch wheel). This file runs in the project's venv: it writes our
datasets with `write_lerobot_dataset`, runs `lerobot_package_probe.py` on each with that venv's
python, and checks what LeRobot read back: its `LeRobotDataset` loads ours from a local root
(counts, feature descriptions, vectors, decoded frames, timestamps, statistics), its episode
editing (`dataset_tools.delete_episodes`) and its merging of ours with a dataset LeRobot recorded
itself (`merge_datasets`) work, and the merged statistics equal those of the merged frames.
LeRobot 0.4 reads only v3.0: our v2.1 is refused with a pointer to its converter, which then
converts it, so v2.1 is checked through that path.

Skipped where the LeRobot venv is missing (`LEROBOT_PYTHON` names another interpreter), unless
`LEROBOT_CHECK=1`, which `make lerobot-check` sets so that the target never passes by skipping.
"""

from __future__ import annotations

import json
import os
import subprocess

import numpy as np
import pytest

from psi0_jax.data.episodes import JointEpisode
from psi0_jax.data.layouts import G1_36
from psi0_jax.data.lerobot import (
    ACTION_KEY,
    HEAD_IMAGE_KEY,
    INDEX_KEYS,
    STATE_KEY,
    write_lerobot_dataset,
)
from tests.data.test_lerobot_video import FPS, smooth_frames

pytestmark = pytest.mark.slow

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
PROBE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "lerobot_package_probe.py")
LEROBOT_VENV = os.path.join(REPO, ".venv-lerobot")
VERSIONS = ("v2.1", "v3.0")
# No one-frame episode: LeRobot joins episode files by copying their packets (the v2.1
# converter, merging), and a one-frame H.264 file has no B-frame delay while the next one has,
# so their timestamps would collide in the joined file; LeRobot's own H.264 recordings share
# this, and recorded demonstrations are never a single frame.
LENGTHS = (7, 12, 3, 20)
TASKS = ("touch the target", "reach for the cup")
# Lossy H.264: a decoded frame must be nearer to the frame written at its index than to any
# other, and within this many levels (mean abs error) of it; LeRobot re-encodes the video when it
# deletes episodes (at its own, coarser quality), hence the looser bound there.
MAX_MEAN_ABS_ERROR = 3.0
MAX_REENCODED_MEAN_ABS_ERROR = 6.0
FEATURE_KEYS = {"dtype", "shape", "names", "info"}  # what LeRobot's feature descriptions hold
# LeRobot's v2.1 converter adds the rate to each non-video feature; that is its key, not ours.
CONVERTER_FEATURE_KEYS = FEATURE_KEYS | {"fps"}
BASIC_STATS = ("min", "max", "mean", "std")
RECORDED_FIRST_LEVEL = 90  # lerobot_package_probe.py's recorded frames: level 90 + 7 k


def _lerobot_python() -> str | None:
    python = os.environ.get("LEROBOT_PYTHON") or os.path.join(LEROBOT_VENV, "bin", "python")
    if not os.path.isfile(python):
        return None
    found = subprocess.run([python, "-c", "import lerobot"], capture_output=True)
    return python if found.returncode == 0 else None


def _probe_env(python: str) -> dict[str, str]:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONPATH": ""}
    # torchcodec finds FFmpeg by its usual library names; the venv links them to PyAV's copy.
    libs = os.path.join(os.path.dirname(os.path.dirname(python)), "ffmpeg-libs")
    if os.path.isdir(libs):
        env["LD_LIBRARY_PATH"] = os.pathsep.join(
            p for p in (libs, os.environ.get("LD_LIBRARY_PATH", "")) if p)
    return env


@pytest.fixture(scope="module")
def lerobot_python() -> str:
    python = _lerobot_python()
    if python is None:
        message = (f"no python with the lerobot package (looked for LEROBOT_PYTHON or "
                   f"{LEROBOT_VENV}); `make lerobot-check` builds it")
        if os.environ.get("LEROBOT_CHECK") == "1":
            pytest.fail(message)
        pytest.skip(message)
    return python


@pytest.fixture(scope="module")
def episodes() -> list[JointEpisode]:
    rng = np.random.default_rng(3)
    return [JointEpisode(path=f"demo_{i}", states=rng.normal(size=(n, G1_36.dim)),
                         actions=rng.normal(size=(n, G1_36.dim)), instruction=TASKS[i % 2],
                         layout="g1_36", fps=FPS, images=smooth_frames(n, i))
            for i, n in enumerate(LENGTHS)]


@pytest.fixture(scope="module")
def probe(tmp_path_factory, lerobot_python, episodes):
    """Our dataset of a version, and what LeRobot made of it (report, arrays, our info.json);
    each version written and probed once per module."""
    done: dict[str, tuple] = {}

    def run(version: str) -> tuple:
        if version not in done:
            done[version] = _run_probe(version, tmp_path_factory, lerobot_python, episodes)
        return done[version]
    return run


def _run_probe(version, tmp_path_factory, lerobot_python, episodes) -> tuple:
    base = tmp_path_factory.mktemp(f"lerobot-{version}")
    root = str(base / "ours")
    write_lerobot_dataset(root, episodes, version, chunk_size=2)
    work = base / "work"
    run = subprocess.run([lerobot_python, PROBE, root, str(work)], capture_output=True,
                         text=True, env=_probe_env(lerobot_python), timeout=600)
    if run.returncode != 0 or not (work / "report.json").is_file():
        pytest.fail(f"the LeRobot probe failed ({run.returncode}):\n{run.stdout[-3000:]}\n"
                    f"{run.stderr[-6000:]}")
    with open(work / "report.json", encoding="utf-8") as f:
        report = json.load(f)
    with np.load(work / "arrays.npz") as npz:
        arrays = {key: npz[key] for key in npz.files}
    with open(os.path.join(root, "meta", "info.json"), encoding="utf-8") as f:
        info = json.load(f)
    return version, report, arrays, info


@pytest.fixture(params=VERSIONS)
def probed(request, probe):
    return probe(request.param)


def _step(report: dict, name: str) -> dict:
    if name in report["errors"]:
        pytest.fail(f"LeRobot's step {name!r} raised on our dataset:\n{report['errors'][name]}")
    return report["steps"][name]


def _ours(episodes: list[JointEpisode], keep=None) -> dict[str, np.ndarray]:
    keep = range(len(episodes)) if keep is None else keep
    chosen = [episodes[e] for e in keep]
    return {
        STATE_KEY: np.concatenate([ep.states for ep in chosen]).astype(np.float64),
        ACTION_KEY: np.concatenate([ep.actions for ep in chosen]).astype(np.float64),
        "frame_index": np.concatenate([np.arange(ep.num_frames) for ep in chosen]),
        "images": np.concatenate([ep.images for ep in chosen]),
    }


def _check_stats(stats: dict, columns: dict[str, np.ndarray], where: str) -> None:
    """LeRobot's stats of the vectors equal those computed from the frames themselves."""
    for key in (STATE_KEY, ACTION_KEY):
        values = columns[key]
        direct = {"min": values.min(0), "max": values.max(0), "mean": values.mean(0),
                  "std": values.std(0)}
        for stat in BASIC_STATS:
            np.testing.assert_allclose(np.asarray(stats[key][stat]).reshape(-1), direct[stat],
                                       rtol=1e-5, atol=1e-6, err_msg=f"{where}: {key}.{stat}")
        assert np.asarray(stats[key]["count"]).reshape(-1).tolist() == [len(values)], \
            f"{where}: {key}.count"


def _check_frame(decoded: np.ndarray, frames: np.ndarray, i: int, bound: float,
                 where: str) -> None:
    """`decoded` is frame i of `frames` [N, H, W, 3]: the nearest of them, and within `bound`."""
    assert decoded.shape == frames.shape[1:], f"{where}: shape {decoded.shape}"
    errors = np.abs(frames.astype(np.float64) - decoded.astype(np.float64)).mean(axis=(1, 2, 3))
    assert int(errors.argmin()) == i, \
        f"{where}: decoded frame {i} looks like frame {int(errors.argmin())} ({errors.min():.2f} " \
        f"levels off it, {errors[i]:.2f} off frame {i})"
    assert errors[i] < bound, f"{where}: mean abs error {errors[i]:.2f} levels"


def test_v21_refused_with_converter_then_converted(probe):
    _, report, _, _ = probe("v2.1")
    refusal = _step(report, "v21_refusal")
    assert refusal is not None, "LeRobot 0.4 loaded a v2.1 dataset it should refuse"
    assert refusal["type"] == "BackwardCompatibilityError"
    assert "convert_dataset_v21_to_v30" in refusal["message"]
    converted = _step(report, "convert")
    assert os.path.isfile(os.path.join(converted, "meta", "info.json"))


def test_lerobot_loads_our_dataset(probed, episodes):
    version, report, arrays, info = probed
    loaded = _step(report, "load")
    assert loaded["codebase_version"] == "v3.0"
    assert loaded["num_episodes"] == len(LENGTHS)
    assert loaded["num_frames"] == sum(LENGTHS)
    assert loaded["fps"] == FPS
    assert loaded["tasks"] == list(TASKS)
    assert set(loaded["features"]) == {STATE_KEY, ACTION_KEY, HEAD_IMAGE_KEY, "timestamp",
                                       *INDEX_KEYS}
    allowed = CONVERTER_FEATURE_KEYS if version == "v2.1" else FEATURE_KEYS
    for key, feature in loaded["features"].items():
        assert set(feature) <= allowed, f"features.{key} has keys LeRobot does not define: " \
            f"{sorted(set(feature) - allowed)}"
        # What LeRobot holds is what we wrote (its converter's own `fps` aside).
        ours = info["features"][key]
        assert {k: v for k, v in feature.items() if k != "fps"} == ours, f"features.{key}"

    ours = _ours(episodes)
    np.testing.assert_array_equal(arrays[f"ours/{STATE_KEY}"], ours[STATE_KEY])
    np.testing.assert_array_equal(arrays[f"ours/{ACTION_KEY}"], ours[ACTION_KEY])
    np.testing.assert_array_equal(arrays["ours/frame_index"], ours["frame_index"])
    np.testing.assert_array_equal(arrays["ours/episode_index"],
                                  np.repeat(np.arange(len(LENGTHS)), LENGTHS))
    np.testing.assert_array_equal(arrays["ours/index"], np.arange(sum(LENGTHS)))
    np.testing.assert_array_equal(arrays["ours/task_index"],
                                  np.repeat(np.arange(len(LENGTHS)) % 2, LENGTHS))
    # The rows' clock: frame k of every episode at k / 30 s.
    np.testing.assert_allclose(arrays["ours/timestamp"], ours["frame_index"] / FPS, atol=1e-6)
    for i in (0, 8, sum(LENGTHS) - 1):
        _check_frame(arrays[f"ours/frame_{i}"], ours["images"], i, MAX_MEAN_ABS_ERROR,
                     f"LeRobot's frame {i} of ours")
        assert float(arrays[f"ours/frame_{i}_timestamp"]) == pytest.approx(
            ours["frame_index"][i] / FPS, abs=1e-6)
    _check_stats(loaded["stats"], ours, "LeRobot's stats of our dataset")
    image_mean = np.asarray(loaded["stats"][HEAD_IMAGE_KEY]["mean"])
    assert image_mean.shape == (3, 1, 1)
    np.testing.assert_allclose(image_mean.reshape(-1),
                               (ours["images"].reshape(-1, 3) / 255.0).mean(0), atol=1e-6)


def test_lerobot_deletes_an_episode_of_ours(probed, episodes):
    _, report, arrays, _ = probed
    deleted = _step(report, "delete")
    keep = [0, 2, 3]
    assert deleted["num_episodes"] == len(keep)
    assert deleted["num_frames"] == sum(LENGTHS[e] for e in keep)
    ours = _ours(episodes, keep)
    np.testing.assert_array_equal(arrays[f"deleted/{ACTION_KEY}"], ours[ACTION_KEY])
    np.testing.assert_array_equal(arrays[f"deleted/{STATE_KEY}"], ours[STATE_KEY])
    np.testing.assert_array_equal(arrays["deleted/episode_index"],
                                  np.repeat(np.arange(len(keep)), [LENGTHS[e] for e in keep]))
    np.testing.assert_array_equal(arrays["deleted/index"], np.arange(deleted["num_frames"]))
    last = deleted["num_frames"] - 1
    _check_frame(arrays[f"deleted/frame_{last}"], ours["images"], last,
                 MAX_REENCODED_MEAN_ABS_ERROR, "the last frame after the delete")
    _check_stats(deleted["stats"], ours, "stats after LeRobot deleted an episode")


def test_lerobot_merge_of_converted_v21_differs_only_by_its_converter_keys(probe):
    # LeRobot's converter gives every non-video feature an `fps` key, which its recorder never
    # writes for the index and timestamp features it adds itself, so LeRobot 0.4.4 refuses to
    # merge any converted v2.1 dataset with one it recorded: the differing keys are its own, not
    # ours (v3.0, below, checks the merge itself).
    _, report, _, _ = probe("v2.1")
    _step(report, "record")
    differing = _step(report, "feature_diff")
    assert differing == {key: ["fps"] for key in ("timestamp", *INDEX_KEYS)}, differing
    assert "Same features is expected" in report["errors"].get("merge", "")


def test_lerobot_merges_ours_with_its_own_recording(probe, episodes):
    _, report, arrays, _ = probe("v3.0")
    recorded = _step(report, "record")
    differing = _step(report, "feature_diff")
    assert differing == {}, f"feature descriptions LeRobot's merge needs equal: {differing}"
    merged = _step(report, "merge")
    num_ours = sum(LENGTHS)
    assert merged["num_episodes"] == len(LENGTHS) + recorded["num_episodes"]
    assert merged["num_frames"] == num_ours + recorded["num_frames"]
    assert set(merged["tasks"]) == set(TASKS) | set(recorded["tasks"])

    ours = _ours(episodes)
    columns = {key: np.concatenate([ours[key], arrays[f"recorded/{key}"]])
               for key in (STATE_KEY, ACTION_KEY, "frame_index")}
    for key, values in columns.items():
        np.testing.assert_array_equal(arrays[f"merged/{key}"], values, err_msg=key)
    np.testing.assert_array_equal(arrays["merged/index"], np.arange(merged["num_frames"]))
    np.testing.assert_allclose(arrays["merged/timestamp"], columns["frame_index"] / FPS,
                               atol=1e-6)
    _check_stats(merged["stats"], columns, "merged stats")

    # Each side's frames decode from the joined video at their own place: our last, and the
    # recorded first (a flat frame of level RECORDED_FIRST_LEVEL, as the probe records it).
    last_ours = num_ours - 1
    _check_frame(arrays[f"merged/frame_{last_ours}"], ours["images"], last_ours,
                 MAX_MEAN_ABS_ERROR, "our last frame in the merged video")
    first = arrays[f"merged/frame_{num_ours}"].astype(np.float64)
    error = float(np.abs(first - RECORDED_FIRST_LEVEL).mean())
    assert error < MAX_MEAN_ABS_ERROR, f"the recorded first frame in the merged video is " \
        f"{error:.2f} levels off"
    last = merged["num_frames"] - 1
    assert f"merged/frame_{last}" in arrays  # the joined file's last frame decodes
    assert str(arrays[f"merged/frame_{last}_task"]) in recorded["tasks"]
