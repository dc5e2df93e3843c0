"""What carrying the randomised models in the worlds' state costs: paired timings of the G1's
training wrapper stack with brax's `DomainRandomizationVmapWrapper` (the model batch closed
over, a constant of the program) and with `WorldModelWrapper` (the models in `info`).

Both stacks get the same models (the ones `WorldModelWrapper` draws from the worlds' keys) and
sit under the same episode and fresh auto-reset wrappers. Each round calls each stack's
jitted rollout once, so a ratio compares calls made seconds apart and the machine's drift
cancels.

    python experiments/world_model_cost.py --worlds 64 --steps 20 --rounds 12 --out cost.json
"""

from __future__ import annotations

import argparse
import functools
import json
import time

import jax
import numpy as np
from brax.envs.wrappers import training as brax_training

from psi0_jax.configs.rl import get_rl_config
from psi0_jax.envs.wrappers import FreshAutoResetWrapper, WorldModelWrapper
from psi0_jax.runs.cli import run_main
from psi0_jax.system0.environments import make_env, make_randomization


def stacks(config_name: str, keys: jax.Array) -> dict[str, FreshAutoResetWrapper]:
    config = get_rl_config(config_name)
    env = make_env(config)
    randomize = make_randomization(config)
    if randomize is None:
        raise SystemExit(f"config {config_name!r} does not randomise the model")
    model_keys = jax.vmap(jax.random.split)(keys)[:, 0]  # what WorldModelWrapper draws from
    length = config.ppo.episode_length
    closed_over = brax_training.DomainRandomizationVmapWrapper(
        env, functools.partial(randomize, rng=model_keys))
    return {
        "closed_over": FreshAutoResetWrapper(brax_training.EpisodeWrapper(closed_over, length, 1)),
        "in_state": FreshAutoResetWrapper(
            brax_training.EpisodeWrapper(WorldModelWrapper(env, randomize), length, 1)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="debug")
    parser.add_argument("--worlds", type=int, default=64)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--rounds", type=int, default=12)
    parser.add_argument("--out", default="")
    args = parser.parse_args()

    keys = jax.random.split(jax.random.PRNGKey(0), args.worlds)
    runs, compile_s = {}, {}
    for name, wrapped in stacks(args.config, keys).items():
        def rollout(state, key, wrapped=wrapped):
            def step(state, step_key):
                action = jax.random.uniform(step_key, (args.worlds, wrapped.action_size),
                                            minval=-1.0, maxval=1.0)
                return wrapped.step(state, action), None

            return jax.lax.scan(step, state, jax.random.split(key, args.steps))[0]

        rollout = jax.jit(rollout)
        start = time.perf_counter()
        state = jax.block_until_ready(rollout(jax.jit(wrapped.reset)(keys), jax.random.PRNGKey(1)))
        compile_s[name] = time.perf_counter() - start
        state = jax.block_until_ready(rollout(state, jax.random.PRNGKey(2)))  # warm
        runs[name] = [rollout, state]

    seconds = {name: [] for name in runs}
    for round_index in range(args.rounds):
        for name, run in runs.items():
            start = time.perf_counter()
            run[1] = jax.block_until_ready(run[0](run[1], jax.random.PRNGKey(10 + round_index)))
            seconds[name].append(time.perf_counter() - start)

    result = {"config": args.config, "worlds": args.worlds, "steps": args.steps,
              "rounds": args.rounds, "device": jax.devices()[0].device_kind}
    for name, values in seconds.items():
        median = float(np.median(values))
        result[name] = {"compile_and_first_call_s": compile_s[name], "median_s": median,
                        "env_steps_per_s": args.worlds * args.steps / median}
    result["in_state_over_closed_over"] = (result["in_state"]["env_steps_per_s"]
                                           / result["closed_over"]["env_steps_per_s"])
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    run_main(main)
