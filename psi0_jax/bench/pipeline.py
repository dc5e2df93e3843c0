"""Closed-loop benchmark: the rollout of E parallel pipeline episodes (System-1 sampling
included) against the cost of System-0 alone, on the same device in the same run.

    python -m psi0_jax.bench.pipeline                          # GPU: reach, 1,024 x 90 steps, psi0
    python -m psi0_jax.bench.pipeline --episodes 4096 --steps 90 --replan-every 8
    python -m psi0_jax.bench --only pipeline --episodes 2 --steps 6   # CPU: debug task, tiny

Two jitted programs, each E episodes of T control steps (30 Hz) from the same seeded resets,
each recording the same per-step trajectory (proprioception, action, success, fall, distance,
episode 0's qpos), so that their difference is System-1 and its executor:

- system0_alone: `lax.scan` over steps of `vmap(task.step)`, with System-0 driving legs and
  waist at 50 Hz inside every step and a fixed g1_36 action (each episode's start pose of the
  upper body with stand-still commands: its reset `last_action`). This is the env + System-0.
- pipeline: `Pipeline(task_with_system0, system1, SynchronousExecutor(replan_every=k))
  .rollout(key, E, T)`, the closed loop `eval.pipeline` runs: every k
  steps (default chunk_len // 2) a chunk per episode from `ActionExpert.sample` (10 Euler steps
  by default) on the normalised proprioception and the instruction's System-2 tokens.

Control steps/s = E * T / (median call time). The first call of each program compiles; its time
is reported apart (`first_call_s`, and `compile_s` = first call - median call), the program is
then warmed up and timed over repeats, each ending in `block_until_ready`; `compiled_variants`
(1) shows no timed call compiled again. `device_peak_bytes` is the process's peak so far (GPU;
None on CPU): system0_alone runs first, so its row holds its own peak and the pipeline's the
larger of the two.

Throughput does not depend on weight values, so neither tier is trained:

- System-1 is a `LoadedExpert` built directly (no checkpoint) around a randomly initialised
  `ActionExpert` of the named MM-DiT preset (`--preset psi0` on GPU: ~500M parameters, bf16
  compute and bf16 inference params; `tiny` on CPU), with z-score statistics of mean 0 and std 1
  for the g1_36 state and action, the `text_projection` feature source and no scene token. Its
  final layer is zero-initialised (adaLN-Zero), so chunks equal their noise; the weights are
  still runtime inputs, so every matmul runs.
- System-0 is a randomly initialised actor of the PPO networks of `--system0-config` (the
  `g1_locomotion` RL config: 512-256-128 silu MLP), built from assets made by
  `rl.checkpoint.make_assets` for that config (as a checkpoint's would be, without writing one),
  rebuilt from those assets by `networks_from_assets` and plugged in through
  `make_system0_policy`, which checks them against the task.

An untrained System-0 lets the robot fall. MJX's programs have fixed shapes, and its solver
iterates until every world of the batch converges (at large E, practically always to the
iteration cap), so a fallen robot costs what a standing one does.

On a CPU with few cores keep E <= 4 (jaxlib's CPU Cholesky can deadlock with larger batches;
see `bench.system0`), or pin the process to one core.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from brax.training.acme import running_statistics

from psi0_jax.bench.common import device_name, print_table, time_calls, write_results
from psi0_jax.bench.system0 import device_peak_bytes
from psi0_jax.configs.rl import get_rl_config
from psi0_jax.configs.system1 import DataConfig, FlowConfig, TrainConfig
from psi0_jax.configs.tasks import get_task_config
from psi0_jax.data.layouts import G1_36, get_layout
from psi0_jax.data.normalize import NormStats
from psi0_jax.envs.tasks import (
    G1ManipulationTask,
    LowerBodyController,
    make_system0_policy,
    make_task,
)
from psi0_jax.pipeline.closed_loop import Pipeline
from psi0_jax.pipeline.executors import SynchronousExecutor
from psi0_jax.runs.cli import run_main
from psi0_jax.system0.checkpoint import make_assets, make_policy, networks_from_assets, obs_spec_from_shapes
from psi0_jax.system0.locomotion import G1LocomotionEnv
from psi0_jax.system1.action_expert import ActionExpert
from psi0_jax.system1.inference import LoadedExpert
from psi0_jax.system1.mmdit import count_params, get_model_preset
from psi0_jax.system2.text_features import make_feature_source

COLUMNS = ["bench", "task", "num_episodes", "num_steps", "preset", "replan_every", "euler_steps",
           "first_call_s", "compile_s", "call_s", "control_steps_per_s", "physics_steps_per_s",
           "device_peak_bytes"]


# ----------------------------------------------------------------------------------------------
# The two tiers, untrained
# ----------------------------------------------------------------------------------------------


def make_system0(task: G1ManipulationTask, rl_config_name: str = "g1_locomotion", seed: int = 0
                 ) -> tuple[LowerBodyController, dict[str, Any]]:
    """A randomly initialised System-0 actor as `task`'s lower-body controller, and its assets.

    The assets are what `rl.checkpoint.make_assets` writes into a checkpoint for the RL config
    (the G1 locomotion env built from it, observation shapes traced abstractly); the networks
    come back out of them as `restore_policy` rebuilds them, and `make_system0_policy` checks
    them against the task."""
    config = get_rl_config(rl_config_name)
    assets = make_assets(config, G1LocomotionEnv(config.g1))
    networks = networks_from_assets(assets, f"bench assets of RL config {rl_config_name!r}")
    obs_spec = obs_spec_from_shapes(assets["obs_shapes"])
    zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), obs_spec)
    params = networks.init(jax.random.PRNGKey(seed), zeros)
    stats = running_statistics.init_state(networks.normalizer_inputs(zeros))  # mean 0, std 1
    policy_params = networks.policy_params(params, stats)
    lower_body = make_system0_policy(task, make_policy(networks), policy_params, assets)
    return lower_body, assets


def identity_stats(layout: str = G1_36.name) -> NormStats:
    dim = get_layout(layout).dim
    return NormStats(mean=np.zeros(dim), std=np.ones(dim), q01=-np.ones(dim), q99=np.ones(dim),
                     layout=layout)


def make_system1(preset: str, chunk_len: int, num_context_tokens: int, euler_steps: int,
                 dtype: str, attention: str, seed: int = 0,
                 paired_streams: bool = False) -> LoadedExpert:
    """A randomly initialised g1_36 System-1 of MM-DiT `preset`, as `load_action_expert` would
    return it for a checkpoint of that shape (params cast to the compute `dtype`, as inference
    reads them, and converted to the sampling layout, paired streams or not)."""
    model = dataclasses.replace(get_model_preset(preset), dtype=dtype, attention_impl=attention,
                                paired_stream_sampling=paired_streams)
    config = TrainConfig(
        name=f"bench_pipeline_{preset}", model=model,
        flow=FlowConfig(num_sample_steps=euler_steps,
                        max_sample_steps=max(euler_steps, FlowConfig.max_sample_steps)),
        data=DataConfig(source="synthetic_g1", action_layout=G1_36.name, chunk_len=chunk_len,
                        synthetic_episode_len=max(chunk_len, DataConfig.synthetic_episode_len),
                        num_context_tokens=num_context_tokens, normalization="zscore"))
    config.validate()
    expert = ActionExpert(config.model, config.flow)
    params = jax.jit(lambda k: expert.init(k, chunk_len, config.data.model_context_tokens))(
        jax.random.PRNGKey(seed))
    params = jax.tree.map(lambda p: p.astype(jnp.dtype(dtype)), params)
    expert, params = expert.sampling_layout(params)
    features = make_feature_source(config.data.feature_source, num_context_tokens,
                                   model.context_dim, seed=seed)
    stats = identity_stats()
    return LoadedExpert(expert=expert, params=params, config=config, state_stats=stats,
                        action_stats=stats, layout=get_layout(G1_36.name), features=features,
                        step=0)


# ----------------------------------------------------------------------------------------------
# The two programs
# ----------------------------------------------------------------------------------------------


def make_system0_rollout(task: G1ManipulationTask):
    """The env + System-0 rollout: `Pipeline.rollout`'s program without System-1 (same resets,
    same records), each episode holding its reset action (start pose, stand-still commands)."""

    def rollout(key, num_episodes: int, num_steps: int) -> dict[str, Any]:
        episode_keys = jax.random.split(key, num_episodes)
        # The pipeline's split: the same reset key per episode, so the same episodes.
        reset_keys, _ = jax.vmap(lambda k: tuple(jax.random.split(k)))(episode_keys)
        start = jax.vmap(task.reset)(reset_keys)
        action = start.info["last_action"]
        step_task = jax.vmap(task.step)

        def control_step(state, _):
            after = step_task(state, action)
            record = {
                "states": state.obs["state"],
                "actions": action,
                "success": after.info["success"],
                "fallen": after.info["fallen"],
                "distance": after.metrics["distance"],
                "nonfinite": after.metrics["nonfinite_resets"] > 0,
                "next_states": after.obs["state"],
            }
            return after, (record, after.pipeline_state.qpos[0])

        _, (trajectory, qpos0) = jax.lax.scan(control_step, start, None, length=num_steps)
        trajectory = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), trajectory)
        return {**trajectory,
                "episode0_qpos": jnp.concatenate([start.pipeline_state.qpos[:1], qpos0])}

    return jax.jit(rollout, static_argnames=("num_episodes", "num_steps"))


def _cache_size(fn) -> int | None:
    size = getattr(fn, "_cache_size", None)
    return size() if callable(size) else None


def _timed_row(bench: str, fn, compiled, task_name: str, task: G1ManipulationTask,
               num_episodes: int, num_steps: int, warmup: int, repeats: int) -> dict[str, Any]:
    timing = time_calls(fn, warmup=warmup, repeats=repeats)
    control_steps = num_episodes * num_steps
    rate = control_steps / timing["median_s"]
    substeps = int(task.config.robot.n_substeps)
    return {
        "bench": bench, "task": task_name, "num_episodes": num_episodes, "num_steps": num_steps,
        "control_steps_per_call": control_steps, "control_dt": float(task.dt),
        "substeps": substeps, "system0_hz": int(task.config.system0_hz),
        "first_call_s": timing["first_call_s"],
        "compile_s": max(0.0, timing["first_call_s"] - timing["median_s"]),
        "call_s": timing["median_s"], "call_min_s": timing["min_s"],
        "call_max_s": timing["max_s"], "warmup": warmup, "repeats": repeats,
        "control_steps_per_s": rate, "physics_steps_per_s": rate * substeps,
        # 1 unless a call after the first compiled again.
        "compiled_variants": _cache_size(compiled),
        "device_peak_bytes": device_peak_bytes(),
    }


def bench_system0_alone(task: G1ManipulationTask, task_name: str, num_episodes: int,
                        num_steps: int, warmup: int, repeats: int, seed: int = 0
                        ) -> dict[str, Any]:
    """`task` must already hold its System-0 (`task.with_lower_body_policy`)."""
    rollout = make_system0_rollout(task)
    key = jax.random.PRNGKey(seed)
    row = _timed_row("system0_alone", lambda: rollout(key, num_episodes, num_steps), rollout,
                     task_name, task, num_episodes, num_steps, warmup, repeats)
    row["preset"] = None
    return row


def bench_pipeline(pipeline: Pipeline, task_name: str, num_episodes: int, num_steps: int,
                   warmup: int, repeats: int, seed: int = 0) -> dict[str, Any]:
    key = jax.random.PRNGKey(seed)
    row = _timed_row("pipeline", lambda: pipeline.rollout(key, num_episodes, num_steps),
                     getattr(pipeline, "_jitted_rollout", None), task_name, pipeline.task,
                     num_episodes, num_steps, warmup, repeats)
    system1 = pipeline.system1
    model = system1.expert.model_config
    replan_every = pipeline.executor.replan_every
    replans = math.ceil(num_steps / replan_every)
    row.update({
        "executor": type(pipeline.executor).__name__, "replan_every": replan_every,
        "chunk_len": system1.chunk_len, "euler_steps": pipeline.num_sample_steps,
        "replans_per_episode": replans,
        "system1_chunks_per_s": num_episodes * replans / row["call_s"],
        "num_params": count_params(system1.params),
        "param_dtype": str(jax.tree.leaves(system1.params)[0].dtype),
        "compute_dtype": model.dtype, "attention": model.attention_impl,
        "context_tokens": system1.config.data.model_context_tokens,
    })
    return row


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any] | None:
    """pipeline / system0_alone control steps/s (1 = System-1 is free), and where the extra
    time goes: per replan (one batched sample of E chunks) and per Euler step."""
    by_bench = {row["bench"]: row for row in rows}
    alone, loop = by_bench.get("system0_alone"), by_bench.get("pipeline")
    if alone is None or loop is None:
        return None
    extra_s = loop["call_s"] - alone["call_s"]
    replans = loop["replans_per_episode"]
    return {
        "device": device_name(),
        "num_episodes": loop["num_episodes"], "num_steps": loop["num_steps"],
        "system0_alone_control_steps_per_s": alone["control_steps_per_s"],
        "pipeline_control_steps_per_s": loop["control_steps_per_s"],
        "pipeline_over_system0_alone": loop["control_steps_per_s"] / alone["control_steps_per_s"],
        "system1_share_of_pipeline_time": extra_s / loop["call_s"],
        "system1_s_per_replan": extra_s / replans,
        "system1_s_per_euler_step": extra_s / (replans * loop["euler_steps"]),
    }


# ----------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> list[dict]:
    on_gpu = jax.default_backend() == "gpu"
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="reach" if on_gpu else "debug",
                        help="task config name (psi0_jax.configs.tasks: reach, debug, push, ...)")
    parser.add_argument("--episodes", type=int, default=1024 if on_gpu else 2,
                        help="parallel episodes (one world each)")
    parser.add_argument("--steps", type=int, default=None,
                        help="control steps per episode (default: the task's episode_length)")
    parser.add_argument("--preset", default="psi0" if on_gpu else "tiny",
                        help="System-1 MM-DiT preset")
    parser.add_argument("--chunk-len", type=int, default=30, help="System-1 chunk length H")
    parser.add_argument("--context-tokens", type=int, default=16,
                        help="System-2 tokens per instruction")
    parser.add_argument("--euler-steps", type=int, default=10, help="flow steps per sample")
    parser.add_argument("--replan-every", type=int, default=None,
                        help="control steps between samples (default: chunk_len // 2)")
    parser.add_argument("--dtype", default="bfloat16" if on_gpu else "float32",
                        help="System-1 compute dtype (and its inference params')")
    parser.add_argument("--attention", default="xla", choices=("xla", "cudnn"),
                        help="System-1 attention (xla: what the presets and checkpoints use)")
    parser.add_argument("--paired-streams", action="store_true",
                        help="System-1 samples with paired streams (model.paired_stream_sampling)")
    parser.add_argument("--system0-config", default="g1_locomotion",
                        help="RL config whose PPO networks System-0 has (psi0_jax.configs.rl)")
    parser.add_argument("--warmup", type=int, default=1, help="calls after the first, untimed")
    parser.add_argument("--repeats", type=int, default=3 if on_gpu else 2)
    parser.add_argument("--parts", default="system0_alone,pipeline",
                        help="which of system0_alone,pipeline to run")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="bench/results")
    parser.add_argument("--name", default="pipeline", help="results file stem")
    args = parser.parse_args(argv)
    parts = {p.strip() for p in args.parts.split(",") if p.strip()}
    if not parts or not parts <= {"system0_alone", "pipeline"}:
        parser.error(f"--parts takes system0_alone and/or pipeline, got {args.parts!r}")
    if args.episodes < 1 or (args.steps is not None and args.steps < 1):
        parser.error("--episodes and --steps must be >= 1")
    replan_every = max(1, args.chunk_len // 2) if args.replan_every is None else args.replan_every
    executor = SynchronousExecutor(replan_every=replan_every)
    executor.validate(args.chunk_len)  # before any model is built

    task_config = get_task_config(args.task).task
    num_steps = task_config.episode_length if args.steps is None else args.steps
    stance_task = make_task(task_config)
    system0, assets = make_system0(stance_task, args.system0_config, args.seed)
    task = stance_task.with_lower_body_policy(system0)
    print(f"[bench] pipeline on {device_name()}: task {args.task} "
          f"({task_config.robot.n_substeps} substeps per {1e3 * task.dt:.1f} ms control step), "
          f"{args.episodes} episodes x {num_steps} steps; System-0 {args.system0_config} "
          f"actor {list(assets['config']['ppo']['actor_hidden_sizes'])} (random init)",
          flush=True)

    rows: list[dict] = []

    def record(row):
        rows.append(row)
        print(f"[bench] {row['bench']}: {row['control_steps_per_s']:.4g} control steps/s "
              f"(call {row['call_s']:.3g} s, first call {row['first_call_s']:.1f} s)",
              flush=True)
        # Written after every row, so a run cut short still leaves what it measured.
        write_results(args.name, rows, args.out, summary=summarize(rows))

    if "system0_alone" in parts:
        record(bench_system0_alone(task, args.task, args.episodes, num_steps, args.warmup,
                                   args.repeats, args.seed))
    if "pipeline" in parts:
        system1 = make_system1(args.preset, args.chunk_len, args.context_tokens,
                               args.euler_steps, args.dtype, args.attention, args.seed,
                               paired_streams=args.paired_streams)
        pipeline = Pipeline(task, system1, executor)  # the task already holds System-0
        print(f"[bench] System-1 {args.preset}: {count_params(system1.params) / 1e6:.1f}M "
              f"params ({args.dtype}), chunk {args.chunk_len}, replan every {replan_every}, "
              f"{pipeline.num_sample_steps} Euler steps (random init)", flush=True)
        row = bench_pipeline(pipeline, args.task, args.episodes, num_steps, args.warmup,
                             args.repeats, args.seed)
        row["preset"] = args.preset
        row["paired_streams"] = args.paired_streams
        record(row)

    print_table(rows, COLUMNS)
    summary = summarize(rows)
    if summary is not None:
        print(f"[bench] pipeline / system0_alone: {summary['pipeline_over_system0_alone']:.3g}x "
              f"control steps/s; System-1 takes {summary['system1_share_of_pipeline_time']:.1%} "
              f"of the pipeline's time ({summary['system1_s_per_replan'] * 1e3:.3g} ms per "
              f"replan of {args.episodes} chunks)")
    path = write_results(args.name, rows, args.out, summary=summary)
    print(f"[bench] wrote {path}")
    return rows


if __name__ == "__main__":
    run_main(main)
