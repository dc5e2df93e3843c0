"""`make demo`: every stage of the system, small enough for a 2-core CPU, in one command.

1. System-0: PPO on the MJX G1 locomotion task at tiny scale (`make rl CONFIG=debug`), leaving
   a checkpoint, metrics, an evaluation and a video;
2. System-1 task-space pretraining: a synthetic EgoDex-format dataset (HDF5, ARKit joint names,
   task text) and flow-matching training of the MM-DiT action expert, then held-out chunks
   sampled from the checkpoint reloaded from disk, against a hold-still baseline;
3. demonstrations: the scripted whole-body expert reaches and touches targets in MJX, one jitted
   rollout of many episodes, written as a LeRobot dataset (g1_36 layout, 30 Hz);
4. post-training: the pretrained checkpoint switched to the g1_36 action layout and trained on
   those demonstrations (chunk 16, constant learning rate);
5. fine-tuning from the post-trained checkpoint (chunk 30, cosine);
6. the three tiers in closed loop on the 43-DoF G1: the fine-tuned System-1 sends the 28
   upper-body targets and the 8 commands, the shipped walking System-0 (`g1_walk`, trained on
   a GPU; `--system0 trained` takes stage 1's tiny policy instead) turns the commands into leg
   and waist targets, over seeded parallel episodes; and the same System-1 with the scripted
   stance holding the legs, which separates what System-1 learnt from what System-0 does.
   Each writes metrics.json (success rate with a confidence interval, falls, tracking, jerk),
   a plot and an MP4.

    python -m psi0_jax.pipeline.demo                          # everything (how long: docs/benchmarks.md)
    python -m psi0_jax.pipeline.demo --stages pretrain        # one stage; later stages reuse earlier dirs
    python -m psi0_jax.pipeline.demo --root /tmp/demo         # every run directory under another root

Every stage replaces its own run directory, so the demo can be re-run. The full-scale versions
of the same stages are the configs `g1_locomotion` (RL), `pretrain_egodex`, `posttrain_g1` and
`finetune_g1`, with the task config `reach` for the demonstrations (README).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from typing import Any

import jax
import numpy as np

from psi0_jax.configs.registry import TRAIN_CONFIGS
from psi0_jax.configs.rl import get_rl_config
from psi0_jax.configs.system1 import TrainConfig
from psi0_jax.configs.tasks import get_task_config
from psi0_jax.data.layouts import EGODEX48, FINGERTIPS, HANDS
from psi0_jax.pipeline.evaluate import evaluate_lower_bodies
from psi0_jax.pipeline.executors import EXECUTORS
from psi0_jax.pipeline.record_demos import record_dataset
from psi0_jax.runs.checkpoints import CheckpointError
from psi0_jax.runs.cli import run_main, use_compilation_cache
from psi0_jax.system0.checkpoint import DEFAULT_POLICY, policy_path
from psi0_jax.system0.train import train as train_rl
from psi0_jax.system1.inference import LoadedExpert, load_action_expert
from psi0_jax.system1.trainer import build_dataset, train

TRAINED_SYSTEM0 = "trained"  # `--system0` for stage 1's own policy
STAGES = ("system0", "pretrain", "demos", "posttrain", "finetune", "closed_loop")


@dataclasses.dataclass(frozen=True)
class DemoPlan:
    """What each stage runs and where it writes (run directories under `root`)."""

    root: str = "runs"  # parent of every stage's run directory
    stages: tuple[str, ...] = STAGES  # stages to run, in the order of STAGES
    rl_config: str = "debug"  # System-0 PPO config (psi0_jax.configs.rl)
    rl_updates: int = 0  # PPO updates; 0 = the config's
    pretrain_config: str = "demo"  # task-space pretraining config
    task: str = "debug"  # reach task config for demonstrations and the closed loop
    demo_episodes: int = 96  # expert episodes recorded (the successful ones are kept)
    # Worlds per jitted recording rollout. Small on purpose: XLA's CPU runtime has been seen to
    # stall on 2 cores with 32 or more G1 worlds in one MJX rollout.
    demo_batch: int = 16
    posttrain_config: str = "demo_posttrain"
    finetune_config: str = "demo_finetune"
    train_steps: int = 0  # steps of every System-1 stage; 0 = each config's own
    eval_episodes: int = 16  # closed-loop episodes per evaluation
    # Chunk execution in the closed loop (pipeline.executors). Real-time chunking by default:
    # fresh chunks sampled every few steps disagree with each other (each starts from its own
    # noise), and inpainting the rows already committed keeps consecutive chunks consistent.
    executor: str = "rtc"
    replan_every: int = 10  # control steps between System-1 samples
    delay: int = 3  # modelled inference latency (control steps) for async / rtc
    compare_sync: bool = False  # also evaluate the stance with the synchronous executor
    # The closed loop's System-0: a shipped policy's name or a run/export directory, or
    # "trained" for the tiny policy stage 1 trained (which shows the stage, not a gait).
    system0: str = DEFAULT_POLICY
    tensorboard: bool = True

    def run_dir(self, stage: str) -> str:
        names = {"system0": "demo_system0", "pretrain": "demo", "demos": "demo_data/demo",
                 "posttrain": "demo_posttrain", "finetune": "demo_finetune"}
        return os.path.join(self.root, names[stage])

    def validate(self) -> None:
        unknown = [s for s in self.stages if s not in STAGES]
        if unknown:
            raise ValueError(f"--stages: unknown stage(s) {unknown}; expected some of {STAGES}")
        for name in ("demo_episodes", "demo_batch", "eval_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')}: must be >= 1")
        # The closed loop would refuse these only after every stage has trained.
        if "closed_loop" in self.stages and self.system0 != TRAINED_SYSTEM0:
            try:
                policy_path(self.system0)
            except CheckpointError as error:
                raise ValueError(f"--system0: {error}") from None
        if (self.executor == "rtc_trained" and "closed_loop" in self.stages
                and not TRAIN_CONFIGS.get(self.finetune_config).flow.training_rtc):
            raise ValueError(f"--executor rtc_trained needs a System-1 trained with "
                             f"flow.training_rtc; --finetune-config {self.finetune_config!r} "
                             "trains without it")


# ----------------------------------------------------------------------------------------------
# Stage 1: System-0
# ----------------------------------------------------------------------------------------------


def run_system0(plan: DemoPlan) -> dict[str, Any]:
    config = get_rl_config(plan.rl_config)
    ppo = config.ppo if not plan.rl_updates else dataclasses.replace(
        config.ppo, num_updates=plan.rl_updates)
    config = dataclasses.replace(config, ppo=ppo, run_dir=plan.run_dir("system0"),
                                 overwrite=True, tensorboard=plan.tensorboard)
    result = train_rl(config)
    evaluation = json.load(open(result.eval_path)) if result.eval_path else {}
    return {"run_dir": result.run_dir, "final_update": result.final_update,
            "train_return": result.final_return,
            "eval_fall_rate": evaluation.get("episode/fall_rate"),
            "eval_vx_error": evaluation.get("tracking_error/vx"),
            "video": result.video_path, "reward_curve": result.plot_path}


# ----------------------------------------------------------------------------------------------
# Stage 2: task-space pretraining
# ----------------------------------------------------------------------------------------------


def chunk_errors(loaded: LoadedExpert, batch: dict[str, np.ndarray], key: jax.Array,
                 num_samples: int = 8) -> dict:
    """Mean Euclidean errors (cm) of one sampled chunk, of the mean of `num_samples` chunks (an
    estimate of the conditional mean, which minimises squared error), and of holding still."""
    observation = {k: batch[k] for k in ("context_tokens", "context_mask", "proprio")}
    samples = [loaded.act(observation, k) for k in jax.random.split(key, num_samples)]
    target = loaded.to_physical(batch["actions"])
    hold = np.broadcast_to(loaded.to_physical(batch["proprio"][:, None, :]), target.shape)

    def point_error(chunk, fields):
        errors = [np.linalg.norm(chunk[..., EGODEX48.slice(f)] - target[..., EGODEX48.slice(f)],
                                 axis=-1) for f in fields]
        return 100.0 * float(np.mean(errors))

    wrists = [f"{h}_wrist_pos" for h in HANDS]
    tips = [f"{h}_{t}_tip" for h in HANDS for t in FINGERTIPS]
    mean_sample = np.mean(samples, axis=0)
    return {
        "wrist_error_cm": point_error(samples[0], wrists),
        "fingertip_error_cm": point_error(samples[0], tips),
        f"mean_of_{num_samples}_wrist_error_cm": point_error(mean_sample, wrists),
        f"mean_of_{num_samples}_fingertip_error_cm": point_error(mean_sample, tips),
        "hold_still_wrist_error_cm": point_error(hold, wrists),
        "hold_still_fingertip_error_cm": point_error(hold, tips),
    }


def _system1_config(plan: DemoPlan, name: str, stage: str, **changes: Any) -> TrainConfig:
    config = TRAIN_CONFIGS.get(name)
    if plan.train_steps:
        every = max(1, plan.train_steps // 2)
        # A shortened run keeps the schedule's shape: warmup takes at most half of it.
        warmup = min(config.optim.warmup_steps, plan.train_steps // 2)
        changes.update(num_steps=plan.train_steps, checkpoint_every=every,
                       log_every=min(config.log_every, every),
                       optim=dataclasses.replace(config.optim, warmup_steps=warmup))
    return dataclasses.replace(config, run_dir=plan.run_dir(stage), overwrite=True,
                               tensorboard=plan.tensorboard, **changes)


def run_pretrain(plan: DemoPlan) -> dict[str, Any]:
    config = _system1_config(plan, plan.pretrain_config, "pretrain")
    result = train(config)
    loaded = load_action_expert(result.run_dir, expected_layout="egodex48")
    # Held-out episodes: the same generator with another seed, normalised with the checkpoint's
    # statistics (as a deployed model would be).
    heldout_config = dataclasses.replace(
        loaded.config, seed=loaded.config.seed + 1,
        data=dataclasses.replace(loaded.config.data, path=os.path.join(result.run_dir, "heldout"),
                                 num_synthetic_episodes=8),
    )
    dataset = build_dataset(heldout_config, result.run_dir, loaded.state_stats,
                            loaded.action_stats)
    batch = next(dataset.batches(64, seed=12345))
    errors = chunk_errors(loaded, batch, jax.random.key(7))
    eval_path = os.path.join(result.run_dir, "eval.json")
    with open(eval_path, "w") as f:
        json.dump({"step": loaded.step, "num_heldout_chunks": 64, **errors}, f, indent=2)
    print(f"[demo] held-out chunks ({loaded.config.flow.num_sample_steps} Euler steps): wrist "
          f"error {errors['wrist_error_cm']:.2f} cm, fingertips {errors['fingertip_error_cm']:.2f}"
          f" cm; mean of 8 samples {errors['mean_of_8_wrist_error_cm']:.2f} / "
          f"{errors['mean_of_8_fingertip_error_cm']:.2f} cm; holding still "
          f"{errors['hold_still_wrist_error_cm']:.2f} / "
          f"{errors['hold_still_fingertip_error_cm']:.2f} cm", flush=True)
    return {"run_dir": result.run_dir, "final_loss": result.final_loss,
            "final_step": result.final_step, "checkpoint": result.checkpoint_dir,
            "metrics": result.metrics_path, "loss_plot": result.plot_path, "eval": eval_path,
            **errors}


# ----------------------------------------------------------------------------------------------
# Stages 3-5: demonstrations, post-training, fine-tuning
# ----------------------------------------------------------------------------------------------


def run_demos(plan: DemoPlan, task_config_entry: Any) -> dict[str, Any]:
    config = dataclasses.replace(task_config_entry, recording=dataclasses.replace(
        task_config_entry.recording, num_episodes=plan.demo_episodes))
    result = record_dataset(config, plan.run_dir("demos"), seed=0, overwrite=True,
                            batch_episodes=plan.demo_batch)
    print(f"[demo] expert success {result.success_rate:.1%} of {result.num_recorded} episodes; "
          f"{result.num_kept} kept ({result.frames} frames) -> {result.root}", flush=True)
    return dataclasses.asdict(result)


def run_joint_space(plan: DemoPlan, stage: str, init_from: str) -> dict[str, Any]:
    name = plan.posttrain_config if stage == "posttrain" else plan.finetune_config
    base = TRAIN_CONFIGS.get(name)
    if not os.path.isdir(init_from):
        # Running a later stage alone (--stages finetune) trains it from scratch: the ablation.
        print(f"[demo] {stage}: no earlier run at {init_from}; training from scratch", flush=True)
        init_from = ""
    config = _system1_config(
        plan, name, stage, init_from=init_from,
        data=dataclasses.replace(base.data, source="lerobot", path=plan.run_dir("demos")))
    result = train(config)
    return {"run_dir": result.run_dir, "final_loss": result.final_loss,
            "final_step": result.final_step, "init_from": init_from,
            "loss_plot": result.plot_path}


# ----------------------------------------------------------------------------------------------
# Stage 6: closed loop
# ----------------------------------------------------------------------------------------------


def run_closed_loop(plan: DemoPlan) -> dict[str, Any]:
    system1 = plan.run_dir("finetune")
    # The three tiers and the scripted stance on the same episodes, in one compiled program.
    system0 = plan.run_dir("system0") if plan.system0 == TRAINED_SYSTEM0 else plan.system0
    modes = [("three_tiers", system0), ("stance", None)]
    if plan.system0 == TRAINED_SYSTEM0 and not os.path.isdir(system0):
        print(f"[demo] closed loop: no System-0 run at {system0}; evaluating with the scripted "
              "stance only", flush=True)
        modes = modes[1:]
    runs = [(modes, plan.executor)]
    if plan.compare_sync:
        runs.append(([("stance_sync", None)], "sync"))
    evaluations: dict[str, Any] = {}
    for run_modes, executor in runs:
        out_dirs = [os.path.join(system1, "eval_pipeline", f"{plan.task}_{label}")
                    for label, _ in run_modes]
        results = evaluate_lower_bodies(
            system1, [system0 for _, system0 in run_modes], out_dirs, plan.task,
            plan.eval_episodes, seed=0, replan_every=plan.replan_every, executor=executor,
            delay=None if executor == "sync" else plan.delay)
        for (label, _), out_dir, metrics in zip(run_modes, out_dirs, results, strict=True):
            evaluations[label] = {"out_dir": out_dir, "success_rate": metrics["success_rate"],
                                  "success_ci95": metrics["success_ci95"],
                                  "fall_rate": metrics["fall_rate"],
                                  "min_distance_m": metrics["min_distance_m"],
                                  "executor": executor}
    return {"evaluations": evaluations}


# ----------------------------------------------------------------------------------------------
# The demo
# ----------------------------------------------------------------------------------------------


def run(plan: DemoPlan) -> dict[str, Any]:
    plan.validate()
    task_entry = get_task_config(plan.task)
    stages = [s for s in STAGES if s in plan.stages]
    results: dict[str, Any] = {}
    for number, stage in enumerate(stages, start=1):
        print(f"\n[demo] stage {number}/{len(stages)}: {stage}", flush=True)
        start = time.perf_counter()
        if stage == "system0":
            results[stage] = run_system0(plan)
        elif stage == "pretrain":
            results[stage] = run_pretrain(plan)
        elif stage == "demos":
            results[stage] = run_demos(plan, task_entry)
        elif stage == "posttrain":
            results[stage] = run_joint_space(plan, "posttrain", plan.run_dir("pretrain"))
        elif stage == "finetune":
            results[stage] = run_joint_space(plan, "finetune", plan.run_dir("posttrain"))
        else:
            results[stage] = run_closed_loop(plan)
        results[stage]["seconds"] = time.perf_counter() - start
    os.makedirs(plan.root, exist_ok=True)
    summary_path = os.path.join(plan.root, "demo_summary.json")
    with open(summary_path, "w") as f:
        json.dump({"plan": dataclasses.asdict(plan), "stages": results}, f, indent=2,
                  default=float)
    print_summary(results, summary_path)
    return results


def _fmt(value: Any, spec: str = ".3f") -> str:
    return "n/a" if value is None else format(value, spec)


def print_summary(results: dict[str, Any], summary_path: str) -> None:
    lines = ["", "[demo] done"]
    if "system0" in results:
        r = results["system0"]
        lines.append(f"  System-0 PPO      update {r['final_update']}, eval fall rate "
                     f"{_fmt(r['eval_fall_rate'], '.2f')}, vx error {_fmt(r['eval_vx_error'])} "
                     f"m/s  -> {r['run_dir']}")
    if "pretrain" in results:
        r = results["pretrain"]
        lines.append(f"  pretraining       loss {r['final_loss']:.4f}, held-out wrist "
                     f"{r['wrist_error_cm']:.2f} cm (hold still {r['hold_still_wrist_error_cm']:.2f}"
                     f")  -> {r['run_dir']}")
    if "demos" in results:
        r = results["demos"]
        lines.append(f"  demonstrations    expert success {r['success_rate']:.1%}, "
                     f"{r['num_kept']} episodes  -> {r['root']}")
    for stage in ("posttrain", "finetune"):
        if stage in results:
            r = results[stage]
            lines.append(f"  {stage:<17} loss {r['final_loss']:.4f} at step {r['final_step']}  "
                         f"-> {r['run_dir']}")
    if "closed_loop" in results:
        for label, r in results["closed_loop"]["evaluations"].items():
            low, high = r["success_ci95"]
            lines.append(f"  closed loop ({label}, {r['executor']}) success {r['success_rate']:.1%} "
                         f"[{low:.0%}, {high:.0%}], falls {r['fall_rate']:.1%}, closest "
                         f"{r['min_distance_m']:.3f} m  -> {r['out_dir']}")
    total = sum(r.get("seconds", 0.0) for r in results.values())
    lines.append(f"  total {total / 60:.1f} min; summary -> {summary_path}")
    print("\n".join(lines), flush=True)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(prog="python -m psi0_jax.pipeline.demo", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    defaults = DemoPlan()
    parser.add_argument("--stages", default=",".join(STAGES),
                        help=f"comma-separated subset of {','.join(STAGES)}")
    parser.add_argument("--root", default=defaults.root)
    parser.add_argument("--rl-config", default=defaults.rl_config)
    parser.add_argument("--rl-updates", type=int, default=defaults.rl_updates)
    parser.add_argument("--pretrain-config", default=defaults.pretrain_config)
    parser.add_argument("--task", default=defaults.task)
    parser.add_argument("--demo-episodes", type=int, default=defaults.demo_episodes)
    parser.add_argument("--demo-batch", type=int, default=defaults.demo_batch,
                        help="worlds per recording rollout (small on CPU, thousands on a GPU)")
    parser.add_argument("--posttrain-config", default=defaults.posttrain_config)
    parser.add_argument("--finetune-config", default=defaults.finetune_config)
    parser.add_argument("--train-steps", type=int, default=defaults.train_steps,
                        help="steps of each System-1 stage (0 = each config's own)")
    parser.add_argument("--eval-episodes", type=int, default=defaults.eval_episodes)
    parser.add_argument("--executor", default=defaults.executor, choices=tuple(EXECUTORS))
    parser.add_argument("--replan-every", type=int, default=defaults.replan_every)
    parser.add_argument("--delay", type=int, default=defaults.delay)
    parser.add_argument("--compare-sync", action="store_true",
                        help="also evaluate the stance with the synchronous executor")
    parser.add_argument("--system0", default=defaults.system0,
                        help="the closed loop's System-0: a shipped policy's name, a run or "
                             f"export directory, or {TRAINED_SYSTEM0!r} for stage 1's tiny "
                             "policy")
    parser.add_argument("--no-tensorboard", action="store_true")
    args = parser.parse_args(argv)
    plan = DemoPlan(
        root=args.root, stages=tuple(s.strip() for s in args.stages.split(",") if s.strip()),
        rl_config=args.rl_config, rl_updates=args.rl_updates,
        pretrain_config=args.pretrain_config, task=args.task,
        demo_episodes=args.demo_episodes, demo_batch=args.demo_batch,
        posttrain_config=args.posttrain_config,
        finetune_config=args.finetune_config, train_steps=args.train_steps,
        eval_episodes=args.eval_episodes, executor=args.executor,
        replan_every=args.replan_every, delay=args.delay, compare_sync=args.compare_sync,
        system0=args.system0, tensorboard=not args.no_tensorboard)
    try:
        plan.validate()
    except ValueError as error:
        raise SystemExit(f"error: {error}") from None
    use_compilation_cache()
    return run(plan)


if __name__ == "__main__":
    run_main(main)
