"""The delay sweep: every chunk executor on the same seeded episodes at each inference delay.

    make eval CKPT=runs/finetune_g1 ARGS="--task reach_moving --episodes 500 \\
        --delays 0,33,66,100,160,200,300"

For each delay in milliseconds (a constant latency, turned into control steps by the latency
simulator's rule, `latency.ms_to_steps`: rounded up at the control rate, clipped to
`replan_every - 1`), each executor runs the same `num_episodes` episodes from the same seed:
the same resets, instructions and sampling noise, whatever the executor or delay. The delay
enters the rollout as a traced table ([episodes, chunks] of control steps, which every
executor reads per episode and chunk), so each executor's program is compiled once and serves
every delay; `programs_compiled` in the output records it.

Per executor and delay the output (`delay_sweep.json`) holds the success rate with its Wilson
95% interval, the mean and median time to success, the action jerk (the evaluation's: mean
|third difference| of the upper-body targets / dt^3), the fall rate and count, diverged
physics and every episode's success, with a digest of the episodes' reset states that is equal
across executors and delays when they ran the same episodes. `delay_sweep.png` plots success
against delay, one line per executor, with the Wilson band.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import numpy as np
from jaxtyping import Int

from psi0_jax.pipeline.closed_loop import Pipeline
from psi0_jax.pipeline.executors import EXECUTORS
from psi0_jax.pipeline.latency import ms_to_steps, num_chunks
from psi0_jax.pipeline.rollout_metrics import summarize_rollout

DELAYS_FLAG = "--delays"
DEFAULT_DELAYS_MS = (0.0, 33.0, 66.0, 100.0, 160.0, 200.0, 300.0)
# The protocol: a new chunk every 10 control steps (a chunk of 30 then overlaps two
# successors), and at most half a chunk, so that a chunk still has a row for every step
# until its successor lands at the longest delay, replan_every - 1.
SWEEP_REPLAN_EVERY = 10
SWEEP_FILE = "delay_sweep.json"
SWEEP_PLOT = "delay_sweep.png"
# Every executor, in the order the output lists them; rtc_trained only for a checkpoint
# trained with flow.training_rtc.
SWEEP_EXECUTORS = tuple(EXECUTORS)
TRAINED_PREFIX_EXECUTOR = "rtc_trained"


class DelaySweepError(ValueError):
    """A sweep argument is out of range; the message names the flag."""


def default_replan_every(chunk_len: int) -> int:
    """The sweep's replan period for a checkpoint's chunk: min(10, chunk_len // 2)."""
    return max(1, min(SWEEP_REPLAN_EVERY, chunk_len // 2))


def parse_delays(text: str, flag: str = DELAYS_FLAG) -> tuple[float, ...]:
    """"0,33,66" -> (0.0, 33.0, 66.0) ms: finite, >= 0, no repeats, at least one."""
    items = [item.strip() for item in str(text).split(",")]
    if not text or not any(items):
        raise DelaySweepError(f"{flag}: give comma-separated delays in ms, e.g. "
                              f"{','.join(f'{d:g}' for d in DEFAULT_DELAYS_MS)}")
    delays = []
    for item in items:
        try:
            value = float(item)
        except ValueError:
            raise DelaySweepError(f"{flag}: {item!r} is not a number of milliseconds "
                                  f"(in {text!r})") from None
        if not math.isfinite(value) or value < 0.0:
            raise DelaySweepError(f"{flag}: {item!r} must be a finite delay >= 0 ms "
                                  f"(in {text!r})")
        delays.append(value)
    if len(set(delays)) != len(delays):
        raise DelaySweepError(f"{flag}: {text!r} repeats a delay")
    return tuple(delays)


def parse_executors(text: str, flag: str = "--sweep-executors") -> tuple[str, ...]:
    """"sync,rtc" -> ("sync", "rtc"); every name one of `SWEEP_EXECUTORS`, none repeated."""
    names = tuple(item.strip() for item in str(text).split(",") if item.strip())
    unknown = [name for name in names if name not in SWEEP_EXECUTORS]
    if not names or unknown:
        raise DelaySweepError(f"{flag}: {text!r} names {unknown or 'no executor'}; choose "
                              f"from {', '.join(SWEEP_EXECUTORS)}")
    if len(set(names)) != len(names):
        raise DelaySweepError(f"{flag}: {text!r} repeats an executor")
    return names


def select_executors(requested: Sequence[str] | None, training_rtc: bool
                     ) -> tuple[tuple[str, ...], dict[str, str]]:
    """(the executors to sweep, {skipped executor: why}). By default every executor, less
    rtc_trained for a checkpoint trained without training-time RTC (it has never seen a
    clean prefix); asked for by name on such a checkpoint, it is refused."""
    note = ("skipped: the checkpoint was trained without flow.training_rtc, so it has never "
            "learned to continue a clean executed prefix")
    if requested is None:
        chosen = tuple(name for name in SWEEP_EXECUTORS
                       if training_rtc or name != TRAINED_PREFIX_EXECUTOR)
        skipped = {} if training_rtc else {TRAINED_PREFIX_EXECUTOR: note}
        return chosen, skipped
    if TRAINED_PREFIX_EXECUTOR in requested and not training_rtc:
        raise DelaySweepError(f"--sweep-executors: {TRAINED_PREFIX_EXECUTOR!r} needs a "
                              "checkpoint trained with flow.training_rtc; this one was not")
    return tuple(requested), {}


def delay_steps_of(delays_ms: Sequence[float], control_dt: float, replan_every: int
                   ) -> list[int]:
    """Each delay in control steps, as the latency simulator converts a constant delay."""
    return [int(ms_to_steps(float(ms), control_dt, replan_every)) for ms in delays_ms]


def constant_delay_table(steps: int, num_episodes: int, num_steps: int, replan_every: int
                         ) -> Int[np.ndarray, "e k"]:
    """The [episodes, chunks] table of one constant delay, in control steps."""
    return np.full((num_episodes, num_chunks(num_steps, replan_every)), steps, np.int32)


def episode_digest(records: Mapping[str, Any]) -> str:
    """A digest of what each episode was at reset (instruction, hand, goal, first
    proprioception): equal for two rollouts exactly when they ran the same episodes."""
    digest = hashlib.sha256()
    for name in ("instruction_id", "hand", "target_world"):
        digest.update(np.ascontiguousarray(np.asarray(records[name])).tobytes())
    digest.update(np.ascontiguousarray(np.asarray(records["states"])[:, 0]).tobytes())
    return digest.hexdigest()[:16]


def sweep_point(records: Mapping[str, Any], control_dt: float) -> dict[str, Any]:
    """One executor at one delay: the sweep's metrics of its rollout."""
    m = summarize_rollout(dict(records), control_dt)
    fell = np.asarray(records["fallen"]).any(axis=1)
    return {
        "successes": m["successes"],
        "success_rate": m["success_rate"],
        "success_ci95": m["success_ci95"],
        "time_to_success_mean_s": m["time_to_success_mean_s"],
        "time_to_success_median_s": m["time_to_success_s"],
        "action_jerk": m["action_jerk"],
        "falls": int(fell.sum()),
        "fall_rate": m["fall_rate"],
        "nonfinite_reset_rate": m["nonfinite_reset_rate"],
        "final_distance_m": m["final_distance_m"],
        "success_per_episode": m["success_per_episode"],
        "episode_digest": episode_digest(records),
    }


def run_delay_sweep(pipelines: Mapping[str, Pipeline], delays_ms: Sequence[float],
                    num_episodes: int, seed: int, num_steps: int, quiet: bool = False
                    ) -> dict[str, Any]:
    """Roll out every pipeline (one per executor, all on one task and System-1, built without
    a latency simulator) at every delay, on the episodes of `seed`; the sweep's record."""
    if not pipelines:
        raise DelaySweepError("--sweep-executors: no executor to sweep")
    first = next(iter(pipelines.values()))
    control_dt, replan_every = first.control_dt, first.executor.replan_every
    for name, pipeline in pipelines.items():
        if pipeline.executor.replan_every != replan_every or pipeline.task is not first.task:
            raise DelaySweepError(f"executor {name!r} does not share the sweep's task and "
                                  f"replan period ({replan_every})")
    steps = delay_steps_of(delays_ms, control_dt, replan_every)
    key = jax.random.PRNGKey(seed)
    results: dict[str, list[dict[str, Any]]] = {}
    compiled: dict[str, int | None] = {}
    for name, pipeline in pipelines.items():
        points = []
        for delay_ms, delay_steps in zip(delays_ms, steps, strict=True):
            table = constant_delay_table(delay_steps, num_episodes, num_steps, replan_every)
            start = time.perf_counter()
            records = jax.device_get(pipeline.rollout(key, num_episodes, num_steps,
                                                      delay_steps=table))
            wall = time.perf_counter() - start
            point = {"delay_ms": float(delay_ms), "delay_steps": int(delay_steps),
                     **sweep_point(records, control_dt), "wall_seconds": wall}
            points.append(point)
            if not quiet:
                lo, hi = point["success_ci95"]
                print(f"[psi0_jax.pipeline] sweep {name:>11} {delay_ms:6.0f} ms "
                      f"({delay_steps} steps): success {point['success_rate']:.1%} "
                      f"[{lo:.1%}, {hi:.1%}], falls {point['falls']}, {wall:.1f} s", flush=True)
        results[name] = points
        compiled[name] = pipeline.programs_compiled()
    digests = {point["episode_digest"] for points in results.values() for point in points}
    if len(digests) != 1:
        raise RuntimeError(f"the sweep's rollouts ran different episodes ({sorted(digests)}); "
                           "every executor and delay must share the seed's episodes")
    return {
        "seed": int(seed),
        "num_episodes": int(num_episodes),
        "num_steps": int(num_steps),
        "control_dt": float(control_dt),
        "replan_every": int(replan_every),
        "delays_ms": [float(d) for d in delays_ms],
        "delay_steps": steps,
        # A delay beyond replan_every - 1 steps is played as that many (one chunk in flight).
        "delay_clipped": [bool(float(ms) / (1000.0 * control_dt) > replan_every - 1 + 1e-6)
                          for ms in delays_ms],
        "executors": list(pipelines),
        "episodes": {"digest": digests.pop()},
        "results": results,
        "programs_compiled": compiled,
    }


def plot_sweep(sweep: Mapping[str, Any], path: str) -> str:
    """Success against delay, one line per executor, its Wilson band shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name, points in sweep["results"].items():
        delay = [p["delay_ms"] for p in points]
        line, = ax.plot(delay, [p["success_rate"] for p in points], marker="o", label=name)
        ax.fill_between(delay, [p["success_ci95"][0] for p in points],
                        [p["success_ci95"][1] for p in points], color=line.get_color(),
                        alpha=0.12)
    ax.set(xlabel="inference delay (ms)", ylabel="success rate", ylim=(-0.02, 1.02),
           title=f"{sweep.get('task', '')}: {sweep['num_episodes']} episodes, seed "
                 f"{sweep['seed']}, chunk {sweep.get('chunk_len', '?')}, replan every "
                 f"{sweep['replan_every']}")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def format_sweep(sweep: Mapping[str, Any]) -> str:
    """The sweep's success table, executors by delay, for the terminal."""
    delays = sweep["delays_ms"]
    header = f"{'executor':>11} " + " ".join(f"{d:>7.0f}" for d in delays) + "  ms"
    rows = [f"{name:>11} " + " ".join(f"{p['success_rate']:>7.1%}" for p in points)
            for name, points in sweep["results"].items()]
    steps = f"{'(steps)':>11} " + " ".join(f"{s:>7d}" for s in sweep["delay_steps"])
    notes = [f"  {name}: {why}" for name, why in sweep.get("skipped", {}).items()]
    return "\n".join([header, steps, *rows, *notes])


def write_sweep(sweep: Mapping[str, Any], out_dir: str) -> list[str]:
    """delay_sweep.json and delay_sweep.png into `out_dir`; the paths written."""
    os.makedirs(out_dir, exist_ok=True)
    json_path = os.path.join(out_dir, SWEEP_FILE)
    with open(json_path, "w") as f:
        json.dump(sweep, f, indent=2)
    return [json_path, plot_sweep(sweep, os.path.join(out_dir, SWEEP_PLOT))]
