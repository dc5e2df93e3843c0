"""How far the G1's contact solution moves when the Newton solver is allowed fewer iterations.

MJX's Newton solver stops when its improvement falls under `tolerance` or at the `iterations`
cap; vmapped on a GPU a batch runs until its slowest world stops, so the cap bounds what a
physics step costs. Playground's G1 joystick uses 3 iterations with 5 line-search steps, ours 4
with 8. This script asks what the cap changes in the physics, which the device does not affect
(a CPU run answers it): it rolls the G1 locomotion env out under zero actions (the PD
controllers hold the default pose) and under uniform random actions (flailing, falls, many
contacts), takes the worlds' states along the way, and recomputes each state's accelerations
(`mjx.forward`, warm-started as in a real step) at several solver budgets. The error of each
budget is measured against a budget of 50 iterations and 50 line-search steps, relative to the
size of the reference accelerations.

    python experiments/solver_iterations.py --worlds 16 --steps 100 --out solver.json
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from psi0_jax.configs.envs import get_env_config
from psi0_jax.runs.cli import run_main
from psi0_jax.system0.locomotion import G1LocomotionEnv

REFERENCE = (50, 50)  # (iterations, line-search iterations) taken as converged


def rollout_states(env: G1LocomotionEnv, num_worlds: int, num_steps: int, every: int,
                   random: bool, seed: int = 0) -> mjx.Data:
    """The worlds' physics states after every `every`-th control step: [num_steps // every, N]."""
    reset, step = jax.vmap(env.reset), jax.vmap(env.step)

    @jax.jit
    def run(key):
        reset_key, action_key = jax.random.split(key)
        state = reset(jax.random.split(reset_key, num_worlds))

        def body(state, key):
            shape = (num_worlds, env.action_size)
            action = (jax.random.uniform(key, shape, minval=-1.0, maxval=1.0) if random
                      else jnp.zeros(shape))
            state = step(state, action)
            return state, state.pipeline_state

        _, data = jax.lax.scan(body, state, jax.random.split(action_key, num_steps))
        return jax.tree.map(lambda x: x[every - 1::every], data)

    return run(jax.random.key(seed))


def accelerations(env: G1LocomotionEnv, data: mjx.Data, iterations: int, ls_iterations: int
                  ) -> np.ndarray:
    """qacc of every state, solved at the given budget: [S, N, nv]."""
    opt = env.sys.opt.replace(iterations=iterations, ls_iterations=ls_iterations)
    model = env.sys.replace(opt=opt)
    forward = jax.jit(jax.vmap(jax.vmap(lambda d: mjx.forward(model, d).qacc)))
    return np.asarray(forward(data))


def relative_errors(qacc: np.ndarray, reference: np.ndarray) -> dict:
    err = np.linalg.norm(qacc - reference, axis=-1) / (np.linalg.norm(reference, axis=-1) + 1e-6)
    flat = err.reshape(-1)
    return {"median": float(np.median(flat)), "p90": float(np.percentile(flat, 90)),
            "p99": float(np.percentile(flat, 99)), "max": float(flat.max()),
            "share_above_1pct": float((flat > 0.01).mean())}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env-config", default="g1_locomotion")
    parser.add_argument("--worlds", type=int, default=16)
    parser.add_argument("--steps", type=int, default=100, help="control steps per rollout")
    parser.add_argument("--every", type=int, default=5, help="keep every n-th control step")
    parser.add_argument("--budgets", default="1x8,2x8,3x5,3x8,4x8,6x8",
                        help="comma-separated ITERATIONSxLS_ITERATIONS to compare")
    parser.add_argument("--out", default="", help="write the JSON here too")
    args = parser.parse_args(argv)
    budgets = [tuple(int(v) for v in b.split("x")) for b in args.budgets.split(",") if b]

    config = get_env_config(args.env_config)
    robot = config.robot
    env = G1LocomotionEnv(config)
    result = {"env_config": args.env_config,
              "config_budget": f"{robot.iterations}x{robot.ls_iterations}",
              "reference_budget": "x".join(map(str, REFERENCE)),
              "tolerance": float(env.mj_model.opt.tolerance),
              "substeps": robot.n_substeps, "sim_dt": robot.ctrl_dt / robot.n_substeps,
              "worlds": args.worlds, "control_steps": args.steps, "every": args.every,
              "platform": jax.devices()[0].platform}
    for name, random in (("zero_actions", False), ("random_actions", True)):
        data = rollout_states(env, args.worlds, args.steps, args.every, random)
        reference = accelerations(env, data, *REFERENCE)
        rows = {}
        for it, ls in budgets:
            rows[f"{it}x{ls}"] = relative_errors(accelerations(env, data, it, ls), reference)
            print(name, f"{it}x{ls}", json.dumps(rows[f"{it}x{ls}"]), flush=True)
        result[name] = {"states": int(reference.shape[0] * reference.shape[1]),
                        "contacts_active_mean": float(np.mean(
                            np.asarray(data._impl.contact.dist) < 0)),
                        "relative_qacc_error": rows}
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)
    return result


if __name__ == "__main__":
    run_main(main)
