"""MuJoCo Playground's own G1 recipe, for a curve against wall clock beside `g1_locomotion`'s.

    pip install --no-deps playground==0.2.0          # the `bench` extra, without warp-lang
    python experiments/playground_g1_recipe.py --out docs/experiments/playground_g1 \\
        --time-budget-s 480

Playground's `G1JoystickFlatTerrain` (3 commands, no hands, action scale 0.5) trained by brax's
`ppo.train` with the hyperparameters Playground ships for it
(`mujoco_playground.config.locomotion_params.brax_ppo_config`), unchanged except where a flag
says so. It is a different task from ours, so returns do not compare; what compares is how
fast each recipe gets to a policy that keeps its feet and tracks, against wall clock on the same
card.

brax's trainer has no time limit, so `--time-budget-s` sets `num_timesteps` from a throughput
guess (`--guess-env-steps-per-s`) and the run simply ends there; every evaluation brax runs is
appended, as it arrives, to `<out>/curve.jsonl`: seconds since the call began, env steps,
brax's `eval/episode_reward`, `eval/avg_episode_length` and `training/sps` when present, so a
run cut short keeps what it measured. `<out>/recipe.json` holds the hyperparameters used, the
device and the versions.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import time

import jax

from psi0_jax.bench.system0 import PLAYGROUND_ENV, make_playground_env, stand_in_lxml
from psi0_jax.runs.cli import run_main
from psi0_jax.system0.brax_compat import ensure_brax_compat


def recipe(env_name: str) -> dict:
    """Playground's brax PPO hyperparameters for `env_name`, as a plain dict."""
    with stand_in_lxml():
        from mujoco_playground.config import locomotion_params
    return locomotion_params.brax_ppo_config(env_name).to_dict()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, help="folder for curve.jsonl and recipe.json")
    parser.add_argument("--time-budget-s", type=float, default=0.0,
                        help="size the run to about this many seconds (0: the recipe's own "
                             "num_timesteps)")
    parser.add_argument("--guess-env-steps-per-s", type=float, default=80_000.0,
                        help="training throughput assumed by --time-budget-s")
    parser.add_argument("--num-timesteps", type=int, default=0, help="override the recipe's")
    parser.add_argument("--num-evals", type=int, default=0, help="override the recipe's")
    parser.add_argument("--num-envs", type=int, default=0,
                        help="override the recipe's worlds (and its batch size to match)")
    parser.add_argument("--num-eval-envs", type=int, default=0,
                        help="override brax's evaluation worlds (128)")
    parser.add_argument("--episode-length", type=int, default=0, help="override the recipe's")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as brax_ppo

    with stand_in_lxml():  # the package import pulls in a dm_control task that wants lxml
        from mujoco_playground import wrapper

    ensure_brax_compat()
    params = recipe(PLAYGROUND_ENV)
    if args.num_envs:
        # brax needs num_envs * unroll rows to split into batch_size * num_minibatches.
        params["batch_size"] = max(1, params["batch_size"] * args.num_envs // params["num_envs"])
        params["num_envs"] = args.num_envs
    if args.time_budget_s > 0:
        params["num_timesteps"] = int(args.time_budget_s * args.guess_env_steps_per_s)
    if args.num_timesteps:
        params["num_timesteps"] = args.num_timesteps
    if args.num_evals:
        params["num_evals"] = args.num_evals
    if args.num_eval_envs:
        params["num_eval_envs"] = args.num_eval_envs
    if args.episode_length:
        params["episode_length"] = args.episode_length
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "recipe.json"), "w") as f:
        json.dump({"env": PLAYGROUND_ENV, "device": jax.devices()[0].device_kind,
                   "jax": jax.__version__, "hyperparameters": params,
                   "source": "mujoco_playground.config.locomotion_params.brax_ppo_config"},
                  f, indent=2, default=str)

    target = make_playground_env()
    network = dict(params.pop("network_factory"))
    network_factory = functools.partial(ppo_networks.make_ppo_networks, **network)
    curve_path = os.path.join(args.out, "curve.jsonl")
    start = time.perf_counter()
    open(curve_path, "w").close()

    def progress(step: int, metrics: dict) -> None:
        row = {"seconds": time.perf_counter() - start, "env_steps": int(step)}
        for key in ("eval/episode_reward", "eval/avg_episode_length", "training/sps"):
            if key in metrics:
                row[key] = float(metrics[key])
        with open(curve_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        print(f"[playground] {row}", flush=True)

    brax_ppo.train(environment=target.env, wrap_env_fn=wrapper.wrap_for_brax_training,
                   network_factory=network_factory, progress_fn=progress, seed=args.seed,
                   max_devices_per_host=1, **params)
    print(f"[playground] done in {time.perf_counter() - start:.1f} s -> {curve_path}")


if __name__ == "__main__":
    run_main(main)
