"""Record scripted-expert demonstrations in MJX and write them as a LeRobot dataset.

    python -m psi0_jax.pipeline.record_demos --task debug --out runs/demo_data/reach
    make demos TASK=reach ARGS="--episodes 4096 --version v3.0"
    make demos TASK=push ARGS="--system0 runs/g1_locomotion"   # walking by a trained System-0
    make demos TASK=reach ARGS="--camera"   # and the head camera as observation.images.head
    make demos TASK=reach ARGS="--camera --depth"   # and its depth as ...head_depth
    make demos TASK=reach ARGS="--camera --visual-randomization mild"   # randomised frames

One jitted, vmapped rollout of the task's scripted whole-body expert (`psi0_jax.envs.tasks.reach_expert`)
records every episode at the task's 30 Hz in the g1_36 layout, with proprioception, the scene
state (`task.scene_state`: target and object positions in the robot frame, written as
`observation.environment_state`) and the instruction text. The legs follow the expert's 8
commands through a trained System-0 given by `--system0`, or else hold the scripted stance
(enough for reach; the push task's walk needs System-0). `DemoRecordingConfig` decides which
episodes are kept (by default the successful ones, each cut shortly after its success step).
With `--camera` (`recording.camera`) the same rollout also ray-casts the head camera at every
recorded frame (`recording.camera_view`, 128x96 unless `--camera-size WxH`), in rollouts of at
most `recording.camera_max_worlds` worlds, and the frames become LeRobot's video column
`observation.images.head` (MP4 per LeRobot's layout, with image statistics). `--depth` (with
`--camera`; `recording.camera_depth`) also writes the camera's z-depth as
`observation.images.head_depth`: millimetres in 16-bit gray, FFV1-coded so that it is lossless,
statistics in metres. `--visual-randomization NAME` (with `--camera`;
`recording.camera_view.randomization`, presets in `configs.camera.VISUAL_RANDOMIZATIONS`)
randomises those frames: each episode its own geom colours, light and camera mounting error,
each frame its own camera shake, depth noise and dropout and pixel noise; the physics is the
same as without it. Episodes go to the writer as each rollout finishes, so host memory holds
one rollout's frames however many episodes are recorded.
The result is a LeRobot dataset (`meta/info.json`, parquet episodes, stats) that post-training
and fine-tuning read with `--data.source lerobot --data.path DIR`, and `recording.json` beside
it says what was recorded: the task, seed, lower-body controller, camera (size, depth, and the
visual randomisation: its preset name, or "custom", and every field), episodes tried and kept,
and the expert's success rate.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import time
from collections.abc import Iterator
from typing import Any

import jax
import numpy as np

from psi0_jax.configs.camera import (
    VISUAL_RANDOMIZATIONS,
    CameraConfig,
    visual_randomization_record,
)
from psi0_jax.configs.tasks import TASK_CONFIGS, PushDemoConfig, ReachDemoConfig
from psi0_jax.data.episodes import JointEpisode
from psi0_jax.data.lerobot import SUPPORTED_VERSIONS, write_lerobot_dataset
from psi0_jax.envs.tasks import make_system0_policy, make_task
from psi0_jax.envs.tasks.reach_expert import (
    iter_demonstration_episodes,
    make_task_expert,
    record_demonstrations,
)
from psi0_jax.runs.cli import run_main, use_compilation_cache
from psi0_jax.system0.checkpoint import DEFAULT_POLICY, STANCE, lower_body_choice, restore_policy

RECORD_FILE = "recording.json"


@dataclasses.dataclass(frozen=True)
class RecordingResult:
    root: str  # the LeRobot dataset written
    num_recorded: int  # episodes the expert played
    num_kept: int  # episodes written (successful ones unless recording.only_successful=False)
    success_rate: float  # fraction of recorded episodes that satisfied the task predicate
    fall_rate: float
    frames: int  # frames written, over all kept episodes
    seconds: float  # wall-clock time of the rollout (compilation included) and the write


def record_dataset(config: ReachDemoConfig | PushDemoConfig, out: str, seed: int = 0,
                   version: str = "v3.0", overwrite: bool = False, batch_episodes: int = 4096,
                   system0: str | None = None) -> RecordingResult:
    """Record `config.recording.num_episodes` expert episodes, `batch_episodes` worlds per
    jitted rollout, and write the kept ones to `out`. `system0` is a System-0 run directory
    whose policy executes the expert's locomotion commands (None: the scripted stance)."""
    config.validate()
    if batch_episodes < 1:
        raise ValueError(f"batch_episodes must be >= 1, got {batch_episodes}")
    if version not in SUPPORTED_VERSIONS:
        raise ValueError(f"--version: expected one of {SUPPORTED_VERSIONS}, got {version!r}")
    if os.path.isdir(out) and os.listdir(out) and not overwrite:
        # Checked before the rollout: minutes of compiling should not end in this refusal.
        raise FileExistsError(f"{out} is not empty; pass --overwrite to replace it")
    start = time.perf_counter()
    task = make_task(config)
    if system0 is not None:
        policy, params, assets = restore_policy(system0)
        task = task.with_lower_body_policy(make_system0_policy(task, policy, params, assets))
    recording = config.recording
    expert = make_task_expert(task, config.expert)
    camera = recording.camera_view if recording.camera else None
    # Rollouts of at most `batch_episodes` worlds, each from its own key: one compilation
    # serves them all, and memory stays bounded however many episodes are asked for.
    per_rollout = min(batch_episodes, recording.num_episodes)
    if camera is not None:
        per_rollout = min(per_rollout, recording.camera_max_worlds)
    success: list[np.ndarray] = []
    fell: list[np.ndarray] = []
    kept = {"episodes": 0, "frames": 0}

    def recorded_episodes() -> Iterator[JointEpisode]:
        # The writer asks for an episode when it has written the last, so one rollout's
        # arrays are on the host at a time, however many rollouts there are.
        for index, first in enumerate(range(0, recording.num_episodes, per_rollout)):
            count = min(per_rollout, recording.num_episodes - first)
            demos = record_demonstrations(task, per_rollout, recording.episode_steps,
                                          jax.random.fold_in(jax.random.PRNGKey(seed), index),
                                          expert, camera=camera, depth=recording.camera_depth)
            demos = {k: (v[:count] if isinstance(v, (np.ndarray, list)) else v)
                     for k, v in demos.items()}
            success.append(demos["success"])
            fell.append(demos["fell"])
            for episode in iter_demonstration_episodes(
                    demos, recording, source=f"sim:{config.name}/rollout{index}"):
                kept["episodes"] += 1
                kept["frames"] += episode.num_frames
                yield episode
                del episode  # the writer holds the only reference while the next is made
            del demos
        if not kept["episodes"]:
            raise RuntimeError(
                f"task {config.name!r}: none of {recording.num_episodes} expert episodes "
                "satisfied the task predicate, so there is nothing to write (see "
                "recording.only_successful)")

    root = write_lerobot_dataset(out, recorded_episodes(), version=version, overwrite=overwrite,
                                 environment_state_names=task.scene_state_names)
    result = RecordingResult(
        root=root, num_recorded=int(recording.num_episodes), num_kept=kept["episodes"],
        success_rate=float(np.mean(np.concatenate(success))),
        fall_rate=float(np.mean(np.concatenate(fell))), frames=kept["frames"],
        seconds=time.perf_counter() - start)
    record: dict[str, Any] = {"task": config.name, "seed": seed, "version": version,
                              "lower_body": system0 or "scripted stance",
                              "camera": None if camera is None else {
                                  "width": camera.width, "height": camera.height,
                                  "depth": recording.camera_depth,
                                  "visual_randomization": visual_randomization_record(
                                      camera.randomization)},
                              **dataclasses.asdict(result)}
    with open(os.path.join(root, RECORD_FILE), "w") as f:
        json.dump(record, f, indent=2)
    return result


def main(argv: list[str] | None = None) -> RecordingResult:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="debug", help=f"task config ({', '.join(TASK_CONFIGS.names())})")
    parser.add_argument("--out", default=None, help="dataset root; default runs/demo_data/<task>")
    parser.add_argument("--episodes", type=int, default=None,
                        help="episodes to record (default: the task's recording.num_episodes)")
    parser.add_argument("--steps", type=int, default=None,
                        help="control steps per episode (default: recording.episode_steps)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--version", default="v3.0", choices=SUPPORTED_VERSIONS)
    parser.add_argument("--batch-episodes", type=int, default=4096,
                        help="worlds per jitted rollout (more episodes take several)")
    parser.add_argument("--system0", default=STANCE,
                        help="System-0 policy that walks the expert's commands: a run "
                             f"directory, export or shipped name (e.g. {DEFAULT_POLICY!r}), "
                             f"or {STANCE!r} for the task's scripted stance (the default "
                             "while the shipped policy falls when the hands close)")
    parser.add_argument("--camera", action="store_true",
                        help="also record the head camera as the video column "
                             "observation.images.head")
    parser.add_argument("--depth", action="store_true",
                        help="with --camera, also record the head camera's depth as the video "
                             "column observation.images.head_depth (millimetres, lossless)")
    parser.add_argument("--camera-size", default=None, metavar="WxH",
                        help="camera resolution with --camera (default: recording.camera_view, "
                             "128x96)")
    parser.add_argument("--visual-randomization", default=None,
                        choices=VISUAL_RANDOMIZATIONS.names(), metavar="NAME",
                        help="with --camera, randomise the frames: per episode geom colours, "
                             "light and camera mounting error, per frame camera shake, depth "
                             "noise and dropout and pixel noise; NAME is one of "
                             f"{', '.join(VISUAL_RANDOMIZATIONS.names())} (default: the "
                             "recording config's, off)")
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    config = TASK_CONFIGS.get(args.task)
    changes: dict[str, Any] = {k: v for k, v in (("num_episodes", args.episodes),
                                                 ("episode_steps", args.steps)) if v is not None}
    if args.camera:
        changes["camera"] = True
    if args.depth:
        if not args.camera:
            parser.error("--depth needs --camera (depth is rendered by the head camera)")
        changes["camera_depth"] = True
    if args.camera_size is not None:
        if not args.camera:
            parser.error("--camera-size needs --camera")
        changes["camera_view"] = _camera_view(parser, config.recording.camera_view,
                                              args.camera_size)
    if args.visual_randomization is not None:
        if not args.camera:
            parser.error("--visual-randomization needs --camera (it randomises the camera's "
                         "frames)")
        view = changes.get("camera_view", config.recording.camera_view)
        changes["camera_view"] = dataclasses.replace(
            view, randomization=VISUAL_RANDOMIZATIONS.get(args.visual_randomization))
    config = dataclasses.replace(config, recording=dataclasses.replace(config.recording, **changes))
    out = args.out or os.path.join("runs", "demo_data", config.name)
    use_compilation_cache()
    try:
        result = record_dataset(config, out, args.seed, args.version, args.overwrite,
                                args.batch_episodes, lower_body_choice(args.system0))
    except (FileExistsError, RuntimeError, ValueError) as error:
        raise SystemExit(f"error: {error}") from None
    print(f"[psi0_jax.data] {config.name}: expert success {result.success_rate:.1%} of "
          f"{result.num_recorded} episodes (falls {result.fall_rate:.1%}); wrote "
          f"{result.num_kept} episodes, {result.frames} frames in {result.seconds:.0f} s -> "
          f"{result.root}")
    return result


def _camera_view(parser: argparse.ArgumentParser, base: CameraConfig, size: str
                 ) -> CameraConfig:
    try:
        width, height = (int(n) for n in size.lower().split("x"))
    except ValueError:
        parser.error(f"--camera-size: expected WxH such as 320x240, got {size!r}")
    # The largest block of rows up to the default that divides the height, as the closed loop
    # sizes its camera.
    rows = math.gcd(height, base.rows_per_block) if height > 0 else base.rows_per_block
    return dataclasses.replace(base, width=width, height=height, rows_per_block=rows)


if __name__ == "__main__":
    run_main(main)
