"""System-0's PPO run: `python -m psi0_jax.system0.train --config NAME [overrides]` (`make rl`).

The program is `psi0_jax.system0.ppo`'s jitted update chunk (`updates_per_call` updates, state
donated); this module is the thin host loop around it:

- refuses to reuse an occupied run directory unless `--overwrite` (wipe) or `--resume` (continue
  from the newest checkpoint, bit-for-bit the run that would have happened without the stop:
  the train state carries the worlds and the run key, and update k draws from fold_in(key, k);
  loss weights, discounting and step size changed on the command line apply from there on);
- `--init-from RUN` warm-starts a new run from RUN's learner (actor, critic, observation
  statistics; `checkpoint.warm_start`) with its own optimiser, schedule and worlds;
- after every chunk, checks loss and gradient norm and stops on a non-finite value, naming the
  update, *before* anything from that chunk is saved, so the last checkpoint stays good;
- writes metrics (JSONL + TensorBoard, `reward/<name>` terms included) every `log_every`
  updates, orbax checkpoints every `checkpoint_every` (see `psi0_jax.system0.checkpoint`), and a
  reward curve (return and episode length vs env steps and vs wall-clock seconds) at the end;
- then evaluates the saved policy, loaded back from the checkpoint directory alone, and renders
  one rollout (`psi0_jax.system0.evaluate`), on the full model for a run trained with welded
  fingers (`g1.robot.lock_fingers`).

With `--ppo.num-devices N` the worlds are split over N local devices (`psi0_jax.system0.ppo`); the
checkpoints hold whole arrays, so a run resumes on any device count its config allows.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np
from brax.envs.base import Env

from psi0_jax.configs.base import ConfigError
from psi0_jax.configs.rl import RL_CONFIGS, RLConfig
from psi0_jax.envs.wrappers import WORLD_MODEL, carries_world_models
from psi0_jax.runs import distributed
from psi0_jax.runs.checkpoints import Checkpointer, CheckpointError
from psi0_jax.runs.cli import config_from_cli, run_main, use_compilation_cache
from psi0_jax.runs.loop import LoopPlan, run_host_loop
from psi0_jax.runs.metrics import MetricsWriter, read_metrics
from psi0_jax.runs.run_dir import NonFiniteError, RunDirExistsError, prepare_run_dir
from psi0_jax.system0 import checkpoint as rl_checkpoint
from psi0_jax.system0 import ppo
from psi0_jax.system0.environments import make_env, make_randomization
from psi0_jax.system0.evaluate import evaluate_run, evaluation_model

# Metrics whose window value is a per-episode average, weighted by how many episodes finished.
_EPISODE_KEYS = ("episode/return", "episode/length", "episode/truncated_fraction")
# What the non-finite guard watches: the learner's own numbers, not env diagnostics.
GUARDED_METRICS = ("loss/total", "loss/policy", "loss/value", "optim/grad_norm")


@dataclasses.dataclass(frozen=True)
class RLRunResult:
    run_dir: str
    checkpoint_dir: str
    metrics_path: str
    plot_path: str | None  # None where matplotlib is not installed
    final_update: int
    final_return: float  # mean return of the episodes that finished in the last log window
    eval_path: str | None  # eval.json, when evaluation ran
    video_path: str | None  # rollout.mp4, when rendering ran


# ----------------------------------------------------------------------------------------------
# Building blocks
# ----------------------------------------------------------------------------------------------


def first_nonfinite_update(metrics: dict[str, np.ndarray]) -> int | None:
    """Index (into the chunk's leading axis) of the first update whose guarded metrics are not
    all finite, or None."""
    bad = np.zeros_like(np.asarray(metrics["loss/total"]), dtype=bool)
    for name in GUARDED_METRICS:
        if name in metrics:
            bad |= ~np.isfinite(metrics[name])
    hits = np.flatnonzero(bad)
    return int(hits[0]) if hits.size else None


def summarize_window(records: list[dict[str, np.ndarray]]) -> dict[str, float]:
    """One log record from the per-update metrics of a window (each leaf [updates_per_call]).

    Per-episode metrics are weighted by the episodes that finished in each update (an update in
    which none finished reports NaN and carries no weight); counts are summed; the rest is the
    plain mean. Keys whose window holds no finished episode are left out of the record.
    """
    stacked = {name: np.concatenate([np.atleast_1d(r[name]) for r in records])
               for name in records[0]}
    counts = stacked["episode/count"]
    summary: dict[str, float] = {}
    for name, values in stacked.items():
        if name in _EPISODE_KEYS:
            weight = np.where(np.isfinite(values), counts, 0.0)
            if weight.sum() > 0:
                summary[name] = float(np.sum(np.nan_to_num(values) * weight) / weight.sum())
        elif name == "episode/count":
            summary[name] = float(values.sum())
        elif name == "env_steps":
            summary[name] = float(values[-1])
        else:
            summary[name] = float(np.mean(values))
    return summary


def plot_reward_curve(metrics_path: str, out_path: str) -> str | None:
    """Mean episode return (top) and length (bottom) against env steps and against wall-clock
    seconds: a policy that stops falling shows in the length first."""
    try:
        import matplotlib
    except ImportError:  # a bare accelerator image: metrics.jsonl holds the same curve
        print("[psi0_jax.system0] matplotlib missing: no reward_curve.png", flush=True)
        return None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = [r for r in read_metrics(metrics_path) if "episode/return" in r]
    fig, axes = plt.subplots(2, 2, figsize=(10, 6), sharex="col", sharey="row")
    for row, (metric, ylabel) in enumerate((("episode/return", "mean episode return"),
                                            ("episode/length", "mean episode length (steps)"))):
        values = np.array([r.get(metric, np.nan) for r in records])
        for col, (key, xlabel) in enumerate((("env_steps", "env steps"),
                                             ("time/wall_seconds", "wall-clock seconds"))):
            ax = axes[row, col]
            xs = np.array([r.get(key, np.nan) for r in records])
            ax.plot(xs, values, marker="." if len(records) < 30 else None)
            ax.grid(True, alpha=0.3)
            if row == 1:
                ax.set_xlabel(xlabel)
        axes[row, 0].set_ylabel(ylabel)
    if not records:
        axes[0, 0].set_title("no episode finished yet")
    fig.suptitle(os.path.basename(os.path.dirname(os.path.abspath(metrics_path))))
    fig.tight_layout()
    fig.savefig(out_path, dpi=120)
    plt.close(fig)
    return out_path


def _abstract_on_device(tree: Any, shardings: Any = None) -> Any:
    """ShapeDtypeStructs carrying a sharding each (orbax restores onto them): `shardings`, a
    tree like `tree`, or else the default device for every leaf."""
    if shardings is None:
        device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        shardings = jax.tree.map(lambda _: device, tree)
    return jax.tree.map(lambda leaf, sharding: jax.ShapeDtypeStruct(leaf.shape, leaf.dtype,
                                                                    sharding=sharding),
                        tree, shardings)


def resume_worlds(program: ppo.PPOProgram, init: Callable[[jax.Array], ppo.TrainState],
                  init_key: jax.Array, update: int) -> Any:
    """The worlds a run resumes into when its checkpoint holds the learner alone: new episodes,
    drawn from a key of their own, in the run's own randomised worlds (the models `init`
    draws from the run's key: the first run's, unless the randomisation settings changed), so
    a resumed run trains on the models an uninterrupted one would, from its first
    observation on."""
    worlds = init(jax.random.fold_in(init_key, update)).env_state
    if not carries_world_models(worlds):
        return worlds
    # `init` started these episodes in the models it drew for the fold-in key: start them
    # again in the run's, so the critic's first look at each world reads that world's model.
    models = init(init_key).env_state.info[WORLD_MODEL]
    return jax.jit(program.env.restart)(worlds.replace(info={**worlds.info, WORLD_MODEL: models}))


def _last_wall_seconds(metrics_path: str) -> float:
    if not os.path.exists(metrics_path):
        return 0.0
    records = read_metrics(metrics_path)
    return float(records[-1].get("time/wall_seconds", 0.0)) if records else 0.0


# ----------------------------------------------------------------------------------------------
# The run
# ----------------------------------------------------------------------------------------------


def train(config: RLConfig, env: Env | None = None) -> RLRunResult:
    """Run (or resume) one PPO training run and write its artefacts; `env` overrides the one the
    config names (tests inject faulty envs this way; the assets still record the config's)."""
    config.validate()  # before anything is allocated or written
    cfg = config.ppo
    num_devices = ppo.resolve_num_devices(cfg)  # num_devices = 0 is only checkable here
    run_dir = prepare_run_dir(config.resolved_run_dir, config.overwrite, config.resume)
    env = make_env(config) if env is None else env
    assets = rl_checkpoint.make_assets(config, env)
    ckpt = Checkpointer(os.path.join(run_dir, "checkpoints"), config.keep_checkpoints)

    program = ppo.make_program(env, cfg, make_randomization(config))
    init = jax.jit(program.init)
    init_key = jax.random.PRNGKey(config.seed)
    if config.resume:
        saved = ckpt.restore_assets()
        rl_checkpoint.check_resume_compatible(saved, assets, ckpt.directory)
        # The checkpoint holds whole arrays, so it restores onto this run's layout (worlds
        # split over the mesh, or one device) whatever the device count of the saving run.
        abstract = jax.eval_shape(init, init_key)
        abstract = _abstract_on_device(abstract, program.state_shardings(abstract))
        fresh_worlds = lambda: resume_worlds(program, init, init_key, saved["update"])
        state: ppo.TrainState = rl_checkpoint.restore_train_state(
            ckpt, abstract, fresh_worlds=fresh_worlds, assets=saved,
            models_changed=rl_checkpoint.model_draw_changes(saved, assets))
        # This run's config, not the checkpoint's, sets the traced hyperparameters: a resume
        # may change loss weights, discounting and (except under the adaptive schedule, whose
        # step size is optimiser state) the learning rate.
        state = state.replace(hparams=jax.device_put(
            ppo.PPOHParams.from_config(cfg), jax.tree.map(lambda x: x.sharding, state.hparams)))
    else:
        state = init(init_key)
        if config.init_from:
            state = rl_checkpoint.warm_start(state, config.init_from, assets)
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump(assets["config"], f, indent=2, sort_keys=True)

    start = int(state.update_step)
    writer = MetricsWriter(run_dir, resume_step=start if config.resume else None,
                           tensorboard=config.tensorboard)
    wall_offset = _last_wall_seconds(writer.path) if config.resume else 0.0
    steps: dict[int, Callable] = {}  # chunk length -> jitted update chunk (a remainder compiles once)

    def step_fn(length: int) -> Callable:
        if length not in steps:
            steps[length] = jax.jit(lambda s: program.run(s, length), donate_argnums=0)
        return steps[length]

    def save(update: int, train_state: ppo.TrainState) -> None:
        rl_checkpoint.save_checkpoint(
            ckpt, update, train_state, program.policy_params(train_state),
            {**assets, "update": update, "env_steps": update * cfg.env_steps_per_update},
            with_worlds=config.checkpoint_worlds)

    devices = "" if num_devices == 1 else f" over {num_devices} devices"
    print(f"[psi0_jax.system0] {config.name}: env {config.env_name}, {cfg.num_envs} worlds{devices} "
          f"x {cfg.unroll_length} steps, updates {start}->{cfg.num_updates}, run dir {run_dir}",
          flush=True)
    last_return = math.nan
    done = start

    def advance(length: int) -> dict[str, np.ndarray]:
        nonlocal state, done
        state, metrics = step_fn(length)(state)
        host = ppo.metrics_to_numpy(metrics)  # waits for the chunk
        bad = first_nonfinite_update(host)
        if bad is not None:
            last = ckpt.latest_step()
            raise NonFiniteError(
                f"non-finite loss or gradient norm at update {done + bad + 1}; stopped "
                f"without saving it. Last good checkpoint: "
                f"{'none' if last is None else f'update {last}'} in {ckpt.directory}")
        done += length
        return host

    def log(update: int, window: list[dict[str, np.ndarray]], seconds: float) -> None:
        nonlocal last_return
        record = summarize_window(window)
        updates_in_window = sum(len(r["loss/total"]) for r in window)
        record["time/wall_seconds"] = wall_offset + time.perf_counter() - run_start
        # Includes compilation in the first window; later windows are steady state.
        record["time/env_steps_per_second"] = (
            updates_in_window * cfg.env_steps_per_update / seconds)
        writer.write(update, record)
        last_return = record.get("episode/return", last_return)
        shown = "n/a" if math.isnan(last_return) else f"{last_return:.3f}"
        print(f"[psi0_jax.system0] update {update}/{cfg.num_updates}  env steps "
              f"{int(record['env_steps']):,}  return {shown}  loss "
              f"{record['loss/total']:.4f}  {record['time/env_steps_per_second']:,.0f} "
              "steps/s", flush=True)

    # A wall-clock budget ends the run at a chunk boundary, saved and evaluated like a finished
    # one (and resumable with --resume).
    plan = LoopPlan(start=start, total=cfg.num_updates, log_every=config.log_every,
                    checkpoint_every=config.checkpoint_every,
                    steps_per_call=config.updates_per_call, time_limit_s=config.time_limit_s)
    run_start = time.perf_counter()
    try:
        end = run_host_loop(plan, advance, log, lambda update: save(update, state))
    finally:
        writer.close()
        ckpt.close()
    if end.out_of_time:
        print(f"[psi0_jax.system0] time limit {config.time_limit_s:g} s reached at update "
              f"{done}/{cfg.num_updates}; resume with --resume", flush=True)

    plot_path = plot_reward_curve(writer.path, os.path.join(run_dir, "reward_curve.png"))
    with open(os.path.join(run_dir, "summary.json"), "w") as f:
        json.dump({"final_update": done, "num_updates": cfg.num_updates,
                   "env_steps": done * cfg.env_steps_per_update,
                   "wall_seconds": _last_wall_seconds(writer.path),
                   "final_return": None if math.isnan(last_return) else last_return}, f, indent=2)

    eval_path = video_path = None
    if config.evaluation.at_end:
        # The training env, unless the evaluation runs on another model (welded fingers).
        same_model = evaluation_model(config) == config
        eval_path, video_path = evaluate_run(run_dir, env=env if same_model else None)
    return RLRunResult(run_dir, ckpt.directory, writer.path, plot_path, done, last_return,
                       eval_path, video_path)


def main(argv: list[str] | None = None) -> None:
    distributed.initialize_from_env()  # before any other JAX call; a no-op on one process
    config = config_from_cli(RL_CONFIGS, "debug", argv, prog="python -m psi0_jax.system0.train")
    use_compilation_cache()
    if jax.process_count() > 1:
        # The PPO program splits its worlds over this process's devices only (--ppo.num-devices);
        # several processes would each run the whole job into the same run directory.
        raise SystemExit(
            f"error: System-0 PPO trains in one process, but {jax.process_count()} joined "
            f"(unset {', '.join(distributed.ENV_VARS)})"
        )
    try:
        result = train(config)
    except (ConfigError, RunDirExistsError, CheckpointError, NonFiniteError) as error:
        # Expected failures get one clear line, not a traceback.
        raise SystemExit(f"error: {error}") from None
    print(f"[psi0_jax.system0] done: update {result.final_update}, return {result.final_return:.3f}")
    print(f"  checkpoints:  {result.checkpoint_dir}")
    print(f"  metrics:      {result.metrics_path}")
    print(f"  reward curve: {result.plot_path}")
    if result.eval_path:
        print(f"  evaluation:   {result.eval_path}")
    if result.video_path:
        print(f"  video:        {result.video_path}")


if __name__ == "__main__":
    run_main(main)
