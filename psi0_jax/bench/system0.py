"""System-0 benchmark: environment and PPO throughput of our G1 task, next to MuJoCo Playground's
`G1JoystickFlatTerrain` in the same process on the same device.

    python -m psi0_jax.bench.system0                           # GPU defaults (both parts)
    python -m psi0_jax.bench.system0 --parts env --worlds 16384,32768 --steps 50 --repeats 2
    python -m psi0_jax.bench.system0 --parts ppo --ppo-worlds 8192 --equal-substeps off
    taskset -c 0 python -m psi0_jax.bench.system0 --worlds 8 --steps 20 --ppo-worlds 8 \
        --ppo-unroll 4 --ppo-minibatches 2 --ppo-epochs 1   # CPU smoke (tiny sizes)

What is measured (every jitted program is compiled by its first call, timed apart as
`first_call_s`, then warmed up and timed over repeats, each ending in `block_until_ready`):

- env_step: `jax.vmap(env.step)` scanned over `--steps` control steps with uniform random actions
  in [-1, 1] (both envs clip or scale actions from that range), per number of worlds. No
  auto-reset in the loop: MJX's JAX implementation has fixed shapes, so a step costs the same
  whether a robot stands or lies on the floor. Rows carry the physics substeps per control step,
  the solver settings and the contact slots, and physics steps/s = env steps/s x substeps,
  because the two tasks do not step their physics equally often. When the substeps differ,
  ours is also run at Playground's control and physics timesteps, so one row pair compares equal
  substeps. Memory grows linearly with the worlds and stays small beside a card's: XLA's buffer
  analysis of an 8-world rollout on CPU gives ours 81 KB of state + 98 KB of temporaries per
  world and Playground's 53 + 53 KB, which scale to ~6 GB and ~3.5 GB at 32,768 worlds, so no
  size is split into chunks; rows carry the process's `device_peak_bytes` where the backend
  reports it (GPU), to check that estimate.
- fingers locked: ours again with the 14 Dex3-1 finger joints welded (`robot.lock_fingers`: 14
  fewer joints and actuators, the same bodies, observation and action layout), in both parts as
  `psi0_jax@fingers_locked`; the summary's `*_speedup_fingers_locked` is its rate over the full
  model's at the same worlds in the same run (`--lock-fingers off` skips it).
- leg self-collision: ours again without the sole and shin capsules that collide left with
  right (`robot.leg_self_collision` off: 4 fewer collision pairs), as
  `psi0_jax@no_self_collision`; the summary's `*_ratio_self_collision` is ours over it, so a
  value below 1 is what the pairs cost (`--self-collision-cost off` skips it).
- ppo (for the same envs): env steps/s of whole PPO updates (rollout, GAE, epochs x minibatches
  of SGD): ours through `make_update_step`, Playground's env through brax's `ppo.train` (the
  trainer Playground ships recipes for), with the same worlds, unroll length, minibatches,
  epochs, network widths and activation, and updates per jitted call (brax: per training epoch).
  brax's own `training/sps` of each epoch after the first is what counts for it. Neither side
  randomises the model per world. Each auto-reset does what its trainer does by default: ours
  draws a fresh episode for every finished world (one kinematics pass per world per step),
  Playground's wrapper (`full_reset=False`) swaps in a cached first state.

Playground (`pip install --no-deps playground==0.2.0`, the `bench` extra) is optional: without
it only our rows run. How it is loaded, and why:
- its default config selects MJX's Warp backend (`impl="warp"`); we override it with
  `impl="jax"`, the backend our env uses and the only one installed (warp-lang is not);
- the class is built directly rather than through its registry's `load`, which would try to
  git-clone MuJoCo Menagerie for the meshes;
- its G1 XML points at Menagerie's meshes: they come from the assets package when its meshes are
  installed; otherwise (GPU machines carry the XML only) the mesh geoms and mesh assets are
  removed from the XML. They are visual only (contype = conaffinity = 0, density 0, and every
  body has an explicit <inertial>), so the physics does not change; the row says which;
- `import mujoco_playground` imports its dm_control suite, whose swimmer needs lxml, which
  neither our env nor the G1 task uses; where lxml is missing a stand-in module that fails on
  first use is registered for the import only (see `stand_in_lxml`).

On a CPU with few cores, run it pinned to one (`taskset -c 0 python -m ...`): jaxlib's CPU
Cholesky (MJX's Newton solver) splits batches over the same thread pool it runs on, and with two
such calls in flight on a two-thread pool both wait forever (seen at 32 worlds, 10 substeps).
A pool of one thread runs them inline.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import importlib.util
import statistics
import sys
import time
import types
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from psi0_jax.bench.common import device_name, print_table, time_calls, write_results
from psi0_jax.configs.envs import get_env_config
from psi0_jax.configs.ppo import PPOConfig
from psi0_jax.envs.g1.model import g1_assets_dir
from psi0_jax.runs.cli import run_main
from psi0_jax.system0.brax_compat import ensure_brax_compat
from psi0_jax.system0.locomotion import G1LocomotionEnv
from psi0_jax.system0.ppo import make_init, make_update_step

OURS = "psi0_jax"
PLAYGROUND = "playground"
PLAYGROUND_ENV = "G1JoystickFlatTerrain"
PLAYGROUND_PACKAGE = "mujoco_playground"

ENV_COLUMNS = ["bench", "impl", "num_worlds", "substeps", "sim_dt", "solver_iterations",
               "contacts", "first_call_s", "call_s", "env_steps_per_s", "physics_steps_per_s"]
PPO_COLUMNS = ["bench", "impl", "num_worlds", "substeps", "unroll_length", "num_minibatches",
               "first_call_s", "call_s", "env_steps_per_s"]


# ----------------------------------------------------------------------------------------------
# The environments under test
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class EnvUnderTest:
    impl: str  # row label: OURS, OURS@<n>sub, or PLAYGROUND
    env: Any  # unbatched env with reset(key) / step(state, action)
    action_size: int
    facts: dict[str, Any]  # timesteps, solver and sizes, copied into every row


def _model_facts(mj_model: mujoco.MjModel, mjx_model: mjx.Model, substeps: int,
                 ctrl_dt: float) -> dict[str, Any]:
    data = mjx.make_data(mjx_model)
    contact = getattr(getattr(data, "_impl", None), "contact", None)
    return {
        "substeps": int(substeps),
        "ctrl_dt": float(ctrl_dt),
        "sim_dt": float(mj_model.opt.timestep),
        "solver": mujoco.mjtSolver(mj_model.opt.solver).name,
        "solver_iterations": int(mj_model.opt.iterations),
        "ls_iterations": int(mj_model.opt.ls_iterations),
        "integrator": mujoco.mjtIntegrator(mj_model.opt.integrator).name,
        "nq": int(mj_model.nq), "nv": int(mj_model.nv), "nu": int(mj_model.nu),
        # Contact slots MJX evaluates every physics step (fixed at build time).
        "contacts": None if contact is None else int(contact.dist.shape[0]),
    }


def make_our_env(config_name: str = "g1_locomotion", n_substeps: int | None = None,
                 ctrl_dt: float | None = None, iterations: int | None = None,
                 ls_iterations: int | None = None, lock_fingers: bool | None = None,
                 leg_self_collision: bool | None = None) -> EnvUnderTest:
    """Our task from a registered env config, optionally at other control/physics timesteps,
    another solver budget (Newton iterations, line-search iterations per iteration), with
    the finger joints welded (`robot.lock_fingers`) or without the legs' self-collision pairs
    (`robot.leg_self_collision`)."""
    config = get_env_config(config_name)
    base = config.robot
    overrides = {"n_substeps": n_substeps, "ctrl_dt": ctrl_dt, "iterations": iterations,
                 "ls_iterations": ls_iterations, "lock_fingers": lock_fingers,
                 "leg_self_collision": leg_self_collision}
    robot = dataclasses.replace(base, **{k: v for k, v in overrides.items() if v is not None})
    config = dataclasses.replace(config, robot=robot)
    env = G1LocomotionEnv(config)
    # The name says what differs from the registered config, e.g. psi0_jax@10sub+solver3x5.
    tags = []
    if (robot.n_substeps, robot.ctrl_dt) != (base.n_substeps, base.ctrl_dt):
        tags.append(f"{robot.n_substeps}sub")
    if (robot.iterations, robot.ls_iterations) != (base.iterations, base.ls_iterations):
        tags.append(f"solver{robot.iterations}x{robot.ls_iterations}")
    if robot.lock_fingers != base.lock_fingers:
        tags.append("fingers_locked" if robot.lock_fingers else "fingers_free")
    if robot.leg_self_collision != base.leg_self_collision:
        tags.append("self_collision" if robot.leg_self_collision else "no_self_collision")
    impl = f"{OURS}@{'+'.join(tags)}" if tags else OURS
    facts = _model_facts(env.mj_model, env.sys, robot.n_substeps, env.dt)
    facts.update(env=f"G1LocomotionEnv({config_name})", meshes="n/a")
    return EnvUnderTest(impl, env, env.action_size, facts)


def playground_available() -> bool:
    return importlib.util.find_spec(PLAYGROUND_PACKAGE) is not None


@contextlib.contextmanager
def stand_in_lxml():
    """Let `import mujoco_playground` succeed without lxml (used only by its dm_control
    swimmer, never by the G1 task); any use of the stand-in raises."""
    if importlib.util.find_spec("lxml") is not None:
        yield
        return

    def missing(name):
        raise ImportError(f"lxml is not installed (lxml.etree.{name} was used)")

    etree = types.ModuleType("lxml.etree")
    etree.__getattr__ = missing
    lxml = types.ModuleType("lxml")
    lxml.etree = etree
    sys.modules.update({"lxml": lxml, "lxml.etree": etree})
    try:
        yield
    finally:
        for name in ("lxml", "lxml.etree"):
            sys.modules.pop(name, None)


def _import_playground():
    with stand_in_lxml():
        import mujoco_playground  # noqa: F401  (the package import runs every registry)
        from mujoco_playground._src.locomotion.g1 import base as g1_base
        from mujoco_playground._src.locomotion.g1 import g1_constants, joystick
    return g1_base, g1_constants, joystick


def _strip_meshes(xml: bytes) -> bytes:
    """The XML without mesh assets and without the geoms that draw them."""
    root = ET.fromstring(xml)
    for parent in list(root.iter()):
        for child in list(parent):
            if (child.tag == "mesh" and parent.tag == "asset") or (
                    child.tag == "geom" and "mesh" in child.attrib):
                parent.remove(child)
    return ET.tostring(root)


def _mesh_files(xml: bytes) -> list[str]:
    root = ET.fromstring(xml)
    return [Path(mesh.attrib["file"]).name for mesh in root.iter("mesh") if "file" in mesh.attrib]


def playground_assets(g1_constants) -> tuple[dict[str, bytes], str]:
    """Playground's G1 XMLs and textures, plus Menagerie's meshes from the assets package when
    they are there (else the XMLs lose their mesh geoms). Returns (assets, "menagerie"|"stripped").
    MuJoCo finds assets by file name, as Playground's own loader relies on."""
    xml_dir = Path(str(g1_constants.ROOT_PATH)) / "xmls"
    assets = {p.name: p.read_bytes() for p in xml_dir.glob("*.xml")}
    assets.update({p.name: p.read_bytes() for p in (xml_dir / "assets").glob("*") if p.is_file()})
    mesh_dir = g1_assets_dir() / "assets"
    wanted = {mesh for name, blob in assets.items() if name.endswith(".xml")
              for mesh in _mesh_files(blob)}
    if all((mesh_dir / name).is_file() for name in wanted):
        assets.update({name: (mesh_dir / name).read_bytes() for name in wanted})
        return assets, "menagerie"
    for name, blob in list(assets.items()):
        if name.endswith(".xml") and _mesh_files(blob):
            assets[name] = _strip_meshes(blob)
    return assets, "stripped"


def make_playground_env() -> EnvUnderTest:
    """Playground's G1 joystick task on flat terrain: its class and default config, with MJX's
    JAX implementation."""
    g1_base, g1_constants, joystick = _import_playground()
    assets, meshes = playground_assets(g1_constants)
    # The class reads its assets through this module function; hand it ours while it builds.
    original = g1_base.get_assets
    g1_base.get_assets = lambda: assets
    try:
        env = joystick.Joystick(task="flat_terrain", config=joystick.default_config(),
                                config_overrides={"impl": "jax"})
    finally:
        g1_base.get_assets = original
    facts = _model_facts(env.mj_model, env.mjx_model, env.n_substeps, env.dt)
    facts.update(env=PLAYGROUND_ENV, meshes=meshes)
    return EnvUnderTest(PLAYGROUND, env, env.action_size, facts)


# ----------------------------------------------------------------------------------------------
# Environment steps
# ----------------------------------------------------------------------------------------------


def _strip_weak_types(tree):
    # Python scalars in a reset or a step (e.g. a step counter of 0, a reward term of 0.0) come
    # out weakly typed, others not; a carry whose type changes between calls would compile the
    # rollout twice. Converting to the same dtype costs nothing once compiled.
    return jax.tree.map(lambda x: jnp.asarray(x, dtype=jnp.asarray(x).dtype), tree)


def bench_env_steps(target: EnvUnderTest, num_worlds: int, num_steps: int, repeats: int,
                    warmup: int = 1, seed: int = 0) -> dict[str, Any]:
    """Env and physics steps/s of `num_worlds` worlds stepped `num_steps` times per call."""
    env = target.env
    reset = jax.jit(lambda keys: _strip_weak_types(jax.vmap(env.reset)(keys)))
    step = jax.vmap(env.step)

    def rollout(state, key):
        def body(s, k):
            action = jax.random.uniform(k, (num_worlds, target.action_size), minval=-1.0,
                                        maxval=1.0)
            return _strip_weak_types(step(s, action)), None

        return jax.lax.scan(body, state, jax.random.split(key, num_steps))[0]

    rollout = jax.jit(rollout, donate_argnums=0)
    reset_key, run_key = jax.random.split(jax.random.PRNGKey(seed))
    holder = {"state": reset(jax.random.split(reset_key, num_worlds)), "calls": 0}

    def one_call():
        holder["state"] = rollout(holder["state"], jax.random.fold_in(run_key, holder["calls"]))
        holder["calls"] += 1
        return holder["state"].reward

    timing = time_calls(one_call, warmup=warmup, repeats=repeats)
    env_steps = num_worlds * num_steps
    env_rate = env_steps / timing["median_s"]
    facts = target.facts
    row = {"bench": "env_step", "impl": target.impl, "num_worlds": num_worlds,
           "steps_per_call": num_steps, **facts,
           "first_call_s": timing["first_call_s"], "call_s": timing["median_s"],
           "call_min_s": timing["min_s"], "call_max_s": timing["max_s"], "repeats": repeats,
           "env_steps_per_s": env_rate, "physics_steps_per_s": env_rate * facts["substeps"],
           # 1 unless a call after the first compiled again (a changing carry type).
           "compiled_variants": _cache_size(rollout)}
    return row


def device_peak_bytes() -> int | None:
    """Peak device memory this process has held so far (GPU; None where the backend does not
    say, as on CPU): with rows run from small to large, the largest row's shows the headroom."""
    stats = jax.devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else int(peak)


def _cache_size(fn) -> int | None:
    size = getattr(fn, "_cache_size", None)
    return size() if callable(size) else None


# ----------------------------------------------------------------------------------------------
# PPO end to end
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PPOShape:
    """What both trainers share: rollout shape, SGD shape, network widths."""

    num_envs: int
    unroll_length: int
    num_minibatches: int
    update_epochs: int
    updates_per_call: int  # updates per jitted call (brax: training steps per epoch)
    hidden_sizes: tuple[int, ...]
    episode_length: int = 1000
    activation: str = "silu"  # brax's network default (swish)

    @property
    def env_steps_per_update(self) -> int:
        return self.num_envs * self.unroll_length

    def check(self) -> None:
        if self.num_envs % self.num_minibatches:
            raise ValueError(f"brax needs num_envs ({self.num_envs}) divisible by "
                             f"num_minibatches ({self.num_minibatches})")


def bench_our_ppo(target: EnvUnderTest, shape: PPOShape, repeats: int,
                  seed: int = 0) -> dict[str, Any]:
    config = PPOConfig(num_envs=shape.num_envs, unroll_length=shape.unroll_length,
                       episode_length=shape.episode_length, update_epochs=shape.update_epochs,
                       num_minibatches=shape.num_minibatches, actor_hidden_sizes=shape.hidden_sizes,
                       critic_hidden_sizes=shape.hidden_sizes, activation=shape.activation,
                       seed=seed)
    holder = {"state": make_init(target.env, config)(jax.random.PRNGKey(seed))}
    update = make_update_step(target.env, config, shape.updates_per_call)

    def one_call():
        holder["state"], metrics = update(holder["state"])
        return metrics["loss/total"]

    timing = time_calls(one_call, warmup=1, repeats=repeats)
    env_steps = shape.updates_per_call * shape.env_steps_per_update
    row = _ppo_row(target, shape, timing["first_call_s"], timing["median_s"],
                   env_steps / timing["median_s"], repeats)
    row["compiled_variants"] = _cache_size(update)
    return row


def bench_playground_ppo(target: EnvUnderTest, shape: PPOShape, repeats: int,
                         seed: int = 0, wrap_env_fn: Any = None) -> dict[str, Any]:
    """brax's `ppo.train` on Playground's env: one compiling epoch, one warm-up epoch (where a
    second compilation would show), then `repeats` timed ones; brax times each epoch itself
    (`training/sps`). brax runs on one device (`max_devices_per_host=1`), as ours does, even
    where the host has several.

    `wrap_env_fn` defaults to Playground's `wrap_for_brax_training` (what its recipes use); a
    brax-API env (tests: the point mass) takes `psi0_jax.envs.wrappers.wrap_for_training`."""
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as brax_ppo


    if wrap_env_fn is None:
        from mujoco_playground import wrapper

        wrap_env_fn = wrapper.wrap_for_brax_training
    shape.check()
    ensure_brax_compat()
    skipped = 2  # the compiling epoch and a warm-up, as our side's first call and warm-up
    epochs = skipped + repeats
    epoch_steps = shape.updates_per_call * shape.env_steps_per_update
    reports: list[tuple[float, dict]] = []

    def report(step: int, metrics: dict) -> None:
        # Printed as they come, so a run cut short by a time limit shows how far brax got.
        reports.append((time.perf_counter(), dict(metrics)))
        print(f"[bench] brax ppo: {step} env steps after {reports[-1][0] - start:.1f} s"
              + (f", {float(metrics['training/sps']):.4g} env steps/s"
                 if "training/sps" in metrics else ""), flush=True)
    network_factory = functools.partial(
        ppo_networks.make_ppo_networks, policy_hidden_layer_sizes=shape.hidden_sizes,
        value_hidden_layer_sizes=shape.hidden_sizes, activation=getattr(jax.nn, shape.activation),
        policy_obs_key="state", value_obs_key="privileged_state")
    start = time.perf_counter()
    brax_ppo.train(
        environment=target.env, num_timesteps=epochs * epoch_steps, num_evals=1 + epochs,
        run_evals=False, num_resets_per_eval=0, max_devices_per_host=1, num_envs=shape.num_envs,
        episode_length=shape.episode_length, unroll_length=shape.unroll_length,
        batch_size=shape.num_envs // shape.num_minibatches, num_minibatches=shape.num_minibatches,
        num_updates_per_batch=shape.update_epochs, normalize_observations=True,
        wrap_env_fn=wrap_env_fn, network_factory=network_factory, seed=seed,
        progress_fn=report)
    total_s = time.perf_counter() - start
    rates = [float(m["training/sps"]) for _, m in reports if "training/sps" in m]
    if len(rates) != epochs:
        raise RuntimeError(f"brax reported {len(rates)} training epochs, expected {epochs}")
    rate = statistics.median(rates[skipped:])
    row = _ppo_row(target, shape, epoch_steps / rates[0], epoch_steps / rate, rate, repeats)
    row["trainer"] = "brax.training.agents.ppo.train"
    row["epoch_env_steps_per_s"] = rates  # every epoch, the compiling one first
    # Everything in the call (wrapping, init, every epoch), for the record.
    row["train_call_s"] = total_s
    return row


def _ppo_row(target, shape, first_call_s, call_s, rate, repeats) -> dict[str, Any]:
    return {"bench": "ppo", "impl": target.impl, "num_worlds": shape.num_envs, **target.facts,
            "trainer": "psi0_jax.system0.ppo.make_update_step",
            "unroll_length": shape.unroll_length, "num_minibatches": shape.num_minibatches,
            "update_epochs": shape.update_epochs, "updates_per_call": shape.updates_per_call,
            "env_steps_per_call": shape.updates_per_call * shape.env_steps_per_update,
            "hidden_sizes": list(shape.hidden_sizes), "activation": shape.activation,
            "first_call_s": first_call_s, "call_s": call_s, "repeats": repeats,
            "env_steps_per_s": rate, "physics_steps_per_s": rate * target.facts["substeps"]}


# ----------------------------------------------------------------------------------------------
# Summary
# ----------------------------------------------------------------------------------------------


def speedup(rows: list[dict], bench: str, ours: str, theirs: str = PLAYGROUND
            ) -> dict[str, Any] | None:
    """Our env steps/s over theirs, per common number of worlds, and at the largest one."""
    def rates(impl):
        return {r["num_worlds"]: r for r in rows if r["bench"] == bench and r["impl"] == impl}

    mine, other = rates(ours), rates(theirs)
    common = sorted(set(mine) & set(other))
    if not common:
        return None
    by_worlds = {str(n): mine[n]["env_steps_per_s"] / other[n]["env_steps_per_s"] for n in common}
    return {"ours": ours, "theirs": theirs,
            "ours_substeps": mine[common[0]]["substeps"],
            "theirs_substeps": other[common[0]]["substeps"],
            "by_num_worlds": by_worlds, "largest_common_num_worlds": common[-1],
            "at_largest": by_worlds[str(common[-1])]}


def summarize(rows: list[dict], equal_impl: str | None,
              equal_solver_impl: str | None = None,
              locked_impl: str | None = None,
              no_self_collision_impl: str | None = None) -> dict[str, Any]:
    """Speedups of ours over Playground: as configured, at their substeps (`equal_impl`) and at
    their substeps and solver budget (`equal_solver_impl`), where those rows were run; of
    ours with welded fingers (`locked_impl`) over ours with the full model; and of ours over
    ours without the legs' self-collision pairs (`no_self_collision_impl`)."""
    summary = {"env_speedup_vs_playground": speedup(rows, "env_step", OURS),
               "ppo_speedup_vs_playground": speedup(rows, "ppo", OURS)}
    if locked_impl is not None:
        summary["env_speedup_fingers_locked"] = speedup(rows, "env_step", locked_impl, OURS)
        summary["ppo_speedup_fingers_locked"] = speedup(rows, "ppo", locked_impl, OURS)
    if no_self_collision_impl is not None:
        for bench, name in (("env_step", "env"), ("ppo", "ppo")):
            summary[f"{name}_ratio_self_collision"] = speedup(rows, bench, OURS,
                                                               no_self_collision_impl)
    for suffix, impl in (("equal_substeps", equal_impl), ("equal_solver", equal_solver_impl)):
        if impl is not None:
            summary[f"env_speedup_vs_playground_{suffix}"] = speedup(rows, "env_step", impl)
            summary[f"ppo_speedup_vs_playground_{suffix}"] = speedup(rows, "ppo", impl)
    return summary


# ----------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------


def _ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v.strip()]


def main(argv: list[str] | None = None) -> list[dict]:
    on_gpu = jax.default_backend() == "gpu"
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--worlds", type=_ints,
                        default=[1024, 4096, 8192, 16384, 32768] if on_gpu else [8, 32],
                        help="comma-separated numbers of worlds for the env-step rows")
    parser.add_argument("--steps", type=int, default=100 if on_gpu else 20,
                        help="control steps per timed call")
    parser.add_argument("--repeats", type=int, default=3 if on_gpu else 2)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--env-config", default="g1_locomotion", help="our env config name")
    parser.add_argument("--playground", choices=("auto", "on", "off"), default="auto",
                        help="auto: run Playground's rows if the package is installed")
    parser.add_argument("--equal-substeps", choices=("auto", "off"), default="auto",
                        help="auto: also run ours at Playground's timesteps if substeps differ")
    parser.add_argument("--equal-solver", choices=("on", "off"), default="off",
                        help="on: also run ours at Playground's timesteps and solver budget "
                             "(Newton and line-search iterations), to split the per-substep "
                             "cost into model size and solver work")
    parser.add_argument("--lock-fingers", choices=("on", "off"), default="on",
                        help="on: also run ours with the finger joints welded "
                             "(robot.lock_fingers), reported against the full model")
    parser.add_argument("--self-collision-cost", choices=("on", "off"), default="on",
                        help="on: also run ours without the legs' self-collision pairs "
                             "(robot.leg_self_collision off), reported as ours over it")
    parser.add_argument("--parts", default="env,ppo", help="which of env,ppo to run")
    parser.add_argument("--ppo-worlds", type=_ints, default=[8192] if on_gpu else [8])
    parser.add_argument("--ppo-unroll", type=int, default=20)
    parser.add_argument("--ppo-minibatches", type=int, default=32 if on_gpu else 4)
    parser.add_argument("--ppo-epochs", type=int, default=4)
    parser.add_argument("--ppo-updates-per-call", type=int, default=4 if on_gpu else 1)
    parser.add_argument("--ppo-repeats", type=int, default=3 if on_gpu else 2)
    parser.add_argument("--ppo-hidden", type=lambda s: tuple(_ints(s)),
                        default=(512, 256, 128) if on_gpu else (32, 32),
                        help="hidden widths of both actor and critic (Playground's G1 recipe: "
                             "512,256,128)")
    parser.add_argument("--out", default="bench/results")
    parser.add_argument("--name", default="system0", help="results file stem")
    args = parser.parse_args(argv)
    parts = {p.strip() for p in args.parts.split(",") if p.strip()}
    if not parts <= {"env", "ppo"}:
        parser.error(f"--parts takes env and/or ppo, got {args.parts!r}")

    use_playground = args.playground == "on" or (args.playground == "auto"
                                                 and playground_available())
    print(f"[bench] System-0 on {device_name()}; playground: "
          f"{'yes' if use_playground else 'no (not installed or --playground off)'}", flush=True)
    targets = [make_our_env(args.env_config)]
    equal_impl = equal_solver_impl = locked_impl = no_self_collision_impl = None
    if args.lock_fingers == "on" and not targets[0].env.config.robot.lock_fingers:
        targets.append(make_our_env(args.env_config, lock_fingers=True))
        locked_impl = targets[-1].impl
    if (args.self_collision_cost == "on"
            and targets[0].env.config.robot.leg_self_collision):
        targets.append(make_our_env(args.env_config, leg_self_collision=False))
        no_self_collision_impl = targets[-1].impl
    if use_playground:
        # Ours (full, locked fingers, no self-collision), theirs, then ours at their
        # timesteps: a run cut short by a time limit keeps the main pairs (rows are written as
        # they come).
        theirs = make_playground_env()
        ours = targets[0]
        targets.append(theirs)
        if args.equal_substeps == "auto" and ours.facts["substeps"] != theirs.facts["substeps"]:
            targets.append(make_our_env(args.env_config, n_substeps=theirs.facts["substeps"],
                                        ctrl_dt=theirs.facts["ctrl_dt"]))
            equal_impl = targets[-1].impl
        their_solver = (theirs.facts["solver_iterations"], theirs.facts["ls_iterations"])
        our_solver = (ours.facts["solver_iterations"], ours.facts["ls_iterations"])
        if args.equal_solver == "on" and their_solver != our_solver:
            targets.append(make_our_env(args.env_config, n_substeps=theirs.facts["substeps"],
                                        ctrl_dt=theirs.facts["ctrl_dt"],
                                        iterations=their_solver[0],
                                        ls_iterations=their_solver[1]))
            equal_solver_impl = targets[-1].impl
    for t in targets:
        print(f"[bench] {t.impl}: {t.facts['env']}, {t.facts['substeps']} substeps of "
              f"{t.facts['sim_dt'] * 1e3:g} ms, {t.facts['solver']} x{t.facts['solver_iterations']}"
              f" (ls {t.facts['ls_iterations']}), nv {t.facts['nv']}, nu {t.facts['nu']}, "
              f"{t.facts['contacts']} contact slots, meshes {t.facts['meshes']}", flush=True)

    rows: list[dict] = []

    def record(row):
        row["device_peak_bytes"] = device_peak_bytes()
        rows.append(row)
        print(f"[bench] {row['bench']} {row['impl']} x{row['num_worlds']}: "
              f"{row['env_steps_per_s']:.4g} env steps/s "
              f"(first call {row['first_call_s']:.1f} s)", flush=True)
        # Written after every row, so a run cut short still leaves what it measured.
        write_results(args.name, rows, args.out,
                      summary=summarize(rows, equal_impl, equal_solver_impl, locked_impl,
                                        no_self_collision_impl))

    if "env" in parts:
        for num_worlds in args.worlds:
            for t in targets:
                record(bench_env_steps(t, num_worlds, args.steps, args.repeats, args.warmup))
    if "ppo" in parts:
        for num_worlds in args.ppo_worlds:
            shape = PPOShape(num_envs=num_worlds, unroll_length=args.ppo_unroll,
                             num_minibatches=args.ppo_minibatches, update_epochs=args.ppo_epochs,
                             updates_per_call=args.ppo_updates_per_call,
                             hidden_sizes=args.ppo_hidden)
            shape.check()
            for t in targets:
                bench = bench_playground_ppo if t.impl == PLAYGROUND else bench_our_ppo
                record(bench(t, shape, args.ppo_repeats))

    summary = summarize(rows, equal_impl, equal_solver_impl, locked_impl,
                        no_self_collision_impl)
    for bench, columns in (("env_step", ENV_COLUMNS), ("ppo", PPO_COLUMNS)):
        table = [r for r in rows if r["bench"] == bench]
        if table:
            print_table(table, columns)
            print()
    for name, value in summary.items():
        if value is not None:
            print(f"[bench] {name}: {value['at_largest']:.3g}x at {value['largest_common_num_worlds']}"
                  f" worlds ({value['ours_substeps']} vs {value['theirs_substeps']} substeps); "
                  + ", ".join(f"{k}: {v:.3g}x" for k, v in value["by_num_worlds"].items()))
    if rows:
        path = write_results(args.name, rows, args.out, summary=summary)
        print(f"[bench] wrote {path}")
    return rows


if __name__ == "__main__":
    run_main(main)
