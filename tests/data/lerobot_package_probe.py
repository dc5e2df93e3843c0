"""Runs inside the `lerobot` package's own virtualenv (`make lerobot-check` builds it), never the
project's: LeRobot needs torch, which the project does not. `test_lerobot_package.py` writes our
datasets with the project's writer, runs this script on them with that venv's python, and checks
what it reports. It only drives LeRobot's API and reports what LeRobot read; the assertions live
in the test, so a failure there names the field.

    python lerobot_package_probe.py DATASET_ROOT WORK_DIR

DATASET_ROOT holds our dataset of one version; WORK_DIR (empty) receives LeRobot's outputs and
`report.json` + `arrays.npz`. Any exception LeRobot raises is reported, not swallowed, with the
step it was raised in, so the test can say which tool refused our files.

Why the two workarounds below:
- torchvision: the only torchvision for torch 2.13 on the package index is a CUDA build whose
  C++ ops library links libtorch_cuda, which the CPU torch wheel does not have, so importing
  torchvision dies registering those ops. LeRobot's dataset code uses torchvision only for its
  image transforms and its "pyav" decoder (whose torchvision.io.VideoReader no longer exists in
  torchvision 0.28); neither is used here, and the ops (nms, roi_align) never are. So the two
  modules that register them are stood in for before torchvision is imported; the rest of
  torchvision is the real one.
- torchcodec, LeRobot's default and here only video decoder, loads FFmpeg's shared libraries by
  their usual names; the venv links those names to the FFmpeg that PyAV bundles (the Makefile
  does it; LD_LIBRARY_PATH points there), so no system FFmpeg is needed.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import traceback
import types
from pathlib import Path

for _name in ("torchvision._meta_registrations", "torchvision._autograd_registrations"):
    sys.modules.setdefault(_name, types.ModuleType(_name))

import numpy as np  # noqa: E402

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # everything is local; never reach for a hub

from lerobot.datasets import dataset_tools  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

VECTOR_KEYS = ("observation.state", "action")
VIDEO_KEY = "observation.images.head"
DEFAULT_KEYS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
# The dataset LeRobot records itself, to merge ours with: two episodes of its own frames.
RECORDED_LENGTHS = (5, 9)
RECORDED_TASK = "wave at the camera"


def _plain(value):
    """JSON-able copies of LeRobot's metadata (numpy arrays, tuples)."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def _columns(ds: LeRobotDataset) -> dict[str, np.ndarray]:
    """Every non-video column as LeRobot's own parquet reader gives it, in dataset order."""
    table = ds.hf_dataset.with_format(None)
    out = {}
    for key in (*VECTOR_KEYS, *DEFAULT_KEYS):
        out[key] = np.asarray(table[key], np.float64 if key in (*VECTOR_KEYS, "timestamp")
                              else np.int64)
    return out


def _describe(ds: LeRobotDataset, prefix: str, arrays: dict, frames: list[int]) -> dict:
    """Counts, features, stats and columns of a loaded dataset; decoded frames via __getitem__
    (LeRobot's own video path: the episode's span of the file, torchcodec)."""
    for key, values in _columns(ds).items():
        arrays[f"{prefix}/{key}"] = values
    for i in frames:
        item = ds[i]
        # [3, H, W] float in [0, 1] -> [H, W, 3] levels, as we wrote them.
        arrays[f"{prefix}/frame_{i}"] = np.rint(
            item[VIDEO_KEY].numpy().transpose(1, 2, 0) * 255.0).astype(np.uint8)
        arrays[f"{prefix}/frame_{i}_timestamp"] = np.asarray(float(item["timestamp"]))
        arrays[f"{prefix}/frame_{i}_task"] = np.asarray(item["task"])
    return {
        "num_episodes": ds.num_episodes,
        "num_frames": ds.num_frames,
        "codebase_version": ds.meta.info["codebase_version"],
        "fps": ds.fps,
        "features": _plain(ds.meta.features),
        "stats": _plain(ds.meta.stats),
        "tasks": list(ds.meta.tasks.index),
        "video_backend": ds.video_backend,
    }


def _record(root: Path, features: dict, fps: int, robot_type: str) -> LeRobotDataset:
    """A dataset LeRobot records itself (create, add_frame, save_episode, finalize), with our
    features described as a recorder would (dtype, shape, names; LeRobot probes the video's
    info from its own first file) and H.264 so its video can share a file with ours. A feature's
    `fps`, which LeRobot's v2.1 converter adds to each non-video feature, is kept: merging needs
    equal descriptions, and a recorder of a converted dataset's features would pass it on."""
    own = {key: {k: v for k, v in ft.items() if k in ("dtype", "shape", "names", "fps")}
           for key, ft in features.items() if key not in DEFAULT_KEYS}
    rec = LeRobotDataset.create("local/recorded", fps=fps, features=own, root=root,
                                robot_type=robot_type, vcodec="h264")
    rng = np.random.default_rng(7)
    height, width, _ = own[VIDEO_KEY]["shape"]
    dim = own["action"]["shape"][0]
    for n in RECORDED_LENGTHS:
        for k in range(n):
            rec.add_frame({
                "observation.state": rng.normal(size=dim).astype(np.float32),
                "action": rng.normal(size=dim).astype(np.float32),
                VIDEO_KEY: np.full((height, width, 3), 90 + 7 * k, np.uint8),
                "task": RECORDED_TASK,
            })
        rec.save_episode()
    rec.finalize()
    return LeRobotDataset("local/recorded", root=root)


def main(dataset_root: str, work_dir: str) -> None:
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    report: dict = {"steps": {}, "errors": {}}
    arrays: dict[str, np.ndarray] = {}

    def step(name, fn):
        try:
            report["steps"][name] = fn()
            return True
        except Exception as err:  # reported to the test, which fails naming the step
            report["errors"][name] = f"{type(err).__name__}: {err}\n{traceback.format_exc()}"
            return False

    with open(Path(dataset_root) / "meta" / "info.json", encoding="utf-8") as f:
        version = json.load(f)["codebase_version"]
    root = Path(dataset_root)
    if version == "v2.1":
        # LeRobot 0.4 reads only v3.0: it refuses v2.1 and points at its converter, which
        # converts a local copy in place (the original moved aside as <name>_old).
        def refuse():
            try:
                LeRobotDataset("local/ours", root=root)
            except Exception as err:
                return {"type": type(err).__name__, "message": str(err)}
            return None
        step("v21_refusal", refuse)

        def convert():
            from lerobot.datasets.v30.convert_dataset_v21_to_v30 import convert_dataset

            parent = work / "converted"
            shutil.copytree(root, parent / "ours")
            convert_dataset("ours", root=str(parent), push_to_hub=False)
            return str(parent / "ours")
        if not step("convert", convert):
            _write(work, report, arrays)
            return
        root = Path(report["steps"]["convert"])

    ours: LeRobotDataset | None = None

    def load():
        nonlocal ours
        ours = LeRobotDataset("local/ours", root=root)
        last = ours.num_frames - 1
        return _describe(ours, "ours", arrays, [0, 8, last])
    if not step("load", load):
        _write(work, report, arrays)
        return

    def delete():
        out = dataset_tools.delete_episodes(ours, [1], output_dir=work / "deleted",
                                            repo_id="local/deleted")
        out = LeRobotDataset("local/deleted", root=work / "deleted")  # reloaded from disk
        return _describe(out, "deleted", arrays, [out.num_frames - 1])
    step("delete", delete)

    recorded: LeRobotDataset | None = None

    def record():
        nonlocal recorded
        recorded = _record(work / "recorded", ours.meta.features, ours.fps,
                           ours.meta.robot_type)
        return _describe(recorded, "recorded", arrays, [0])
    if step("record", record):
        def feature_diff():
            # Which description fields differ, should LeRobot refuse to merge (it needs equal
            # feature descriptions), so the test can tell whose keys they are.
            a, b = ours.meta.features, recorded.meta.features
            return {key: sorted(k for k in set(a.get(key, {})) | set(b.get(key, {}))
                                if a.get(key, {}).get(k) != b.get(key, {}).get(k))
                    for key in set(a) | set(b) if a.get(key) != b.get(key)}
        step("feature_diff", feature_diff)

        def merge():
            dataset_tools.merge_datasets([ours, recorded], output_repo_id="local/merged",
                                         output_dir=work / "merged")
            merged = LeRobotDataset("local/merged", root=work / "merged")
            first_recorded = ours.num_frames
            return _describe(merged, "merged", arrays,
                             [first_recorded - 1, first_recorded, merged.num_frames - 1])
        step("merge", merge)
    _write(work, report, arrays)


def _write(work: Path, report: dict, arrays: dict) -> None:
    np.savez(work / "arrays.npz", **arrays)
    with open(work / "report.json", "w", encoding="utf-8") as f:
        json.dump(report, f, indent=1)


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(f"usage: {sys.argv[0]} DATASET_ROOT WORK_DIR")
    main(sys.argv[1], sys.argv[2])
