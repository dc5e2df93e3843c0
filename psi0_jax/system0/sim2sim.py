"""Sim-to-sim: a System-0 policy trained in MJX, run in plain MuJoCo (`mujoco.mj_step`) on the CPU.

    python -m psi0_jax.system0.sim2sim --policy g1_walk          # or a run / export directory

A policy that only walks in the simulator it was trained in has learned that simulator's quirks.
This runs it in MuJoCo's C engine instead: the same model and solver settings, but another
implementation of contacts and constraints, stepped one world at a time with no JAX in the
physics. The policy observes exactly what its env gave it (`interface.actor_frame`, noise-free,
stacked as deep as its checkpoint says, on its own gait clock) and its actions mean the same
targets (`interface.LowerBodyActions`), one tick late if it trained with action latency; the
arms and hands hold the default pose, or any fixed upper-body pose given (`upper_body`). The
model is the full 43-actuator G1 even for a policy trained with welded fingers
(`robot.lock_fingers`).

The episode follows a fixed schedule of commands (`SCHEDULE`: stand, walk forward, walk sideways,
turn, walk back, stand) and `sim2sim.json` in the output folder records, per segment, the mean
absolute tracking error of vx, vy and the yaw rate, the pelvis height, and whether and when the
robot fell (the env's fall predicate).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import tyro
from jaxtyping import Array, Float

from psi0_jax.configs.rl import RLConfig
from psi0_jax.envs.g1 import interface
from psi0_jax.envs.g1.interface import ACTOR_FRAME, COMMANDS
from psi0_jax.envs.tasks.common import trained_action_delay
from psi0_jax.runs.cli import run_main
from psi0_jax.system0.checkpoint import config_from_assets, restore_policy
from psi0_jax.system0.locomotion import G1LocomotionEnv


@dataclasses.dataclass(frozen=True)
class Segment:
    """One stretch of the schedule: a velocity command held for `seconds`."""

    name: str
    seconds: float
    vx: float = 0.0  # m/s, heading frame
    vy: float = 0.0  # m/s
    yaw_rate: float = 0.0  # rad/s


SCHEDULE = (
    Segment("stand", 2.0),
    Segment("forward", 4.0, vx=0.5),
    Segment("sideways", 3.0, vy=0.3),
    Segment("turn", 3.0, yaw_rate=0.5),
    Segment("backward", 3.0, vx=-0.3),
    Segment("stand_again", 2.0),
)


def segment_command(segment: Segment, base_height: float) -> np.ndarray:
    """The 8 commands of `segment`: upright torso, `base_height`, its velocities. The target
    yaw is unused outside heading mode; the actor reads it as a heading error of zero."""
    command = np.zeros(COMMANDS.dim, np.float32)
    command[COMMANDS.slice("base_height")] = base_height
    command[COMMANDS.slice("base_velocity")] = (segment.vx, segment.vy, segment.yaw_rate)
    return command


class MuJoCoRunner:
    """One G1 world in plain MuJoCo driven by a System-0 policy, as its locomotion env drives
    it: `reset()`, then `step(command)` once per control period."""

    def __init__(self, policy: Any, params: Any, assets: dict[str, Any],
                 config: RLConfig | None = None, upper_body: np.ndarray | None = None):
        """`upper_body`: PD targets of the 28 upper-body joints (`UPPER_BODY_JOINTS_G1_36`
        order) held throughout; None holds the default pose."""
        config = config_from_assets(assets, "policy assets") if config is None else config
        # The full model always, also for a policy trained with welded fingers: it observes
        # the same frame and plays against the fingers' own dynamics here.
        robot = dataclasses.replace(config.g1.robot, visual_meshes=False, lock_fingers=False)
        self.env = G1LocomotionEnv(dataclasses.replace(config.g1, robot=robot))
        self.model = self.env.mj_model
        self.data = mujoco.MjData(self.model)
        self.obs_history = int(assets["obs_history"])
        self.actor_key = assets.get("actor_obs_key", "state")
        env = self.env
        addr = env._addr
        self._addr = addr
        self.upper_body = np.asarray(env._default_upper if upper_body is None else upper_body,
                                     np.float32)
        if self.upper_body.shape != env._default_upper.shape:
            raise ValueError(f"upper_body has shape {self.upper_body.shape}, expected "
                             f"{env._default_upper.shape} (UPPER_BODY_JOINTS_G1_36)")
        delayed = bool(trained_action_delay(assets))

        def act(history, qpos, qvel, xmat, command, last_action, step):
            view = _DataView(qpos=qpos, qvel=qvel, xmat=xmat.reshape(-1, 3, 3))
            frame = interface.actor_frame(
                view, addr, env._pelvis, jnp.asarray(env._default_lower),
                jnp.asarray(env._default_upper), command, last_action,
                env.gait_clock.phase(step, command))
            history = jnp.where(step == 0, jnp.tile(frame, self.obs_history),
                                interface.stack_frame(history, frame))
            action = env.actions.clip_action(policy(params, {self.actor_key: history}))
            applied = last_action if delayed else action  # the latency it trained under
            return env.actions.target(command, applied), action, history

        self._act = jax.jit(act)

    def reset(self, command: np.ndarray) -> None:
        """The env's nominal start: the command's reference pose, feet on the floor, at rest."""
        env, data, addr = self.env, self.data, self._addr
        mujoco.mj_resetData(self.model, data)
        data.qpos[:] = env._qpos0
        data.qpos[addr.upper_qpos] = self.upper_body
        data.qpos[addr.lower_qpos] = np.asarray(env.reference_pose(jnp.asarray(command)))
        reference = env.actions.reference
        if reference is not None:
            height = np.clip(command[COMMANDS.slice("base_height")][0],
                             float(reference.squat_heights.min()), reference.standing_height)
            data.qpos[addr.root_qpos + 2] += height - reference.standing_height
        mujoco.mj_forward(self.model, data)
        self._history = np.zeros(self.obs_history * ACTOR_FRAME.dim, np.float32)
        self._last_action = np.zeros(env.action_size, np.float32)
        self._step = 0

    def step(self, command: np.ndarray) -> None:
        env, data, addr = self.env, self.data, self._addr
        target, action, history = self._act(
            self._history, data.qpos.astype(np.float32), data.qvel.astype(np.float32),
            data.xmat.astype(np.float32), jnp.asarray(command), self._last_action,
            jnp.asarray(self._step, jnp.int32))
        data.ctrl[addr.lower_act] = np.asarray(target)
        data.ctrl[addr.upper_act] = self.upper_body
        for _ in range(env.config.robot.n_substeps):
            mujoco.mj_step(self.model, data)
        self._history, self._last_action = np.asarray(history), np.asarray(action)
        self._step += 1

    def measure(self) -> dict[str, float]:
        """The pelvis's height, tilt, and heading-frame velocities now."""
        env, data, addr = self.env, self.data, self._addr
        pelvis = data.xmat[env._pelvis].reshape(3, 3)
        heading = np.asarray(interface.rotation_z(interface.yaw_of(jnp.asarray(pelvis))))
        root = addr.root_qvel
        velocity = heading.T @ data.qvel[root:root + 3]
        return {
            "height": float(data.qpos[addr.root_qpos + 2]),
            "tilt": float(np.arccos(np.clip(pelvis[2, 2], -1.0, 1.0))),
            "vx": float(velocity[0]), "vy": float(velocity[1]),
            "yaw_rate": float((pelvis @ data.qvel[root + 3:root + 6])[2]),
        }


@dataclasses.dataclass(frozen=True)
class _DataView:
    """The fields of physics state `interface.actor_frame` reads, from MuJoCo's arrays."""

    qpos: Float[Array, " nq"]
    qvel: Float[Array, " nv"]
    xmat: Float[Array, "nbody 3 3"]


def run_schedule(runner: MuJoCoRunner, schedule: tuple[Segment, ...] = SCHEDULE,
                 base_height: float | None = None) -> dict[str, Any]:
    """Play `schedule` once in `runner`'s world; the results of the module docstring. The
    episode stops at a fall."""
    cfg = runner.env.config
    if base_height is None:  # the height the robot stands at in its default pose
        reference = runner.env.actions.reference
        base_height = float(reference.standing_height if reference is not None
                            else runner.env._qpos0[runner._addr.root_qpos + 2])
    height = base_height
    runner.reset(segment_command(schedule[0], height))
    ctrl_dt = runner.env.dt
    segments, fell_at, elapsed = [], None, 0.0
    for segment in schedule:
        command = segment_command(segment, height)
        errors: dict[str, list[float]] = {"vx": [], "vy": [], "yaw_rate": [], "height": []}
        for _ in range(round(segment.seconds / ctrl_dt)):
            runner.step(command)
            elapsed += ctrl_dt
            now = runner.measure()
            if now["height"] < cfg.fall_height or now["tilt"] > cfg.fall_tilt:
                fell_at = elapsed
                break
            for dim, want in (("vx", segment.vx), ("vy", segment.vy),
                              ("yaw_rate", segment.yaw_rate)):
                errors[dim].append(abs(now[dim] - want))
            errors["height"].append(now["height"])
        segments.append({
            "name": segment.name, "command": {"vx": segment.vx, "vy": segment.vy,
                                              "yaw_rate": segment.yaw_rate},
            **{f"error/{dim}": float(np.mean(values)) if values else math.nan
               for dim, values in errors.items() if dim != "height"},
            "height_mean": float(np.mean(errors["height"])) if errors["height"] else math.nan,
            "steps": len(errors["vx"]),
        })
        if fell_at is not None:
            break
    return {"engine": f"mujoco {mujoco.__version__} (mj_step)", "ctrl_dt": ctrl_dt,
            "physics_dt": float(runner.model.opt.timestep), "base_height": height,
            "fell": fell_at is not None, "fell_at_s": fell_at,
            "seconds": elapsed, "segments": segments}


@dataclasses.dataclass(frozen=True)
class Sim2SimArgs:
    """Run a System-0 policy in plain MuJoCo through a fixed command schedule."""

    policy: str  # run or export directory, or a shipped policy's name
    out: str = ""  # folder for sim2sim.json; "" = the policy's directory when writable, else .


def main(argv: list[str] | None = None) -> None:
    args = tyro.cli(Sim2SimArgs, args=argv, prog="python -m psi0_jax.system0.sim2sim")
    policy, params, assets = restore_policy(args.policy)
    results = run_schedule(MuJoCoRunner(policy, params, assets))
    results["policy"] = args.policy
    out = args.out or (args.policy if os.access(args.policy, os.W_OK) else ".")
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, "sim2sim.json")
    clean = json.loads(json.dumps(results), parse_constant=lambda _: None)  # NaN -> null
    with open(path, "w") as f:
        json.dump(clean, f, indent=2)
    status = f"fell after {results['fell_at_s']:.2f} s" if results["fell"] else "did not fall"
    print(f"[psi0_jax.system0] plain MuJoCo, {results['seconds']:.1f} s of commands: {status}"
          f" -> {path}")
    for segment in results["segments"]:
        print(f"  {segment['name']:>12}: |vx| err {segment['error/vx']:.3f}, |vy| err "
              f"{segment['error/vy']:.3f}, |yaw rate| err {segment['error/yaw_rate']:.3f}, "
              f"height {segment['height_mean']:.3f} m")


if __name__ == "__main__":
    run_main(main)
