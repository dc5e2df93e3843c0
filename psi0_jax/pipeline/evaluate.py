"""Closed-loop evaluation of the three tiers on a reach task, from checkpoints alone.

    python -m psi0_jax.pipeline.evaluate --system1 runs/posttrain_debug [--system0 runs/rl/debug]
        [--task debug] [--episodes 64] [--seed 0] [--replan-every K] [--out-dir DIR]
        [--executor sync|async|rtc|rtc_guided|rtc_trained|ensemble] [--delay D] [--with-stance]
        [--system2 text|oracle|qwen3_vl|points3d] [--system2-model-dir DIR]
        [--visual-randomization off|mild|strong]
        [--delays MS,MS,... [--sweep-executors NAME,NAME,...]]
    make eval CKPT=runs/posttrain_debug ARGS="--episodes 16"
    make eval CKPT=runs/finetune_g1 ARGS="--task reach_moving --delays 0,33,66,100,160,200,300"

System-1 is rebuilt from its run directory (`load_action_expert`, which refuses a checkpoint of
another action layout, e.g. the egodex48 pretraining one, naming both layouts) and System-0 from
its own (`restore_policy` + `make_system0_policy`, which runs it with the observation history,
gait clock and action mapping its checkpoint records, and refuses one whose joints, rate,
commands, actor frame or standing pose differ from the task's, naming the field). Without
a System-0 the task's scripted stance holds the legs and ignores the 8 commands; the summary
says so. Both refusals happen before any physics is compiled. `--with-stance` also runs the
scripted stance on the same seeded episodes, in the same compiled program, into
`<out-dir>_stance`: what System-0 adds to or takes from System-1's success, for one compile.

`--system2` picks System-2 (`pipeline.context`): "text" (the instruction's words), "oracle" (the
words and the privileged scene token), "qwen3_vl" (the head camera, ray-cast inside the rollout
at the source's image size, and the instruction through Qwen3-VL) or "points3d" (that camera's
depth unprojected into 3D scene tokens, `system2.points3d`); default what the System-1
checkpoint was trained on. For a System-1 trained on Qwen3-VL features, "qwen3_vl" is the System-2
config the checkpoint recorded, and `--system2-model-dir` changes only where its weights are read
from (a snapshot or `pretrain_vlm` export moved to another folder or machine): layer, image size,
text buckets, width and preset stay as recorded, and weights of another fingerprint are refused.
For one trained on the text stand-in it is the tiny preset with random weights, or the weights
in `--system2-model-dir`. A source whose token width is not System-1's context width is refused
before anything is compiled. `--visual-randomization mild|strong` randomises the frames that
camera reads (`configs.camera.VISUAL_RANDOMIZATIONS`): each episode its own geom colours, light
and camera mounting error, drawn at reset, and each chunk request its own shake and pixel
noise, and for points3d the depth it unprojects its own noise and dropout; the resets and
sampling noise stay those of the unrandomised run, so the two compare episode for episode. It
is refused for a blind System-2, and metrics.json records it.

`num_episodes` seeded episodes run in parallel in one jitted program (`Pipeline.rollout`), each
for the task's `episode_length` control steps. `out_dir` receives:

- `metrics.json`: `success_rate` with its Wilson 95% interval (`success_ci95`), `successes`;
  `time_to_success_s` (median over successful episodes, seconds from the first action to the
  step that completed the predicate; null without successes) and its mean; `fall_rate`;
  `nonfinite_reset_rate`; `final_distance_m` (mean fingertip-to-target distance at the end) and
  `min_distance_m` (mean over episodes of the closest approach); `action_jerk` (mean absolute
  third difference of the 28 upper-body targets over time, divided by dt^3: rad/s^3);
  `command_tracking_error/<dim>` (mean absolute error between each of the 8 commands and the
  proprioception measured after the step, angles wrapped, over steps before a fall; with the
  scripted stance this only measures how far standing still is from what System-1 asked);
  `success_rate_by_hand/<side>`; and what ran (checkpoints, steps, executor, rates, wall time);
- `pipeline.png`: success fraction against time (with the Wilson band), and every episode's
  fingertip distance against time with the success radius;
- `summary.txt`: the one-screen summary also printed to the terminal.

`--delays` runs the delay sweep instead (`pipeline.delay_sweep`, `delay_sweep_pipeline`): every
executor at every constant delay on the same seeded episodes, into `delay_sweep.json` and
`delay_sweep.png`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import time
import warnings
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

from psi0_jax.configs.camera import (
    VISUAL_RANDOMIZATIONS,
    VisualRandomizationConfig,
    visual_randomization_record,
)
from psi0_jax.configs.system2 import System2Config
from psi0_jax.configs.tasks import get_task_config
from psi0_jax.envs import render as rendering
from psi0_jax.envs.g1 import constants as c
from psi0_jax.envs.tasks import make_system0_policy, make_task
from psi0_jax.pipeline import delay_sweep
from psi0_jax.pipeline.closed_loop import REQUIRED_LAYOUT, Pipeline
from psi0_jax.pipeline.context import (
    SYSTEM2_CHOICES,
    LoopSystem2,
    make_loop_system2,
    trained_choice,
)
from psi0_jax.pipeline.executors import EXECUTORS, make_executor
from psi0_jax.pipeline.latency import max_delay_steps, parse_latency
from psi0_jax.pipeline.rollout_metrics import summarize_rollout, wilson_interval
from psi0_jax.runs.checkpoints import CheckpointError
from psi0_jax.runs.cli import run_main, use_compilation_cache
from psi0_jax.system0.checkpoint import DEFAULT_POLICY, STANCE, lower_body_choice, restore_policy
from psi0_jax.system1.inference import load_action_expert

STANCE_NOTE = "scripted stance (no System-0 given; the legs ignore the 8 commands)"


@dataclasses.dataclass(frozen=True)
class RunInfo:
    """What ran, for the record and the summary."""

    task: str
    system1: str
    system1_step: int
    system0: str  # a run directory, or STANCE_NOTE
    system0_step: int | None
    replan_every: int
    chunk_len: int
    num_sample_steps: int
    executor: str = "sync"  # chunk execution mode (pipeline.executors.EXECUTORS)
    delay: int = 0  # modelled System-1 inference latency, control steps (async, rtc)
    latency: str = ""  # the latency simulator's spec (pipeline.latency); "" = constant `delay`
    system2: str = "text"  # the context source (pipeline.context.SYSTEM2_CHOICES)
    system2_trained: str = "text"  # the one System-1 was trained on
    # The head camera's visual randomisation: a VISUAL_RANDOMIZATIONS preset, or "custom".
    visual_randomization: str = "off"


# ------------------------------------------------------------------------------------ outputs
def plot_rollout(records: dict[str, Any], metrics: dict[str, Any], success_radius: float,
                 path: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    success = np.asarray(records["success"], bool)
    distance = np.asarray(records["distance"], np.float64)
    dt = metrics["control_dt"]
    time_s = (np.arange(success.shape[1]) + 1) * dt
    # Fraction of episodes whose predicate has held by time t (latched until a fall).
    fraction = np.maximum.accumulate(success, axis=1).mean(axis=0)
    band = np.array([wilson_interval(int(round(f * success.shape[0])), success.shape[0])
                     for f in fraction])
    fig, (ax_success, ax_distance) = plt.subplots(1, 2, figsize=(11, 4))
    ax_success.plot(time_s, fraction, color="tab:green")
    ax_success.fill_between(time_s, band[:, 0], band[:, 1], color="tab:green", alpha=0.2,
                            label="Wilson 95%")
    ax_success.set(xlabel="time (s)", ylabel="success fraction", ylim=(-0.02, 1.02),
                   title=f"success {metrics['success_rate']:.0%} of {metrics['num_episodes']}")
    ax_success.legend(loc="upper left")
    for episode, ok in enumerate(metrics["success_per_episode"]):
        ax_distance.plot(time_s, distance[episode], lw=0.8, alpha=0.7,
                         color="tab:green" if ok else "tab:red")
    ax_distance.axhline(success_radius, ls="--", color="k", lw=1, label="success radius")
    ax_distance.set(xlabel="time (s)", ylabel="fingertip to target (m)",
                    title="fingertip distance (green: success)")
    ax_distance.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _fmt(value: float | None, spec: str, unit: str = "") -> str:
    return "n/a" if value is None else f"{value:{spec}}{unit}"


def format_summary(metrics: dict[str, Any], info: RunInfo, success_radius: float) -> str:
    m = metrics
    lo, hi = m["success_ci95"]
    horizon_s = m["num_steps"] * m["control_dt"]
    system0 = (info.system0 if info.system0_step is None
               else f"{info.system0} (step {info.system0_step})")
    tracking = "  ".join(f"{name} {_fmt(value, '.3f')}"
                         for name, value in m["command_tracking_error"].items())
    lines = [
        f"psi0_jax closed-loop eval: task {info.task!r}, {m['num_episodes']} episodes x "
        f"{m['num_steps']} steps ({horizon_s:.1f} s at {1 / m['control_dt']:.0f} Hz)",
        f"  System-1  {info.system1} (step {info.system1_step}, {REQUIRED_LAYOUT}, chunk "
        f"{info.chunk_len}, {info.executor} executor, replan every {info.replan_every}"
        + (f", latency {info.latency}" if info.latency
           else f", delay {info.delay}" if info.executor != "sync" or info.delay else "")
        + f", {info.num_sample_steps} flow steps)",
        f"  System-2  {info.system2}" + ("" if info.system2 == info.system2_trained else
                                          f" (System-1 was trained on {info.system2_trained})")
        + ("" if info.visual_randomization == "off" else
           f", camera frames randomised ({info.visual_randomization})"),
        f"  System-0  {system0}",
        f"  success          {m['successes']}/{m['num_episodes']} = {m['success_rate']:.1%}  "
        f"(95% Wilson CI {lo:.1%} - {hi:.1%})",
        "  by hand          " + "  ".join(f"{side} {_fmt(v, '.1%')}"
                                           for side, v in m["success_rate_by_hand"].items()),
        f"  time to success  median {_fmt(m['time_to_success_s'], '.2f', ' s')}, mean "
        f"{_fmt(m['time_to_success_mean_s'], '.2f', ' s')}",
        f"  falls            {m['fall_rate']:.1%}   diverged physics {m['nonfinite_reset_rate']:.1%}",
        f"  distance         final {m['final_distance_m']:.3f} m, closest {m['min_distance_m']:.3f}"
        f" m (success radius {success_radius:.3f} m)",
        f"  action jerk      {_fmt(m['action_jerk'], '.3g', ' rad/s^3')} (upper-body targets)",
        f"  command error    {tracking}",
    ]
    if "wall_seconds" in m:
        shared = m.get("lower_bodies_in_program", 1)
        lines.append(f"  wall             {m['wall_seconds']:.1f} s (compile included"
                     + (f"; one program for {shared} lower bodies)" if shared > 1 else ")"))
    return "\n".join(lines)


def rollout_video_cameras(mj_model: Any) -> list[Any]:
    """The closed-loop video's views, left to right: a third-person camera following the pelvis
    and, where the model has it, the head camera (what a camera-based System-2 sees)."""
    cameras: list[Any] = [rendering.follow_camera(mj_model)]
    if rendering.has_camera(mj_model, c.HEAD_CAMERA):
        cameras.append(c.HEAD_CAMERA)
    return cameras


def write_rollout_video(pipeline: Pipeline, qpos: np.ndarray, path: str) -> str | None:
    """Episode 0 drawn by MuJoCo's renderer on the CPU, the follow view and the head camera side
    by side (each 320x240); None (and a note) where no off-screen GL context exists, so a
    headless machine still gets its metrics. The head view is drawn from the positions with the
    model's full visual meshes, rather than taken from the ray-cast frames System-2 read (those
    exist only for a camera-based System-2 and show primitive geoms at its input size)."""
    model, _, _ = rendering.view_of(pipeline.task)
    try:
        frames = rendering.render_frames(model, qpos, width=320, height=240,
                                         camera=rollout_video_cameras(model))
        return rendering.write_mp4(path, frames, fps=1.0 / pipeline.control_dt)
    except rendering.RenderError as error:
        print(f"[psi0_jax.pipeline] no video: {error}", flush=True)
        return None


def _write_outputs(pipeline: Pipeline, info: RunInfo, records: dict[str, Any], wall: float,
                   seed: int, out_dir: str, quiet: bool, render: bool) -> dict[str, Any]:
    """metrics.json, pipeline.png, summary.txt and (with `render`) rollout.mp4 of episode 0."""
    task_config = pipeline.task.config
    metrics = summarize_rollout(records, pipeline.control_dt)
    camera = pipeline.system2.camera
    metrics.update(seed=int(seed), wall_seconds=wall, run=dataclasses.asdict(info),
                   visual_randomization=(None if camera is None else
                                         visual_randomization_record(camera.randomization)),
                   lower_bodies_in_program=pipeline.num_lower_bodies,
                   success_radius_m=float(task_config.success_radius),
                   success_hold_steps=int(task_config.success_hold_steps))
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "metrics.json"), "w") as f:
        json.dump(metrics, f, indent=2)
    plot_rollout(records, metrics, task_config.success_radius,
                 os.path.join(out_dir, "pipeline.png"))
    written = ["metrics.json", "pipeline.png", "summary.txt"]
    if render and write_rollout_video(pipeline, np.asarray(records["episode0_qpos"]),
                                      os.path.join(out_dir, "rollout.mp4")):
        written.append("rollout.mp4")
    summary = format_summary(metrics, info, task_config.success_radius)
    summary += f"\n  written          {out_dir}/{{{', '.join(written)}}}"
    with open(os.path.join(out_dir, "summary.txt"), "w") as f:
        f.write(summary + "\n")
    if not quiet:
        print(summary)
    return metrics


def evaluate_each(pipeline: Pipeline, infos: Sequence[RunInfo], num_episodes: int, seed: int,
                  out_dirs: Sequence[str], num_steps: int | None = None, quiet: bool = False,
                  render: bool = True) -> list[dict[str, Any]]:
    """Roll `pipeline` out once (`Pipeline.rollout_each`) and write each lower body's outputs
    (`evaluate`'s files) into its own `out_dirs` entry; `infos` describe them in order."""
    if not len(infos) == len(out_dirs) == pipeline.num_lower_bodies:
        raise ValueError(f"{len(infos)} run infos and {len(out_dirs)} output folders for a "
                         f"pipeline of {pipeline.num_lower_bodies} lower bodies")
    num_steps = pipeline.task.config.episode_length if num_steps is None else int(num_steps)
    start = time.perf_counter()
    blocks = jax.device_get(pipeline.rollout_each(jax.random.PRNGKey(seed), num_episodes,
                                                  num_steps))
    wall = time.perf_counter() - start
    return [_write_outputs(pipeline, info, records, wall, seed, out_dir, quiet, render)
            for info, records, out_dir in zip(infos, blocks, out_dirs, strict=True)]


def evaluate(pipeline: Pipeline, info: RunInfo, num_episodes: int, seed: int, out_dir: str,
             num_steps: int | None = None, quiet: bool = False, render: bool = True
             ) -> dict[str, Any]:
    """Roll `pipeline` out, write metrics.json, pipeline.png, summary.txt and (with `render`)
    rollout.mp4 of episode 0 into `out_dir`."""
    return evaluate_each(pipeline, [info], num_episodes, seed, [out_dir], num_steps, quiet,
                         render)[0]


def check_trained_for_prefix(flow_config: Any, system1_path: str, max_delay: int) -> None:
    """The "rtc_trained" executor hands the model its executed prefix clean at flow time 1,
    which only a checkpoint trained with training-time real-time chunking has learned to
    continue; refuse one without it, and warn about delays beyond those it was trained on."""
    if not flow_config.training_rtc:
        raise ValueError(
            f"executor 'rtc_trained' conditions on the executed prefix as training-time "
            f"real-time chunking teaches, but the System-1 checkpoint {system1_path!r} was "
            "trained without flow.training_rtc; use executor 'rtc' or 'rtc_guided', or train "
            "with --flow.training-rtc")
    if max_delay > flow_config.rtc_max_delay:
        warnings.warn(f"{system1_path}: delays up to {max_delay} control steps, beyond the "
                      f"flow.rtc_max_delay={flow_config.rtc_max_delay} it was trained with",
                      stacklevel=2)


def _visual_randomization_name(system2: LoopSystem2) -> str:
    if system2.camera is None:
        return "off"
    return visual_randomization_record(system2.camera.randomization)["preset"]


def default_out_dir(system1_path: str, task_config_name: str) -> str:
    """<System-1 run dir>/eval_pipeline/<task>."""
    run_dir = os.path.normpath(system1_path)
    if os.path.basename(run_dir) == "checkpoints":  # given the checkpoints folder itself
        run_dir = os.path.dirname(run_dir)
    return os.path.join(run_dir, "eval_pipeline", task_config_name)


def evaluate_pipeline(system1_path: str, system0_path: str | None, task_config_name: str = "debug",
                      num_episodes: int = 64, seed: int = 0, out_dir: str | None = None,
                      replan_every: int | None = None, num_steps: int | None = None,
                      quiet: bool = False, render: bool = True, executor: str = "sync",
                      delay: int | None = None, latency: str = "", system2: str | None = None,
                      system2_config: System2Config | None = None,
                      system2_model_dir: str = "",
                      visual_randomization: VisualRandomizationConfig | None = None
                      ) -> dict[str, Any]:
    """Rebuild System-1 (and System-0, or the scripted stance when `system0_path` is None) from
    their checkpoints, run the task's episodes in parallel and write the outputs (module doc).
    `out_dir` defaults to <system1_path>/eval_pipeline/<task>; `replan_every` to half a chunk;
    `executor` picks the chunk execution mode (`pipeline.executors.EXECUTORS`), whose
    modelled inference latency `delay` (control steps) defaults to 0 for "sync" and to half
    the replan period for the others. `system2` picks the context source
    (`pipeline.context.SYSTEM2_CHOICES`, None: the one System-1 was trained on), configured for
    "qwen3_vl" by `system2_config` (default: the checkpoint's own), whose weights
    `system2_model_dir` reads from another folder (`context.resolve_system2_config`).
    `visual_randomization` randomises the head camera's frames a camera-based System-2 reads
    (`configs.camera.VisualRandomizationConfig`; None or its defaults: none)."""
    if out_dir is None:
        out_dir = default_out_dir(system1_path, task_config_name)
    return evaluate_lower_bodies(system1_path, [system0_path], [out_dir], task_config_name,
                                 num_episodes, seed, replan_every, num_steps, quiet, render,
                                 executor, delay, latency, system2, system2_config,
                                 system2_model_dir, visual_randomization)[0]


def evaluate_lower_bodies(system1_path: str, system0_paths: Sequence[str | None],
                          out_dirs: Sequence[str], task_config_name: str = "debug",
                          num_episodes: int = 64, seed: int = 0, replan_every: int | None = None,
                          num_steps: int | None = None, quiet: bool = False, render: bool = True,
                          executor: str = "sync", delay: int | None = None,
                          latency: str = "", system2: str | None = None,
                          system2_config: System2Config | None = None,
                          system2_model_dir: str = "",
                          visual_randomization: VisualRandomizationConfig | None = None
                          ) -> list[dict[str, Any]]:
    """`evaluate_pipeline` for several lower bodies at once (System-0 run directories, None for
    the scripted stance), each writing into its `out_dirs` entry: one compiled program runs the
    same seeded episodes under each (`Pipeline.rollout_each`)."""
    if len(system0_paths) != len(out_dirs) or not out_dirs:
        raise ValueError(f"{len(system0_paths)} lower bodies and {len(out_dirs)} output "
                         "folders: give one folder per lower body")
    # Checkpoints first: a mismatch is refused before any MJX model is built or compiled.
    system1 = load_action_expert(system1_path, expected_layout=REQUIRED_LAYOUT)
    # Half a chunk: each replan sees a fresh state while the chunk still overlaps the last one.
    replan = max(1, system1.chunk_len // 2) if replan_every is None else int(replan_every)
    if delay is None:
        delay = 0 if executor == "sync" else replan // 2
    chunk_executor = make_executor(executor, replan, int(delay))
    task_config = get_task_config(task_config_name).task
    # Before any physics is compiled: a bad latency spec, or delays the chunk cannot cover.
    latency_config = parse_latency(latency) if latency else None
    max_delay = (int(delay) if latency_config is None else
                 max_delay_steps(latency_config, task_config.robot.ctrl_dt, replan))
    chunk_executor.validate(system1.chunk_len, None if latency_config is None else max_delay)
    if executor == "rtc_trained":
        check_trained_for_prefix(system1.config.flow, system1_path, max_delay)

    system0s = [None if path is None else restore_policy(path) for path in system0_paths]
    task = make_task(task_config)
    # Building the task compiles nothing; a System-2 of the wrong width is refused here.
    trained = trained_choice(system1)
    system2 = trained if system2 is None else system2
    loop_system2 = make_loop_system2(system2, system1, task.instructions, system2_config,
                                     model_dir=system2_model_dir,
                                     visual_randomization=visual_randomization)
    lower_bodies = [None if system0 is None else make_system0_policy(task, *system0)
                    for system0 in system0s]
    pipeline = Pipeline(task, system1, chunk_executor, lower_bodies, latency=latency_config,
                        system2=loop_system2)
    infos = [RunInfo(
        task=task_config_name, system1=system1_path, system1_step=system1.step,
        system0=STANCE_NOTE if system0 is None else path,
        system0_step=None if system0 is None else int(system0[2]["checkpoint_step"]),
        replan_every=replan, chunk_len=system1.chunk_len,
        num_sample_steps=pipeline.num_sample_steps, executor=executor, delay=int(delay),
        latency=latency, system2=system2, system2_trained=trained,
        visual_randomization=_visual_randomization_name(loop_system2))
        for path, system0 in zip(system0_paths, system0s, strict=True)]
    return evaluate_each(pipeline, infos, num_episodes, seed, out_dirs, num_steps, quiet, render)


def delay_sweep_pipeline(system1_path: str, system0_path: str | None, delays_ms: Sequence[float],
                         task_config_name: str = "debug", executors: Sequence[str] | None = None,
                         num_episodes: int = 64, seed: int = 0, out_dir: str | None = None,
                         replan_every: int | None = None, num_steps: int | None = None,
                         quiet: bool = False, system2: str | None = None,
                         system2_config: System2Config | None = None,
                         system2_model_dir: str = "",
                         visual_randomization: VisualRandomizationConfig | None = None
                         ) -> dict[str, Any]:
    """The delay sweep (`pipeline.delay_sweep`) from checkpoints: every executor (`executors`,
    default all that apply; rtc_trained is skipped, with a note, for a checkpoint trained
    without flow.training_rtc) at every delay of `delays_ms`, on the same `num_episodes`
    episodes of `seed`, with the checkpoint's chunk and `replan_every` (default
    `delay_sweep.default_replan_every`: 10 for a chunk of 30, at most half a chunk). Writes
    delay_sweep.json and delay_sweep.png into `out_dir` (default
    <system1_path>/eval_pipeline/<task>) and returns the record."""
    delays_ms = tuple(float(d) for d in delays_ms)
    if not delays_ms or any(not math.isfinite(d) or d < 0.0 for d in delays_ms):
        raise delay_sweep.DelaySweepError(f"{delay_sweep.DELAYS_FLAG}: delays must be finite "
                                          f"and >= 0 ms, got {list(delays_ms)}")
    if out_dir is None:
        out_dir = default_out_dir(system1_path, task_config_name)
    # Everything that can be refused is refused before any MJX model is built or compiled.
    system1 = load_action_expert(system1_path, expected_layout=REQUIRED_LAYOUT)
    replan = (delay_sweep.default_replan_every(system1.chunk_len) if replan_every is None
              else int(replan_every))
    task_config = get_task_config(task_config_name).task
    chosen, skipped = delay_sweep.select_executors(executors, system1.config.flow.training_rtc)
    steps = delay_sweep.delay_steps_of(delays_ms, task_config.robot.ctrl_dt, replan)
    chunk_executors = {name: make_executor(name, replan, 0) for name in chosen}
    for chunk_executor in chunk_executors.values():
        chunk_executor.validate(system1.chunk_len, max(steps))
    if delay_sweep.TRAINED_PREFIX_EXECUTOR in chosen:
        check_trained_for_prefix(system1.config.flow, system1_path, max(steps))
    for name, why in skipped.items():
        print(f"[psi0_jax.pipeline] sweep: {name} {why}", flush=True)

    system0 = None if system0_path is None else restore_policy(system0_path)
    task = make_task(task_config)
    trained = trained_choice(system1)
    system2 = trained if system2 is None else system2
    loop_system2 = make_loop_system2(system2, system1, task.instructions, system2_config,
                                     model_dir=system2_model_dir,
                                     visual_randomization=visual_randomization)
    lower_body = None if system0 is None else make_system0_policy(task, *system0)
    # One pipeline per executor on one task: each compiles its rollout once, for all delays.
    pipelines = {name: Pipeline(task, system1, chunk_executor, [lower_body],
                                system2=loop_system2)
                 for name, chunk_executor in chunk_executors.items()}
    num_steps = task_config.episode_length if num_steps is None else int(num_steps)
    start = time.perf_counter()
    sweep = delay_sweep.run_delay_sweep(pipelines, delays_ms, num_episodes, seed, num_steps,
                                        quiet=quiet)
    sweep.update(
        task=task_config_name, system1=system1_path, system1_step=system1.step,
        system0=STANCE_NOTE if system0 is None else system0_path,
        system0_step=None if system0 is None else int(system0[2]["checkpoint_step"]),
        chunk_len=system1.chunk_len,
        replan_every_source=("--replan-every" if replan_every is not None
                             else "the sweep's default, min(10, chunk_len // 2), for the "
                                  "checkpoint's chunk"),
        num_sample_steps=next(iter(pipelines.values())).num_sample_steps,
        system2=system2, system2_trained=trained, skipped=skipped,
        visual_randomization=(None if loop_system2.camera is None else
                              visual_randomization_record(loop_system2.camera.randomization)),
        wall_seconds=time.perf_counter() - start,
        metrics={"success_ci95": "Wilson score interval, 95%",
                 "time_to_success_mean_s": "mean over successful episodes, s from the first "
                                           "action to the step completing the predicate",
                 "action_jerk": "mean |third difference| of the 28 upper-body targets over "
                                "time / dt^3, rad/s^3",
                 "falls": "episodes that fell", "delay_steps": "ceil(ms / control period), "
                                                               "clipped to replan_every - 1"})
    written = delay_sweep.write_sweep(sweep, out_dir)
    if not quiet:
        print(f"psi0_jax delay sweep: task {task_config_name!r}, {num_episodes} episodes x "
              f"{num_steps} steps, seed {seed}, chunk {system1.chunk_len}, replan every "
              f"{replan} ({sweep['replan_every_source']})")
        print(delay_sweep.format_sweep(sweep))
        print(f"  written          {', '.join(written)}")
    return sweep


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m psi0_jax.pipeline.evaluate",
                                     description="Closed-loop System-1 + System-0 evaluation")
    parser.add_argument("--system1", required=True, help="System-1 run dir (g1_36 checkpoint)")
    parser.add_argument("--system0", default=STANCE,
                        help="System-0 run dir, export or shipped policy name (e.g. "
                             f"{DEFAULT_POLICY!r}), or {STANCE!r}: the task's scripted stance "
                             "(the default while the shipped policy falls when the hands "
                             "close)")
    parser.add_argument("--task", default="debug",
                        help="task config name (debug, reach, reach_moving, reach_moving_debug)")
    parser.add_argument("--episodes", type=int, default=64, help="parallel seeded episodes")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=None,
                        help="control steps per episode (default: the task's episode_length)")
    parser.add_argument("--replan-every", type=int, default=None,
                        help="control steps between System-1 samples (default: chunk_len // 2)")
    parser.add_argument("--executor", default="sync", choices=tuple(EXECUTORS),
                        help="chunk execution: sync (wait for each chunk), async (inference "
                             "takes --delay steps, the old chunk plays on), rtc (async with "
                             "real-time chunking, Jacobian-free inpainting), rtc_guided (RTC "
                             "with the paper's exact VJP guidance), rtc_trained (the executed "
                             "rows given clean to a checkpoint trained with flow.training_rtc), "
                             "ensemble (ACT's temporal ensembling)")
    parser.add_argument("--delay", type=int, default=None,
                        help="inference latency in control steps for every executor but "
                             "sync (default: replan_every // 2); must be < replan_every")
    parser.add_argument("--latency", default="",
                        help="latency simulator instead of a constant --delay: constant:MS, "
                             "uniform:LOW:HIGH or histogram:EDGES:COUNTS (ms), @episode for one "
                             "draw per episode; ceil to control steps, clipped to "
                             "replan_every - 1")
    parser.add_argument("--out-dir", default=None,
                        help="default: <system1>/eval_pipeline/<task>")
    parser.add_argument("--with-stance", action="store_true",
                        help="also run the scripted stance on the same episodes, in the same "
                             "program, into <out-dir>_stance (needs --system0)")
    parser.add_argument("--system2", default=None, choices=SYSTEM2_CHOICES,
                        help="System-2 context: text (the instruction's words), oracle (and the "
                             "privileged scene token), qwen3_vl (the ray-cast head camera and "
                             "Qwen3-VL), points3d (its depth as 3D scene tokens); default: the "
                             "one System-1 was trained on")
    parser.add_argument("--system2-model-dir", default="",
                        help="where qwen3_vl reads its weights (Hugging Face snapshot or "
                             "pretrain_vlm export), replacing only the model_dir of the System-2 "
                             "config the checkpoint recorded (layer, image size, buckets, width, "
                             "preset stay; the weights must match its fingerprint); default: "
                             "the recorded one, else the tiny preset with random weights")
    parser.add_argument("--visual-randomization", default="off",
                        choices=VISUAL_RANDOMIZATIONS.names(), metavar="NAME",
                        help="randomise the head camera's frames a camera-based System-2 reads "
                             "(per episode geom colours, light and camera mounting error, per "
                             "frame camera shake, pixel noise and, for points3d, depth noise "
                             "and dropout), to test that the policy does "
                             "not depend on one exact rendering; NAME is one of "
                             f"{', '.join(VISUAL_RANDOMIZATIONS.names())} (default: off)")
    parser.add_argument("--no-render", action="store_true", help="skip rollout.mp4")
    parser.add_argument(delay_sweep.DELAYS_FLAG, default=None, metavar="MS,MS,...",
                        help="delay sweep instead of one evaluation: every executor (or "
                             "--sweep-executors) at each constant delay in ms, e.g. "
                             "0,33,66,100,160,200,300, on the same seeded episodes; writes "
                             "delay_sweep.json and delay_sweep.png into --out-dir")
    parser.add_argument("--sweep-executors", default=None, metavar="NAME,NAME,...",
                        help="executors of the delay sweep (default: all; rtc_trained only "
                             "for a checkpoint trained with flow.training_rtc)")
    args = parser.parse_args(argv)
    args.system0 = lower_body_choice(args.system0)
    if args.with_stance and args.system0 is None:
        parser.error("--with-stance compares the scripted stance with a System-0 policy; "
                     f"give one with --system0 (e.g. {DEFAULT_POLICY})")
    sweep_only = {"--executor": args.executor != "sync", "--delay": args.delay is not None,
                  "--latency": bool(args.latency), "--with-stance": args.with_stance}
    if args.delays is None and args.sweep_executors is not None:
        parser.error("--sweep-executors picks the executors of a --delays sweep; give --delays")
    if args.delays is not None:
        clashing = [flag for flag, given in sweep_only.items() if given]
        if clashing:
            parser.error(f"{delay_sweep.DELAYS_FLAG} runs every executor at its own constant "
                         f"delays; drop {', '.join(clashing)}")
        try:
            delays_ms = delay_sweep.parse_delays(args.delays)
            executors = (None if args.sweep_executors is None
                         else delay_sweep.parse_executors(args.sweep_executors))
        except delay_sweep.DelaySweepError as error:
            parser.error(str(error))
    visual_randomization = VISUAL_RANDOMIZATIONS.get(args.visual_randomization)
    use_compilation_cache()
    out_dir = args.out_dir or default_out_dir(args.system1, args.task)
    if args.delays is not None:
        try:
            delay_sweep_pipeline(args.system1, args.system0, delays_ms, args.task, executors,
                                 args.episodes, args.seed, out_dir, args.replan_every,
                                 args.steps, system2=args.system2,
                                 system2_model_dir=args.system2_model_dir,
                                 visual_randomization=visual_randomization)
        except (CheckpointError, ValueError, KeyError) as error:
            raise SystemExit(f"error: {error}") from None
        return
    system0s, out_dirs = [args.system0], [out_dir]
    if args.with_stance:
        system0s, out_dirs = [args.system0, None], [out_dir, out_dir.rstrip("/") + "_stance"]
    try:
        evaluate_lower_bodies(args.system1, system0s, out_dirs, args.task, args.episodes,
                              args.seed, args.replan_every, args.steps,
                              render=not args.no_render, executor=args.executor,
                              delay=args.delay, latency=args.latency, system2=args.system2,
                              system2_model_dir=args.system2_model_dir,
                              visual_randomization=visual_randomization)
    except (CheckpointError, ValueError, KeyError) as error:
        raise SystemExit(f"error: {error}") from None


if __name__ == "__main__":
    run_main(main)
