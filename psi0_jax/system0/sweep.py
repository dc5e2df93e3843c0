"""System-0 hyperparameter sweeps: `python -m psi0_jax.system0.sweep --config NAME` (`make rl-sweep`).

Every member of the grid (hyperparameter values x seeds, `psi0_jax.configs.sweep`) is a whole
PPO run, and all of them are ONE program: `jax.vmap` of `psi0_jax.system0.ppo.make_train`'s run over
the members' keys and hyperparameters, compiled once. On several devices the members are split
over them with `shard_map` (members never talk to each other, so nothing is communicated).
Member (point, seed s) computes what `make rl --seed s` with that point's values would (the
same keys, the same updates; tests/system0/test_sweep.py checks it against a standalone run).

The run directory gets
- `sweep.json`: the grid, each member's score (the episode-weighted mean return over the last
  `score_fraction` of its updates) and whether it went non-finite, each point's mean and
  standard deviation over seeds, the best point and member, and the wall-clock time;
- `curves.npz`: every logged metric of every member and update (arrays [members, updates]);
- `sweep.png`: mean return per grid point against env steps, with the seeds' range shaded;
- `best/`: the best member as an ordinary System-0 run directory (orbax checkpoint, assets,
  config.json), which `make eval-rl ARGS="--run-dir .../best"` and the pipeline load.

A member whose loss or gradient turns non-finite (a step size too large, say) is reported with
the update where it happened and ranked last; it does not stop the others, because finding such
values is what a sweep is for.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

from psi0_jax.configs.base import ConfigError, to_dict
from psi0_jax.configs.rl import RLConfig
from psi0_jax.configs.sweep import SWEEP_CONFIGS, SweepConfig
from psi0_jax.runs.checkpoints import Checkpointer
from psi0_jax.runs.cli import config_from_cli, run_main, use_compilation_cache
from psi0_jax.runs.run_dir import RunDirExistsError, prepare_run_dir
from psi0_jax.system0 import checkpoint as rl_checkpoint
from psi0_jax.system0 import ppo
from psi0_jax.system0.environments import make_env, make_randomization
from psi0_jax.system0.train import first_nonfinite_update, summarize_window

MEMBER_AXIS = "members"  # the device-mesh axis members are split over


@dataclasses.dataclass(frozen=True)
class Member:
    point: dict[str, float]  # the swept hyperparameters' values
    seed: int

    def rl_config(self, base: RLConfig) -> RLConfig:
        """The standalone run this member is."""
        return dataclasses.replace(base, seed=self.seed,
                                   ppo=dataclasses.replace(base.ppo, **self.point))


@dataclasses.dataclass(frozen=True)
class SweepResult:
    run_dir: str
    summary: dict[str, Any]  # what sweep.json holds
    metrics: dict[str, np.ndarray]  # every metric, [members, updates]


def members_of(config: SweepConfig) -> list[Member]:
    """Grid points in order, each repeated over the seeds (the seed varies fastest)."""
    return [Member(point, config.rl.seed + offset)
            for point in config.grid() for offset in range(config.seeds)]


def resolve_devices(config: SweepConfig) -> int:
    """`config.devices`, with 0 read as the most local devices that split the members evenly."""
    available = jax.local_device_count()
    if config.devices == 0:
        return max(d for d in range(1, available + 1) if config.num_members % d == 0)
    count = config.devices
    if count > available:
        raise ConfigError(f"config field 'devices': {count} requested, but this process sees "
                          f"{available} ({jax.default_backend()})")
    if config.num_members % count:
        raise ConfigError(f"config field 'devices': {config.num_members} members "
                          f"({len(config.grid())} points x {config.seeds} seeds) do not split "
                          f"evenly over {count} devices")
    return count


def member_score(metrics: dict[str, np.ndarray], fraction: float) -> float:
    """Episode-weighted mean return over the last `fraction` of one member's updates (NaN if no
    episode finished there)."""
    num_updates = len(metrics["loss/total"])
    tail = max(1, math.ceil(fraction * num_updates))
    window = {name: values[-tail:] for name, values in metrics.items()}
    return summarize_window([window]).get("episode/return", math.nan)


def _finite_or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None


def point_label(point: dict[str, float]) -> str:
    return ", ".join(f"{k}={v:g}" for k, v in point.items()) or "base"


def summarize(config: SweepConfig, members: list[Member], metrics: dict[str, np.ndarray],
              wall_seconds: float, num_devices: int = 1) -> dict[str, Any]:
    """sweep.json: members, points (mean and std over seeds), the best of each."""
    rows = []
    for index, member in enumerate(members):
        own = {name: values[index] for name, values in metrics.items()}
        bad = first_nonfinite_update(own)
        score = math.nan if bad is not None else member_score(own, config.score_fraction)
        rows.append({"index": index, "seed": member.seed, "point": member.point,
                     "score": _finite_or_none(score),
                     "nonfinite_at_update": None if bad is None else bad + 1})
    points = []
    for point in config.grid():
        scores = [r["score"] for r in rows if r["point"] == point]
        # A point with a diverged seed is not better than its worst seed: no mean.
        complete = None not in scores
        points.append({"point": point, "scores": scores,
                       "mean": float(np.mean(scores)) if complete else None,
                       "std": float(np.std(scores)) if complete else None})
    ranked_points = sorted(points, key=lambda p: -math.inf if p["mean"] is None else p["mean"],
                           reverse=True)
    ranked_members = sorted(rows, key=lambda r: -math.inf if r["score"] is None else r["score"],
                            reverse=True)
    cfg = config.rl.ppo
    return {
        "name": config.name,
        "swept_axes": list(config.swept_axes),
        "seeds": config.seeds,
        "num_members": len(members),
        "env_steps_per_member": cfg.num_updates * cfg.env_steps_per_update,
        "score": f"episode-weighted mean return over the last {config.score_fraction:g} of "
                 f"{cfg.num_updates} updates",
        "wall_seconds": wall_seconds,  # compile + every member's training, one program
        "devices": num_devices,
        "device_kind": jax.devices()[0].device_kind,
        "best_point": ranked_points[0],
        "best_member": ranked_members[0],
        "points": ranked_points,
        "members": rows,
        "config": to_dict(config),
    }


def make_sweep_train(config: SweepConfig, num_devices: int = 1):
    """Jitted `train(keys [M], hparams [M]) -> (TrainState [M], metrics [M, updates])`, with
    the members split over `num_devices` local devices (`resolve_devices(config)`)."""
    rl = config.rl
    env = make_env(rl)
    program = ppo.make_program(env, rl.ppo, make_randomization(rl))

    def train_one(key: jax.Array, hparams: ppo.PPOHParams):
        return program.run(program.init(key, hparams), rl.ppo.num_updates)

    train_all = jax.vmap(train_one)
    if num_devices > 1:
        mesh = Mesh(np.asarray(jax.local_devices()[:num_devices]), (MEMBER_AXIS,))
        split = PartitionSpec(MEMBER_AXIS)
        # Members share nothing, so no value is replicated and there is nothing to check.
        train_all = jax.shard_map(train_all, mesh=mesh, in_specs=(split, split),
                                  out_specs=split, check_vma=False)
    return env, program, jax.jit(train_all)


def member_hparams(config: SweepConfig, members: list[Member]) -> ppo.PPOHParams:
    """The stacked hyperparameters, one row per member."""
    values = {axis: [m.point[axis] for m in members] for axis in config.swept_axes}
    # Seeds only: every member keeps the base values (sweep_hparams needs one field listed).
    values = values or {"learning_rate": [config.rl.ppo.learning_rate] * len(members)}
    return ppo.sweep_hparams(config.rl.ppo, **values)


def save_member(run_dir: str, config: SweepConfig, member: Member, env: Any,
                program: ppo.PPOProgram, state: ppo.TrainState) -> str:
    """One member as a System-0 run directory (what `make rl` would have left, minus metrics)."""
    rl = dataclasses.replace(member.rl_config(config.rl), run_dir=run_dir)
    os.makedirs(run_dir, exist_ok=True)
    assets = rl_checkpoint.make_assets(rl, env)
    update = rl.ppo.num_updates
    ckpt = Checkpointer(os.path.join(run_dir, "checkpoints"), rl.keep_checkpoints)
    try:
        rl_checkpoint.save_checkpoint(
            ckpt, update, state, program.policy_params(state),
            {**assets, "update": update, "env_steps": update * rl.ppo.env_steps_per_update})
    finally:
        ckpt.close()
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump(assets["config"], f, indent=2, sort_keys=True)
    return run_dir


def plot_sweep(summary: dict[str, Any], metrics: dict[str, np.ndarray], out_path: str
               ) -> str | None:
    try:
        import matplotlib
    except ImportError:
        return None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    returns = metrics["episode/return"]  # NaN where no episode finished in an update
    steps = metrics["env_steps"][0]
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for point in summary["points"]:
        rows = [r["index"] for r in summary["members"] if r["point"] == point["point"]]
        curves = returns[rows]
        with warnings.catch_warnings():  # updates where no member finished an episode: gaps
            warnings.simplefilter("ignore", RuntimeWarning)
            mean, low, high = (np.nanmean(curves, axis=0), np.nanmin(curves, axis=0),
                               np.nanmax(curves, axis=0))
        label = point_label(point["point"])
        shown = np.isfinite(mean)  # drawn through the gaps
        (line,) = ax.plot(steps[shown], mean[shown], label=label)
        if len(rows) > 1:
            ax.fill_between(steps[shown], low[shown], high[shown], color=line.get_color(),
                            alpha=0.2, linewidth=0)
    ax.set_xlabel("env steps per member")
    ax.set_ylabel("mean episode return")
    ax.set_title(f"{summary['name']}: {summary['seeds']} seeds per point (range shaded)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_path, dpi=120)
    plt.close(fig)
    return out_path


def run_sweep(config: SweepConfig) -> SweepResult:
    config.validate()  # before anything is allocated or written
    num_devices = resolve_devices(config)
    run_dir = prepare_run_dir(config.resolved_run_dir, config.overwrite, resume=False)
    members = members_of(config)
    env, program, train = make_sweep_train(config, num_devices)
    keys = jnp.stack([jax.random.PRNGKey(m.seed) for m in members])
    hparams = member_hparams(config, members)
    print(f"[psi0_jax.system0.sweep] {config.name}: {len(members)} members "
          f"({len(config.grid())} points x {config.seeds} seeds), "
          f"{config.rl.ppo.num_envs} worlds x {config.rl.ppo.num_updates} updates each, "
          f"one program; run dir {run_dir}", flush=True)
    start = time.perf_counter()
    state, device_metrics = train(keys, hparams)
    metrics = ppo.metrics_to_numpy(device_metrics)  # waits for the program
    wall_seconds = time.perf_counter() - start

    summary = summarize(config, members, metrics, wall_seconds, num_devices)
    np.savez_compressed(os.path.join(run_dir, "curves.npz"), **metrics)
    plot_sweep(summary, metrics, os.path.join(run_dir, "sweep.png"))
    best = summary["best_member"]
    if config.save_best and best["score"] is not None:
        member_state = jax.tree.map(lambda x: x[best["index"]], state)
        summary["best_run_dir"] = save_member(os.path.join(run_dir, "best"), config,
                                              members[best["index"]], env, program,
                                              member_state)
    with open(os.path.join(run_dir, "sweep.json"), "w") as f:
        json.dump(summary, f, indent=2)
    return SweepResult(run_dir, summary, metrics)


def format_table(summary: dict[str, Any]) -> str:
    """The grid points ranked by mean score, one line each."""
    lines = [f"{'rank':>4}  {'point':<40} {'mean':>10} {'std':>8}  seeds"]
    for rank, point in enumerate(summary["points"], 1):
        label = point_label(point["point"])
        mean = "n/a" if point["mean"] is None else f"{point['mean']:.3f}"
        std = "n/a" if point["std"] is None else f"{point['std']:.3f}"
        seeds = " ".join("nan" if s is None else f"{s:.2f}" for s in point["scores"])
        lines.append(f"{rank:>4}  {label:<40} {mean:>10} {std:>8}  {seeds}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    config = config_from_cli(SWEEP_CONFIGS, "point_mass", argv, prog="python -m psi0_jax.system0.sweep")
    use_compilation_cache()
    try:
        result = run_sweep(config)
    except (ConfigError, RunDirExistsError) as error:
        raise SystemExit(f"error: {error}") from None
    summary = result.summary
    print(format_table(summary))
    for row in summary["members"]:
        if row["nonfinite_at_update"] is not None:
            print(f"[psi0_jax.system0.sweep] member {row['index']} ({row['point']}, seed "
                  f"{row['seed']}) went non-finite at update {row['nonfinite_at_update']}")
    print(f"[psi0_jax.system0.sweep] {summary['num_members']} members x "
          f"{summary['env_steps_per_member']:,} env steps in {summary['wall_seconds']:.1f} s "
          f"(compile included) on {summary['devices']} x {summary['device_kind']}")
    print(f"  summary: {os.path.join(result.run_dir, 'sweep.json')}")
    print(f"  curves:  {os.path.join(result.run_dir, 'curves.npz')}")
    if "best_run_dir" in summary:
        print(f"  best:    {summary['best_run_dir']} (make eval-rl ARGS=\"--run-dir "
              f"{summary['best_run_dir']}\")")


if __name__ == "__main__":
    run_main(main)
