"""Where a physics step of our G1 spends its time, against Playground's G1: paired timings of
model variants in one process.

Our environment runs at 0.76x Playground's env steps/s at equal substeps on an H100
(docs/benchmarks.md), so each of our substeps costs more. Our model differs from Playground's
29-actuator G1 in three ways that reach the solver: 14 Dex3-1 finger joints (nv 49 against 35),
a limit row for every limited joint, and a Newton budget of 4 iterations x 8 line-search steps
against 3 x 5. This script builds our locomotion robot with each difference taken away in turn,
and Playground's own model, and times `mjx.step` on each in the same process: every round
calls each variant once, so a ratio compares calls made seconds apart and the machine's drift
cancels. Each world holds random PD targets around the standing pose (fixed per world), so
the robots move, make and break contacts and keep the solver busy as early training does.

    python experiments/physics_cost.py --worlds 128 --steps 20 --rounds 10 --out cost.json

The physics work per step is the device's business only through its speed; ratios on a CPU
are for orientation, and GPU ratios can differ (a GPU is less sensitive to matrix sizes
and more to the number of sequential kernels).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from psi0_jax.configs.envs import get_env_config
from psi0_jax.envs.g1 import constants as c
from psi0_jax.envs.g1.model import build_g1_spec, default_qpos
from psi0_jax.runs.cli import run_main

OURS = "ours"
VARIANTS = {
    OURS: "our locomotion robot as trained (G1 + Dex3-1, Newton 4 x 8)",
    "solver3x5": "Playground's solver budget (Newton 3 x 5)",
    "no_upper_limits": "no limit rows for the 28 arm and hand joints",
    "frozen_hands": "the 14 finger joints welded (their links rigid on the wrists)",
    "all_three": "all three changes together",
    "playground": "Playground's G1JoystickFlatTerrain model (no hands, Newton 3 x 5)",
}


def our_variant(name: str) -> tuple[mujoco.MjModel, np.ndarray]:
    """Our robot with one difference taken away, and its standing qpos."""
    robot = dataclasses.replace(get_env_config("g1_locomotion").robot, visual_meshes=False)
    reference = build_g1_spec(robot)[0].compile()
    spec, _ = build_g1_spec(robot)
    if name in ("solver3x5", "all_three"):
        spec.option.iterations, spec.option.ls_iterations = 3, 5
    if name in ("no_upper_limits", "all_three"):
        for joint in spec.joints:
            if joint.name in c.UPPER_BODY_JOINTS_G1_36:
                joint.limited = mujoco.mjtLimited.mjLIMITED_FALSE
    if name in ("frozen_hands", "all_three"):
        for actuator in list(spec.actuators):
            if actuator.target in c.HAND_JOINTS:
                spec.delete(actuator)
        for joint in list(spec.joints):
            if joint.name in c.HAND_JOINTS:
                spec.delete(joint)
        for key in list(spec.keys):  # keyframes of the full qpos no longer fit
            spec.delete(key)
    model = spec.compile()
    # The standing pose, joint by joint by name (frozen hands drop the finger entries).
    full_qpos = default_qpos(reference, robot)
    qpos = np.zeros(model.nq)
    for joint in range(model.njnt):
        name_j = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, joint)
        width = 7 if model.jnt_type[joint] == mujoco.mjtJoint.mjJNT_FREE else 1
        source = reference.jnt_qposadr[mujoco.mj_name2id(reference, mujoco.mjtObj.mjOBJ_JOINT,
                                                          name_j)]
        qpos[model.jnt_qposadr[joint]:model.jnt_qposadr[joint] + width] = (
            full_qpos[source:source + width])
    return model, qpos


def playground_model() -> tuple[mujoco.MjModel, np.ndarray]:
    from psi0_jax.bench.system0 import make_playground_env

    env = make_playground_env().env
    model = env.mj_model
    qpos = (np.asarray(model.key_qpos[0]) if model.nkey else np.asarray(model.qpos0)).copy()
    return model, qpos


def holding_ctrl(model: mujoco.MjModel, qpos: np.ndarray) -> np.ndarray:
    """Position targets that hold `qpos` (every actuator drives one joint)."""
    joints = model.actuator_trnid[:, 0]
    return np.asarray([qpos[model.jnt_qposadr[j]] for j in joints])


def stepper(model: mujoco.MjModel, qpos: np.ndarray, worlds: int, steps: int, spread: float,
            seed: int):
    """A jitted `steps`-step rollout of `worlds` worlds and its first state."""
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    data.ctrl[:] = holding_ctrl(model, qpos)
    mujoco.mj_forward(model, data)
    mx, dx = mjx.put_model(model), mjx.put_data(model, data)
    batch = jax.tree.map(lambda x: jnp.broadcast_to(x, (worlds, *x.shape)), dx)
    offsets = jax.random.uniform(jax.random.key(seed), (worlds, model.nu), minval=-spread,
                                 maxval=spread)
    batch = batch.replace(ctrl=batch.ctrl + offsets)
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    limited = model.actuator_ctrllimited.astype(bool)
    batch = batch.replace(ctrl=jnp.where(limited, jnp.clip(batch.ctrl, lo, hi), batch.ctrl))

    @jax.jit
    def run(state):
        def body(state, _):
            return jax.vmap(mjx.step, in_axes=(None, 0))(mx, state), None

        return jax.lax.scan(body, state, None, length=steps)[0]

    return run, batch


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worlds", type=int, default=128)
    parser.add_argument("--steps", type=int, default=20, help="physics steps per timed call")
    parser.add_argument("--rounds", type=int, default=10, help="timed calls per variant")
    parser.add_argument("--spread", type=float, default=0.3,
                        help="random PD targets: +- this many rad around the standing pose")
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--out", default="")
    args = parser.parse_args(argv)
    names = [n.strip() for n in args.variants.split(",") if n.strip()]
    unknown = set(names) - set(VARIANTS)
    if unknown or OURS not in names:
        parser.error(f"--variants takes {list(VARIANTS)} and must include {OURS!r}; "
                     f"got {sorted(unknown) or names}")

    runs = {}
    for name in names:
        model, qpos = playground_model() if name == "playground" else our_variant(name)
        run, state = stepper(model, qpos, args.worlds, args.steps, args.spread, seed=0)
        start = time.perf_counter()
        state = jax.block_until_ready(run(state))
        compile_s = time.perf_counter() - start
        state = jax.block_until_ready(run(state))  # a second call: nothing left to compile
        runs[name] = {"run": run, "state": state, "times": [], "compile_s": compile_s,
                      "nv": int(model.nv), "nu": int(model.nu),
                      "nefc": int(state._impl.efc_J.shape[-2]),
                      "ncon": int(state._impl.contact.pos.shape[-2]),
                      "solver": f"{model.opt.iterations} x {model.opt.ls_iterations}",
                      "timestep_ms": 1e3 * float(model.opt.timestep)}
        print(f"[physics_cost] {name}: compiled in {compile_s:.1f} s", flush=True)

    for _ in range(args.rounds):
        for entry in runs.values():
            start = time.perf_counter()
            entry["state"] = jax.block_until_ready(entry["run"](entry["state"]))
            entry["times"].append(time.perf_counter() - start)

    base = np.asarray(runs[OURS]["times"])
    rows = []
    for name, entry in runs.items():
        times = np.asarray(entry["times"])
        ratio = base / times  # > 1: this variant's step is cheaper than ours
        finite = bool(np.isfinite(np.asarray(entry["state"].qpos)).all())
        rows.append({"variant": name, "what": VARIANTS[name], **{k: entry[k] for k in (
            "nv", "nu", "nefc", "ncon", "solver", "timestep_ms", "compile_s")},
            "physics_steps_per_s": args.worlds * args.steps / float(np.median(times)),
            "speedup_vs_ours_median": float(np.median(ratio)),
            "speedup_vs_ours_range": [float(ratio.min()), float(ratio.max())],
            "finite": finite})
    print(f"{'variant':16s} {'nv':>3s} {'nu':>3s} {'nefc':>4s} {'ncon':>4s} {'solver':>6s} "
          f"{'steps/s':>9s} {'vs ours':>8s}  (min-max)")
    for r in rows:
        lo, hi = r["speedup_vs_ours_range"]
        print(f"{r['variant']:16s} {r['nv']:3d} {r['nu']:3d} {r['nefc']:4d} {r['ncon']:4d} "
              f"{r['solver']:>6s} {r['physics_steps_per_s']:9,.0f} "
              f"{r['speedup_vs_ours_median']:7.2f}x  ({lo:.2f}-{hi:.2f})"
              + ("" if r["finite"] else "  NON-FINITE"))
    result = {"device": jax.devices()[0].device_kind, "worlds": args.worlds,
              "steps_per_call": args.steps, "rounds": args.rounds, "spread_rad": args.spread,
              "rows": rows}
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)
    return result


if __name__ == "__main__":
    run_main(main)
