"""psi0_jax's PPO against brax's `ppo.train` on the same environment, hyperparameters matched.

    python experiments/compare_brax_ppo.py --env point_mass --out docs/experiments/
    python experiments/compare_brax_ppo.py --env g1_cpu --out docs/experiments/ --seeds 0 \
        --total-steps 640000 --num-evals 10 --eval-episodes 64 --final-eval-episodes 256 --no-brax-evaluator
    python experiments/compare_brax_ppo.py --env g1_debug --out docs/experiments/ --total-steps 2000000

Both trainers see the same raw env, wrapped the same way (vmap, brax's `EpisodeWrapper` time
limit, an auto-reset that draws a fresh initial state), and the same hyperparameters (below).
Every `eval_every` updates, each trainer's current policy is evaluated by one evaluator,
`psi0_jax.system0.evaluate.evaluate`'s rollout and scoring: deterministic actions, `--eval-episodes`
fresh episodes of `episode_length` steps (one per world, ending at the first `done` or the time
limit), from the same `--eval-seed`, so the two curves are scored on identical episodes. This is
brax's own protocol (`deterministic_eval=True`, one episode per eval world); brax's own
evaluator still runs too, and its numbers are kept beside ours in the JSON as a cross-check.
`evaluate` closes over the policy's parameters, so each call costs a fresh MJX compilation
(about 40 s for the G1 on a 2-core CPU); `CompiledEvaluator` below runs the same rollout
(`system0.make_rollout`) with the parameters as an argument, so it compiles once per network.

Envs: `point_mass` (the toy reach task), `g1_cpu` (the G1 debug env at a size a 2-core CPU trains
in minutes: 32 worlds, 10-step unrolls, 200-step episodes) and `g1_debug` (the debug env with its
50-step episodes and a GPU-sized rollout).

Wall-clock: "train seconds" counts only the training programs (compilation included, evaluation
excluded): our jitted update chunks, timed to completion, and brax's `training/walltime` (its
`training_epoch` calls). "Elapsed seconds" is the trainer's whole call, evaluations included.

Writes `<out>/ppo_vs_brax_<env>.json` (curves per seed, configs, device, wall times) and
`<out>/ppo_vs_brax_<env>.png` (eval return vs env steps, and vs train seconds), and prints a
markdown table of the final numbers.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import os
import platform
import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np
from brax.envs.base import Env, State, Wrapper
from jaxtyping import Array

from psi0_jax.configs.ppo import PPO_CONFIGS, PPOConfig
from psi0_jax.envs.wrappers import wrap_for_training
from psi0_jax.runs.cli import run_main
from psi0_jax.system0 import ppo
from psi0_jax.system0.brax_compat import ensure_brax_compat
from psi0_jax.system0.evaluate import make_rollout, summarize_episodes

ENVS = ("point_mass", "g1_cpu", "g1_debug")

# brax's tanh-Gaussian policy outputs its std as softplus(network output) + 1e-3; freshly
# initialised, that output is spread around 0, so its std starts around softplus(0) = log 2
# (varying with the state). The G1 CPU run starts our state-independent std there too (the
# point-mass config keeps its own).
BRAX_INITIAL_LOG_STD = math.log(math.log(2.0))

G1_CPU_EPISODE = 200  # control steps (4 s at 50 Hz) per episode of the g1_cpu setting


# ----------------------------------------------------------------------------------------------
# Environment and the matched configuration
# ----------------------------------------------------------------------------------------------


def make_env_and_config(name: str) -> tuple[Env, PPOConfig]:
    """The raw env and our PPO config for it, with the two fields brax cannot set matched to
    brax's fixed choices: Adam's epsilon (brax: optax's default 1e-8) and no clipping of
    normalised observations (brax normalises without clipping)."""
    if name == "point_mass":
        from psi0_jax.system0.toy_envs import PointMassReach

        # Twice the registry run's 60 updates, so both curves show their plateau.
        env = PointMassReach()
        config = dataclasses.replace(PPO_CONFIGS.get("point_mass"), num_updates=120)
    elif name == "g1_cpu":
        from psi0_jax.configs.envs import get_env_config
        from psi0_jax.system0.locomotion import G1LocomotionEnv

        # The debug env (2 substeps, 2 solver iterations, 1 sinusoid per arm joint) with 4 s
        # episodes instead of 1 s: untrained, the robot falls after about 1 s, so 50-step
        # episodes end just as the fall starts and staying up would be worth only a few steps.
        env_config = dataclasses.replace(get_env_config("debug"), episode_length=G1_CPU_EPISODE)
        env_config.validate()
        env = G1LocomotionEnv(env_config)
        # Sized for a 2-core CPU: 32 worlds x 10-step unrolls = 320 env steps per update,
        # minibatches of 80 transitions (brax: batch_size 8 trajectories of 10 steps), and
        # (64, 64) networks, cheap beside the MJX physics. The optimiser settings are the usual
        # MJX-locomotion ones (discount 0.97, silu, gradient clip 1), with a larger step size
        # (1e-3) because the budget allows only a few hundred updates. Set the run's length
        # with --total-steps (default 120 updates, 38,400 steps).
        config = PPOConfig(
            num_envs=32, unroll_length=10, episode_length=env_config.episode_length,
            num_updates=120, update_epochs=4, num_minibatches=4, learning_rate=1e-3,
            max_grad_norm=1.0, gamma=0.97, gae_lambda=0.95, entropy_coef=1e-3,
            actor_hidden_sizes=(64, 64), critic_hidden_sizes=(64, 64), activation="silu",
            init_log_std=BRAX_INITIAL_LOG_STD)
    elif name == "g1_debug":
        from psi0_jax.configs.envs import get_env_config
        from psi0_jax.system0.locomotion import G1LocomotionEnv

        env_config = get_env_config("debug")
        env = G1LocomotionEnv(env_config)
        # A GPU-sized run on the debug env; scale it with --num-envs / --total-steps.
        config = dataclasses.replace(
            PPO_CONFIGS.get("debug"), episode_length=env_config.episode_length, num_envs=256,
            unroll_length=20, num_updates=100, update_epochs=4, num_minibatches=4,
            actor_hidden_sizes=(128, 128), critic_hidden_sizes=(128, 128))
    else:
        raise ValueError(f"unknown env {name!r}; choose from {ENVS}")
    return env, dataclasses.replace(config, adam_eps=1e-8, obs_clip=0.0)


class KeepMetricKeys(Wrapper):
    """Returns every `state.metrics` key a step was given, not only those the env's step sets.

    brax's `EvalWrapper` adds `metrics["reward"]` before stepping, and brax's `EpisodeWrapper`
    steps inside `lax.scan`, whose carry must keep its structure; `PointMassReach.step` builds a
    new metrics dict, which drops that key and fails brax's evaluation. Both trainers get the
    env through this wrapper (it changes nothing else: the env's own keys keep their values).
    """

    def step(self, state: State, action) -> State:
        stepped = self.env.step(state, action)
        return stepped.replace(metrics={**state.metrics, **stepped.metrics})


def brax_kwargs(config: PPOConfig) -> dict[str, Any]:
    """`ppo.train` arguments equivalent to `config` (everything but env, seed and callbacks).

    brax's rollout per training step is `batch_size * num_minibatches / num_envs` unrolls of
    every world; with `batch_size = num_envs / num_minibatches` that is one unroll of
    `unroll_length` steps of all `num_envs` worlds, exactly our rollout, and each minibatch holds
    the same number of transitions as ours.
    """
    if config.num_envs % config.num_minibatches:
        raise ValueError(f"num_envs={config.num_envs} must be divisible by "
                         f"num_minibatches={config.num_minibatches} to match brax's batching")
    if config.lr_schedule != "constant":
        raise ValueError("brax has no linear learning-rate decay; use lr_schedule='constant'")
    return {
        "num_timesteps": config.total_env_steps,
        "num_envs": config.num_envs,
        "episode_length": config.episode_length,
        "action_repeat": config.action_repeat,
        "learning_rate": config.learning_rate,
        "entropy_cost": config.entropy_coef,
        "discounting": config.gamma,
        "unroll_length": config.unroll_length,
        "batch_size": config.num_envs // config.num_minibatches,
        "num_minibatches": config.num_minibatches,
        "num_updates_per_batch": config.update_epochs,
        "normalize_observations": config.normalize_observations,
        "reward_scaling": config.reward_scaling,
        "clipping_epsilon": config.clip_eps,
        "clipping_epsilon_value": config.value_clip_eps or None,
        "gae_lambda": config.gae_lambda,
        "max_grad_norm": config.max_grad_norm or None,
        "normalize_advantage": config.normalize_advantages,
        "vf_loss_coefficient": config.value_coef,
    }


def brax_network_kwargs(config: PPOConfig) -> dict[str, Any]:
    """`make_ppo_networks` arguments for networks shaped like ours: same widths, activation and
    observation keys, tanh-squashed Gaussian policy. brax's tanh-Gaussian policy is one MLP
    whose last layer outputs both the mean and the (pre-softplus) std, so its std depends on the
    state and its initial value cannot be set; every layer uses brax's default initialiser.
    Those are brax's choices and stay as brax ships them."""
    return {
        "policy_hidden_layer_sizes": config.actor_hidden_sizes,
        "value_hidden_layer_sizes": config.critic_hidden_sizes,
        "activation": config.activation,  # resolved to the flax function by `_brax_networks`
        "policy_obs_key": config.actor_obs_key,
        "value_obs_key": config.critic_obs_key,
        "distribution_type": "tanh_normal",
    }


def _brax_networks(network_kwargs: dict[str, Any]) -> Callable:
    """The JSON-friendly `brax_network_kwargs` resolved into a brax network factory."""
    import flax.linen as nn
    from brax.training.agents.ppo import networks as ppo_networks

    kwargs = dict(network_kwargs)
    kwargs["activation"] = getattr(nn, kwargs["activation"])
    return functools.partial(ppo_networks.make_ppo_networks, **kwargs)


# Algorithmic differences that remain with every hyperparameter matched (recorded in the JSON).
REMAINING_DIFFERENCES = (
    "GAE: ours computes advantages once per rollout, with the values of the behaviour "
    "parameters; brax recomputes them inside every minibatch loss with the current parameters.",
    "Time limits: ours bootstraps truncated steps with V(cut-off state); brax (without "
    "bootstrap_on_timeout, which needs an env-side 'time_out' flag) drops the TD error there.",
    "Minibatches: ours shuffles individual transitions; brax shuffles whole "
    "unroll_length-long trajectories of one world.",
    "Policy std: ours is a learned state-independent parameter starting at "
    "exp(init_log_std); brax's tanh-Gaussian policy outputs it from the network "
    "(state-dependent, softplus + 1e-3).",
    "Initialisation: ours is orthogonal (gain sqrt(2) in hidden layers, 0.01 on the policy mean, "
    "1 on the value head); brax uses lecun_uniform in every layer, so its initial deterministic "
    "policy already acts (a different step-0 return).",
)


# ----------------------------------------------------------------------------------------------
# The two trainers
# ----------------------------------------------------------------------------------------------


EVALUATOR_NAME = ("compare_brax_ppo.CompiledEvaluator (psi0_jax.system0.evaluate.evaluate's rollout, "
                  "scored by system0.summarize_episodes)")


class CompiledEvaluator:
    """`psi0_jax.system0.evaluate.evaluate` for one policy network, compiled once.

    `evaluate` closes over the policy's parameters, so every curve point would pay a full MJX
    compilation. This runs the same rollout (`system0.make_rollout`, the one `evaluate` runs)
    with the parameters as an argument, and scores it with `system0.summarize_episodes`, so its
    returns are those `evaluate` gives. Episodes run `chunk` worlds at a time, so larger
    evaluations (the final one) reuse the compiled program; worlds are independent, so chunking
    changes nothing.
    """

    def __init__(self, env: Env, apply_fn: Callable[[Any, Any], Array], episode_length: int,
                 chunk: int):
        self.episode_length = episode_length
        self.chunk = chunk
        self._run = make_rollout(env, apply_fn, episode_length)

    def __call__(self, params: Any, num_episodes: int, seed: int) -> dict[str, float]:
        if num_episodes % self.chunk:
            raise ValueError(f"num_episodes={num_episodes} must be a multiple of the "
                             f"evaluation chunk {self.chunk} (--eval-episodes)")
        keys = jax.random.split(jax.random.PRNGKey(seed), num_episodes)
        # Host copies, so every call has the same signature: brax's parameters after training
        # lose the weak types and device placement of its initial ones, which would otherwise
        # compile the rollout a second time.
        params = jax.device_get(params)
        chunks = [jax.device_get(self._run(params, keys[i:i + self.chunk]))
                  for i in range(0, num_episodes, self.chunk)]
        records = jax.tree.map(lambda *parts: np.concatenate(parts, axis=1), *chunks)  # [T, N]
        return summarize_episodes(records, self.episode_length, seed)


def _eval_return(evaluator: CompiledEvaluator, params: Any, args) -> tuple[float, float]:
    results = evaluator(params, args.eval_episodes, args.eval_seed)
    return results["episode/return_mean"], results["episode/return_std"]


def _final_eval(evaluator: CompiledEvaluator, params: Any, args) -> dict[str, Any]:
    """The final policy on more episodes, drawn apart from the curve's (seed eval_seed + 1)."""
    results = evaluator(params, args.final_eval_episodes, args.eval_seed + 1)
    return {"return_mean": results["episode/return_mean"],
            "return_std": results["episode/return_std"],
            "num_episodes": args.final_eval_episodes, "seed": args.eval_seed + 1}


def ours_evaluator(env: Env, config: PPOConfig, args) -> CompiledEvaluator:
    """One evaluator for every seed of our trainer: the networks depend only on the config."""
    networks = ppo.make_program(KeepMetricKeys(env), config).networks
    return CompiledEvaluator(
        env, lambda params, obs: networks.policy(params, obs, deterministic=True),
        config.episode_length, args.eval_episodes)


def brax_evaluator(env: Env, make_policy: Callable, config: PPOConfig,
                   args) -> CompiledEvaluator:
    """An evaluator of brax's deterministic policy. `make_policy(params, deterministic)` is a
    pure function of its arguments and the network config, so the one from the first seed's
    `ppo.train` serves every seed (and the evaluator compiles once)."""
    dummy_key = jax.random.PRNGKey(0)  # a deterministic policy draws nothing

    def apply(params, obs):
        return make_policy(params, deterministic=True)(obs, dummy_key)[0]

    return CompiledEvaluator(env, apply, config.episode_length, args.eval_episodes)


def train_ours(env: Env, config: PPOConfig, seed: int, eval_every: int, args,
               evaluators: dict[str, CompiledEvaluator]) -> dict[str, Any]:
    start = time.perf_counter()
    train_env = KeepMetricKeys(env)  # evaluation below uses the raw env
    program = ppo.make_program(train_env, config)
    init = ppo.make_init(train_env, config)
    step = ppo.make_update_step(train_env, config, updates_per_call=eval_every)
    if "ours" not in evaluators:
        evaluators["ours"] = ours_evaluator(env, config, args)
    evaluator = evaluators["ours"]

    t = time.perf_counter()
    state = jax.block_until_ready(init(jax.random.PRNGKey(seed)))
    init_seconds = time.perf_counter() - t

    curve = {"env_steps": [], "eval_return": [], "eval_return_std": [], "train_seconds": [],
             "elapsed_seconds": []}
    train_curve = {"env_steps": [], "episode_return": []}
    train_seconds = 0.0

    def record(env_steps: int):
        mean, std = _eval_return(evaluator, program.policy_params(state), args)
        curve["env_steps"].append(env_steps)
        curve["eval_return"].append(mean)
        curve["eval_return_std"].append(std)
        curve["train_seconds"].append(train_seconds)
        curve["elapsed_seconds"].append(time.perf_counter() - start)

    record(0)
    for _ in range(config.num_updates // eval_every):
        t = time.perf_counter()
        state, metrics = step(state)
        metrics = ppo.metrics_to_numpy(metrics)  # waits for the chunk to finish
        train_seconds += time.perf_counter() - t
        train_curve["env_steps"].extend(int(s) for s in metrics["env_steps"])
        train_curve["episode_return"].extend(
            None if not np.isfinite(r) else float(r) for r in metrics["episode/return"])
        record(int(metrics["env_steps"][-1]))
    elapsed = time.perf_counter() - start
    return {"eval": curve, "train": train_curve, "init_seconds": init_seconds,
            "train_seconds": train_seconds, "elapsed_seconds": elapsed,
            "final_eval": _final_eval(evaluator, program.policy_params(state), args)}


def train_brax(env: Env, config: PPOConfig, seed: int, eval_every: int, args,
               evaluators: dict[str, CompiledEvaluator]) -> dict[str, Any]:
    from brax.training.agents.ppo import train as brax_ppo

    ensure_brax_compat()
    num_chunks = config.num_updates // eval_every
    curve = {"env_steps": [], "eval_return": [], "eval_return_std": [], "train_seconds": [],
             "elapsed_seconds": [], "brax_eval_return": [], "brax_eval_return_std": []}
    if not args.brax_evaluator:
        # brax calls progress_fn at step 0 only to report its own evaluation; without it the
        # curve's first point is the untrained policy, after no training time.
        curve["train_seconds"].append(0.0)
    start = time.perf_counter()

    def policy_params_fn(current_step, make_policy, params):
        # Called at step 0 and after every training epoch, before brax's own evaluation.
        if "brax" not in evaluators:
            evaluators["brax"] = brax_evaluator(env, make_policy, config, args)
        mean, std = _eval_return(evaluators["brax"], params, args)
        curve["env_steps"].append(int(current_step))
        curve["eval_return"].append(mean)
        curve["eval_return_std"].append(std)
        if not args.brax_evaluator:
            curve["elapsed_seconds"].append(time.perf_counter() - start)

    def progress_fn(current_step, metrics):
        curve["train_seconds"].append(float(metrics.get("training/walltime", 0.0)))
        if args.brax_evaluator:
            curve["elapsed_seconds"].append(time.perf_counter() - start)
            curve["brax_eval_return"].append(float(metrics["eval/episode_reward"]))
            curve["brax_eval_return_std"].append(float(metrics["eval/episode_reward_std"]))

    _, params, final_metrics = brax_ppo.train(
        environment=KeepMetricKeys(env),  # our evaluation (policy_params_fn) uses the raw env
        **brax_kwargs(config),
        wrap_env_fn=wrap_for_training,
        network_factory=_brax_networks(brax_network_kwargs(config)),
        seed=seed,
        num_evals=num_chunks + 1,  # one before training, then one per chunk of updates
        num_eval_envs=args.eval_episodes,
        deterministic_eval=True,
        run_evals=args.brax_evaluator,
        progress_fn=progress_fn,
        policy_params_fn=policy_params_fn,
    )
    elapsed = time.perf_counter() - start
    if curve["env_steps"][-1] != config.total_env_steps:
        raise RuntimeError(f"brax ran {curve['env_steps'][-1]} env steps, expected "
                           f"{config.total_env_steps}")
    return {"eval": curve, "train_seconds": float(final_metrics["training/walltime"]),
            "elapsed_seconds": elapsed,
            "final_eval": _final_eval(evaluators["brax"], params, args)}


# ----------------------------------------------------------------------------------------------
# Report
# ----------------------------------------------------------------------------------------------


def device_description() -> dict[str, Any]:
    device = jax.devices()[0]
    return {
        "platform": device.platform,
        "device_kind": device.device_kind,
        "num_devices": jax.device_count(),
        "cpu_count": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
        "cpu_pool_threads": os.environ.get("PJRT_NPROC"),  # set by psi0_jax on import
        "jax": jax.__version__,
        "brax": _version("brax"),
        "mujoco": _version("mujoco"),
    }


def _version(package: str) -> str:
    from importlib.metadata import version

    return version(package)


def _stack(runs: list[dict], trainer: str, key: str, x: str) -> tuple[np.ndarray, np.ndarray]:
    xs = np.mean([r[trainer]["eval"][x] for r in runs], axis=0)
    ys = np.array([r[trainer]["eval"][key] for r in runs])
    return xs, ys


def plot(runs: list[dict], path: str, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    styles = {"ours": ("psi0_jax PPO", "tab:blue"), "brax": ("brax ppo.train", "tab:orange")}
    for ax, x, xlabel in ((axes[0], "env_steps", "env steps"),
                          (axes[1], "train_seconds", "train wall-clock seconds (incl. compile)")):
        for trainer, (label, color) in styles.items():
            xs, ys = _stack(runs, trainer, "eval_return", x)
            ax.plot(xs, ys.mean(0), color=color, marker="o", ms=3,
                    label=f"{label} (mean of {len(runs)} seeds)")
            ax.fill_between(xs, ys.min(0), ys.max(0), color=color, alpha=0.2)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("eval return (deterministic)")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="lower right")
    axes[0].set_title("return vs env steps (band: min-max over seeds)")
    axes[1].set_title("return vs wall-clock")
    fig.suptitle(title)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def summarize(runs: list[dict]) -> dict[str, Any]:
    summary: dict[str, Any] = {}
    for trainer in ("ours", "brax"):
        initial = [r[trainer]["eval"]["eval_return"][0] for r in runs]
        final = [r[trainer]["eval"]["eval_return"][-1] for r in runs]
        summary[trainer] = {
            "initial_return_mean": float(np.mean(initial)),
            "final_return_mean": float(np.mean(final)),
            "final_return_per_seed": [float(v) for v in final],
            "final_eval_return_mean": float(np.mean([r[trainer]["final_eval"]["return_mean"]
                                                     for r in runs])),
            "train_seconds_mean": float(np.mean([r[trainer]["train_seconds"] for r in runs])),
            "elapsed_seconds_mean": float(np.mean([r[trainer]["elapsed_seconds"] for r in runs])),
        }
    # Sample efficiency, two ways. (1) The first evaluation at which the seed-mean curve reaches
    # 90% of the lower of the two final returns: right where an untrained policy scores near 0
    # (the point mass). (2) The first at which it has covered 90% of the way from the higher of
    # the two untrained returns to the lower final one: for the G1, whose untrained policy
    # already collects most of that return by standing for a while, (1) is met at step 0.
    finals = [summary[t]["final_return_mean"] for t in ("ours", "brax")]
    initials = [summary[t]["initial_return_mean"] for t in ("ours", "brax")]
    thresholds = {"": 0.9 * min(finals)}
    if min(finals) > max(initials):  # both rose above both untrained policies
        thresholds["_gain"] = max(initials) + 0.9 * (min(finals) - max(initials))
    for trainer in ("ours", "brax"):
        steps, returns = _stack(runs, trainer, "eval_return", "env_steps")
        seconds, _ = _stack(runs, trainer, "eval_return", "train_seconds")
        for suffix in ("", "_gain"):
            threshold = thresholds.get(suffix)
            reached = np.flatnonzero(returns.mean(0) >= threshold) if threshold is not None \
                else np.array([], dtype=int)
            summary[trainer][f"threshold{suffix}_return"] = threshold
            summary[trainer][f"env_steps_to_threshold{suffix}"] = int(steps[reached[0]]) \
                if reached.size else None
            summary[trainer][f"train_seconds_to_threshold{suffix}"] = \
                float(seconds[reached[0]]) if reached.size else None
    brax_own = [r["brax"]["eval"]["brax_eval_return"][-1] for r in runs
                if r["brax"]["eval"]["brax_eval_return"]]
    summary["brax"]["final_return_brax_evaluator_mean"] = float(np.mean(brax_own)) \
        if brax_own else None
    return summary


def markdown_table(summary: dict[str, Any], config: PPOConfig, num_seeds: int) -> str:
    rows = ["| trainer | initial return | final return (per seed) | final, large eval | "
            "steps to 90% | steps to 90% of gain | env steps | train s | elapsed s |",
            "|---|---|---|---|---|---|---|---|---|"]
    for trainer, label in (("ours", "psi0_jax PPO"), ("brax", "brax `ppo.train`")):
        s = summary[trainer]
        per_seed = ", ".join(f"{v:.2f}" for v in s["final_return_per_seed"])
        rows.append(f"| {label} | {s['initial_return_mean']:.2f} | "
                    f"{s['final_return_mean']:.2f} ({per_seed}) | "
                    f"{s['final_eval_return_mean']:.2f} | {s['env_steps_to_threshold']} | "
                    f"{s['env_steps_to_threshold_gain']} | {config.total_env_steps} | "
                    f"{s['train_seconds_mean']:.1f} | {s['elapsed_seconds_mean']:.1f} |")
    gain = summary["ours"]["threshold_gain_return"]
    rows.append(f"\nMeans over {num_seeds} seeds. Thresholds: 90% = "
                f"{summary['ours']['threshold_return']:.2f}; 90% of gain = "
                + (f"{gain:.2f}" if gain is not None else "n/a (a curve did not rise)") + ".")
    brax_own = summary["brax"]["final_return_brax_evaluator_mean"]
    if brax_own is not None:
        rows.append(f"brax's own evaluator gives {brax_own:.2f} for its final policy.")
    return "\n".join(rows)


# ----------------------------------------------------------------------------------------------
# Main
# ----------------------------------------------------------------------------------------------


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", choices=ENVS, default="point_mass")
    parser.add_argument("--out", default="docs/", help="directory for the JSON and the plot")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--total-steps", type=int, default=None,
                        help="env steps per run (rounded up to whole evaluation chunks); "
                             "default: the config's")
    parser.add_argument("--num-envs", type=int, default=None)
    parser.add_argument("--num-evals", type=int, default=12,
                        help="evaluations after the initial one, evenly spaced")
    parser.add_argument("--eval-episodes", type=int, default=128)
    parser.add_argument("--eval-seed", type=int, default=1)
    parser.add_argument("--final-eval-episodes", type=int, default=1024,
                        help="episodes for the final policies' evaluation (seed eval_seed + 1); "
                             "a multiple of --eval-episodes")
    parser.add_argument("--brax-evaluator", action=argparse.BooleanOptionalAction, default=True,
                        help="also run brax's own evaluator at every point, as a cross-check "
                             "(for the G1 on CPU, one more MJX compilation per seed)")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    env, config = make_env_and_config(args.env)
    if args.num_envs is not None:
        config = dataclasses.replace(config, num_envs=args.num_envs)
    total = args.total_steps or config.total_env_steps
    eval_every = max(1, math.ceil(total / (args.num_evals * config.env_steps_per_update)))
    config = dataclasses.replace(config, num_updates=eval_every * args.num_evals)
    config.validate()

    device = device_description()
    print(f"{args.env}: {config.total_env_steps} env steps per run, evaluation every "
          f"{eval_every} updates ({eval_every * config.env_steps_per_update} steps), "
          f"seeds {args.seeds}, on {device['platform']} ({device['cpu_count']} cores)")
    runs = []
    evaluators: dict[str, CompiledEvaluator] = {}  # one per trainer, shared by its seeds
    for seed in args.seeds:
        # Alternate which trainer goes first, so slow drift in a shared machine's load does
        # not always favour the same one.
        order = ("ours", "brax") if seed % 2 == 0 else ("brax", "ours")
        run: dict[str, Any] = {"seed": seed}
        for trainer in order:
            fn = train_ours if trainer == "ours" else train_brax
            run[trainer] = fn(env, config, seed, eval_every, args, evaluators)
            print(f"  seed {seed} {trainer:4s}: return {run[trainer]['eval']['eval_return'][0]:.2f}"
                  f" -> {run[trainer]['eval']['eval_return'][-1]:.2f}, train "
                  f"{run[trainer]['train_seconds']:.1f} s, elapsed "
                  f"{run[trainer]['elapsed_seconds']:.1f} s", flush=True)
        runs.append(run)

    summary = summarize(runs)
    result = {
        "env": args.env,
        "device": device,
        "eval_protocol": {"evaluator": EVALUATOR_NAME, "deterministic": True,
                          "num_episodes": args.eval_episodes, "seed": args.eval_seed,
                          "episode_length": config.episode_length,
                          "every_env_steps": eval_every * config.env_steps_per_update,
                          "final_num_episodes": args.final_eval_episodes,
                          "final_seed": args.eval_seed + 1,
                          "brax_evaluator": args.brax_evaluator},
        "ppo_config": dataclasses.asdict(config),
        "brax_kwargs": brax_kwargs(config),
        "brax_network_kwargs": brax_network_kwargs(config),
        "remaining_differences": list(REMAINING_DIFFERENCES),
        "summary": summary,
        "runs": runs,
    }
    os.makedirs(args.out, exist_ok=True)
    stem = os.path.join(args.out, f"ppo_vs_brax_{args.env}")
    with open(stem + ".json", "w") as f:
        json.dump(result, f, indent=1)
    plot(runs, stem + ".png",
         f"{args.env}: psi0_jax PPO vs brax ppo.train, matched hyperparameters "
         f"({device['platform']}, {device['cpu_count']} cores)")
    print(markdown_table(summary, config, len(runs)))
    print(f"wrote {stem}.json and {stem}.png")
    return result


if __name__ == "__main__":
    run_main(main)
