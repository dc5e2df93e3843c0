"""Evaluation of System-0 policies: seeded parallel episodes, tracking errors, `eval.json`, video.

`python -m psi0_jax.system0.evaluate --run-dir runs/rl/debug` (`make eval-rl CONFIG=debug`) loads the
newest checkpoint of a run from its directory alone, rebuilds the env from the saved config,
evaluates the deterministic policy and renders one rollout into the run directory. A run trained
with welded fingers (`g1.robot.lock_fingers`) is evaluated on the full 43-actuator model, where
it will run (its observation layout is the same); `--full-model False` (or the run's
`evaluation.full_model = False`, `--evaluation.no-full-model` when training) keeps the locked
training model. `eval.json` says which model
under `model` ("full" or "fingers_locked").

`evaluate(env, policy_fn, num_episodes, seed)` runs `num_episodes` worlds in one jitted
`lax.scan` (vmapped over worlds; no auto-reset: each world plays exactly one episode, which ends
at the first `done` or at the time limit). The returned dict (and `eval.json`) holds:

- `num_episodes`, `episode_length` (the time limit), `seed`;
- `episode/return_mean`, `episode/return_std`, `episode/length_mean` (steps, the ending step
  included), `episode/fall_rate` (fraction of episodes that ended before the time limit: for the
  G1 a fall), `episode/nonfinite_reset_rate` (episodes ended by a diverged physics state);
- `reward/<name>`: each reward term's mean per step while alive;
- `metric/<name>`: the env's other per-step metrics, likewise (the point mass's `distance`);
- G1 locomotion only, for each of the 8 commands in g1_36 order (`torso_roll`, `torso_pitch`,
  `torso_yaw`, `base_height`, `vx`, `vy`, `yaw_rate`, `target_yaw`):
  `tracking_error/<dim>` (mean absolute error, in the command's unit) and `tracking_rmse/<dim>`,
  over alive steps, comparing the command in force during a step with what was measured after
  it, in the frames the env rewards (velocities in the pelvis heading frame, torso angles
  relative to it). The target-yaw error only counts heading-mode steps (elsewhere the target
  follows the robot); `tracking/heading_mode_fraction` says how many there were. NaN (null in
  JSON) where no step qualified. Next to each, `still_error/<dim>`: the same mean absolute
  error for a robot that holds its reset pose (zero velocity, its first heading and height), on
  the same steps: a tracking error is only as good as its distance below this baseline. For
  the three velocities, `tracking_gain/<dim>`: the least-squares slope of the measured velocity
  on the commanded one over alive steps, 1 for a robot that follows, 0 for one that ignores the
  command (a mean error alone cannot tell a sluggish robot from a noisy one);
- G1 locomotion only, where the falls happen, each against how common that moment is among
  alive steps: `fall/count`, `fall/step_median`, `fall/within_1s_of_push_fraction` (falls whose
  last push came at most 1 s before) against `steps/within_1s_of_push_fraction`, and
  `fall/while_standing_fraction` (falls under a standing command) against
  `steps/standing_fraction`. A fall fraction well above its step fraction names the cause.
  `fall/per_walking_minute` and `fall/per_standing_minute` are the falls under a moving and a
  standing command per minute of alive time under one (NaN where there was none).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import tyro
from brax.envs.base import Env
from jaxtyping import Array, Float

from psi0_jax.configs.rl import RLConfig
from psi0_jax.configs.tasks import TASK_CONFIGS, get_task_config
from psi0_jax.envs import render as rendering
from psi0_jax.envs.g1 import constants as c
from psi0_jax.envs.g1.interface import COMMANDS, roll_pitch_yaw, rotation_z, wrap_angle
from psi0_jax.envs.render import RenderError
from psi0_jax.runs.checkpoints import CheckpointError
from psi0_jax.runs.cli import run_main, use_compilation_cache
from psi0_jax.system0.checkpoint import config_from_assets, load_policy, restore_policy
from psi0_jax.system0.environments import make_env
from psi0_jax.system0.locomotion import G1LocomotionEnv

__all__ = ["COMMAND_DIMS", "evaluate", "evaluate_run", "load_policy", "restore_policy",
           "write_eval"]

PolicyFn = Callable[[Any], Array]

# Sub-dimension names of each field of the System-0 command layout.
_COMMAND_FIELD_DIMS = {
    "torso_rpy": ("torso_roll", "torso_pitch", "torso_yaw"),
    "base_height": ("base_height",),
    "base_velocity": ("vx", "vy", "yaw_rate"),
    "target_yaw": ("target_yaw",),
}
_ANGLE_DIMS = ("torso_roll", "torso_pitch", "torso_yaw", "target_yaw")
PUSH_WINDOW_S = 1.0  # a fall this soon after a push counts as one after a push


# The commanded quantities that are velocities: 0 for a robot at rest.
_VELOCITY_DIMS = ("vx", "vy", "yaw_rate")


def _command_dims() -> tuple[str, ...]:
    names: list[str] = []
    for field, width in COMMANDS.fields:
        dims = _COMMAND_FIELD_DIMS.get(field)
        if dims is None or len(dims) != width:
            raise KeyError(f"command layout field {field!r} (width {width}) has no evaluation "
                           "names; add it to _COMMAND_FIELD_DIMS")
        names.extend(dims)
    return tuple(names)


COMMAND_DIMS = ("torso_roll", "torso_pitch", "torso_yaw", "base_height", "vx", "vy", "yaw_rate",
                "target_yaw")


# ----------------------------------------------------------------------------------------------
# G1 command tracking
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class G1CommandTracker:
    """Measures, for one world, the 8 commanded quantities in the command layout's order.

    Addresses come from joint and body names (the constants module), never from the env's
    private fields, so this stays right when the env's internals move.
    """

    pelvis: int
    torso: int
    root_qpos: int
    root_qvel: int
    angle_mask: np.ndarray  # [8] True where the dimension is an angle (errors wrap)

    @classmethod
    def for_env(cls, env: Any) -> G1CommandTracker:
        m = env.mj_model
        dims = _command_dims()
        if dims != COMMAND_DIMS:
            raise KeyError(f"command layout order {dims} differs from {COMMAND_DIMS}")
        return cls(
            pelvis=int(c.body_ids(m, [c.PELVIS_BODY])[0]),
            torso=int(c.body_ids(m, [c.TORSO_BODY])[0]),
            root_qpos=int(c.joint_indices(m, [c.ROOT_JOINT], "qpos")[0]),
            root_qvel=int(c.joint_indices(m, [c.ROOT_JOINT], "qvel")[0]),
            angle_mask=np.array([d in _ANGLE_DIMS for d in dims]),
        )

    def measure(self, data: Any) -> Float[Array, "8"]:
        # reshape: mjx.Data holds [nbody, 3, 3] rotations, mujoco.MjData flat [nbody, 9].
        pelvis_rot = jnp.reshape(data.xmat[self.pelvis], (3, 3))
        torso_rot = jnp.reshape(data.xmat[self.torso], (3, 3))
        yaw = jnp.arctan2(pelvis_rot[1, 0], pelvis_rot[0, 0])
        heading_rot = rotation_z(yaw)
        # Free joint: linear velocity in the world frame, angular velocity in the body frame.
        velocity = heading_rot.T @ data.qvel[self.root_qvel:self.root_qvel + 3]
        yaw_rate = (pelvis_rot @ data.qvel[self.root_qvel + 3:self.root_qvel + 6])[2]
        torso_rpy = roll_pitch_yaw(heading_rot.T @ torso_rot)
        height = data.qpos[self.root_qpos + 2]
        return jnp.concatenate([torso_rpy, height[None], velocity[:2], yaw_rate[None],
                                yaw[None]])

    def error(self, command: Float[Array, "8"], data: Any) -> Float[Array, "8"]:
        """measured - commanded; angle differences wrapped into [-pi, pi]."""
        return self.difference(self.measure(data), command)

    def difference(self, measured: Float[Array, "8"], command: Float[Array, "8"]
                   ) -> Float[Array, "8"]:
        difference = measured - command
        return jnp.where(self.angle_mask, wrap_angle(difference), difference)

    def still(self, data: Any) -> Float[Array, "8"]:
        """What a robot that holds the pose of `data` measures: its torso angles, height and
        heading, at zero velocity."""
        velocity = np.isin(np.array(COMMAND_DIMS), _VELOCITY_DIMS)
        return jnp.where(velocity, 0.0, self.measure(data))


# ----------------------------------------------------------------------------------------------
# Evaluation
# ----------------------------------------------------------------------------------------------


def _is_g1_locomotion(env: Env) -> bool:
    return isinstance(env, G1LocomotionEnv)


def default_episode_length(env: Env) -> int:
    config = getattr(env, "config", None)
    if config is not None and hasattr(config, "episode_length"):
        return int(config.episode_length)
    raise ValueError(f"{type(env).__name__} has no config.episode_length; pass episode_length")


def make_rollout(env: Env, apply_fn: Callable[[Any, Any], Array], episode_length: int,
                 to_qpos: Callable[[Any], Array] | None = None
                 ) -> Callable[[Any, Array], dict[str, Array]]:
    """A jitted `run(params, reset_keys [N, 2]) -> records [T, N]`: one episode per key, each
    world alive until its first `done`, actions `apply_fn(params, batched obs)`. The policy's
    parameters are an argument, so evaluating a policy as it trains compiles once. With
    `to_qpos` (pipeline state -> joint positions), `records["qpos"]` [T + 1, nq] also holds the
    first world's trajectory, reset state included."""
    tracker = G1CommandTracker.for_env(env) if _is_g1_locomotion(env) else None
    reset = jax.vmap(env.reset)
    step = jax.vmap(env.step)

    @jax.jit
    def run(params: Any, reset_keys: Array) -> dict[str, Array]:
        state = reset(reset_keys)
        still = None if tracker is None else jax.vmap(tracker.still)(state.pipeline_state)

        def body(carry, _):
            state, alive, since_push = carry
            next_state = step(state, apply_fn(params, state.obs))
            record = {
                "alive": alive,  # before this step: it counts toward the episode
                "reward": next_state.reward,
                "done": next_state.done,
                "metrics": next_state.metrics,
            }
            if tracker is not None:
                # The command in force during the step, against what the step produced.
                record["command_error"] = jax.vmap(tracker.error)(
                    state.info["command"], next_state.pipeline_state)
                record["still_error"] = jax.vmap(tracker.difference)(still, state.info["command"])
                record["heading_mode"] = state.info["heading_mode"]
                record["moving"] = jax.vmap(env.is_moving_command)(state.info["command"])
                # Seconds from the latest push (made at the start of a step) to this step's end.
                since_push = jnp.where(jax.vmap(env.push_due)(state.info), 0.0,
                                       since_push) + env.dt
                record["since_push"] = since_push
            if to_qpos is not None:
                record["qpos"] = to_qpos(jax.tree.map(lambda x: x[0], next_state.pipeline_state))
            return (next_state, alive & (next_state.done == 0), since_push), record

        alive = jnp.ones(reset_keys.shape[0], dtype=bool)
        since_push = jnp.full(reset_keys.shape[0], jnp.inf)
        _, records = jax.lax.scan(body, (state, alive, since_push), None, length=episode_length)
        if to_qpos is not None:
            first = to_qpos(jax.tree.map(lambda x: x[0], state.pipeline_state))
            records["qpos"] = jnp.concatenate([first[None], records["qpos"]])
        return records

    return run


def rollout_episodes(env: Env, policy_fn: PolicyFn, num_episodes: int, episode_length: int,
                     seed: int, to_qpos: Callable[[Any], Array] | None = None) -> dict[str, Any]:
    """Per-step records [T, N] of `num_episodes` seeded episodes (host arrays; see
    `make_rollout`, whose `qpos` record lets the video reuse this compiled rollout)."""
    run = make_rollout(env, lambda _, obs: policy_fn(obs), episode_length, to_qpos)
    records = run(None, jax.random.split(jax.random.PRNGKey(seed), num_episodes))
    return jax.tree.map(np.asarray, jax.device_get(records))


def _masked_mean(values: np.ndarray, mask: np.ndarray) -> float:
    count = mask.sum()
    return float((values * mask).sum() / count) if count > 0 else math.nan


def _gain(command: np.ndarray, measured: np.ndarray, mask: np.ndarray) -> float:
    """Least-squares slope of `measured` on `command` over the masked entries (NaN without
    spread in the command)."""
    weight = mask.astype(np.float64)
    count = weight.sum()
    if count == 0:
        return math.nan
    command_mean = (command * weight).sum() / count
    measured_mean = (measured * weight).sum() / count
    spread = ((command - command_mean) ** 2 * weight).sum()
    if spread <= 1e-12:
        return math.nan
    return float(((command - command_mean) * (measured - measured_mean) * weight).sum() / spread)


def summarize_episodes(records: dict[str, Any], episode_length: int, seed: int,
                       step_s: float = math.nan) -> dict[str, float]:
    """The module docstring's keys from per-step records [T, N]; `step_s` (seconds per env
    step) turns fall counts into rates per minute."""
    alive = records["alive"].astype(np.float64)  # [T, N]
    num_episodes = alive.shape[1]
    ended = (records["done"] > 0) & (alive > 0)
    terminated = ended.any(axis=0)
    metrics = records["metrics"]
    nonfinite = np.zeros_like(terminated)
    if "nonfinite_resets" in metrics:
        nonfinite = ((metrics["nonfinite_resets"] > 0) & ended).any(axis=0)
    returns = (records["reward"] * alive).sum(axis=0)
    results: dict[str, float] = {
        "num_episodes": num_episodes,
        "episode_length": episode_length,
        "seed": seed,
        "episode/return_mean": float(returns.mean()),
        "episode/return_std": float(returns.std()),
        "episode/length_mean": float(alive.sum(axis=0).mean()),
        "episode/fall_rate": float((terminated & ~nonfinite).mean()),
        "episode/nonfinite_reset_rate": float(nonfinite.mean()),
    }
    for name, values in sorted(metrics.items()):
        if name == "nonfinite_resets":
            continue
        key = name if name.startswith("reward/") else f"metric/{name}"
        results[key] = _masked_mean(values, alive)
    if "command_error" in records:
        error = records["command_error"]  # [T, N, 8]
        heading = records["heading_mode"] > 0
        for i, dim in enumerate(COMMAND_DIMS):
            mask = alive * heading if dim == "target_yaw" else alive
            results[f"tracking_error/{dim}"] = _masked_mean(np.abs(error[..., i]), mask)
            mean_square = _masked_mean(error[..., i] ** 2, mask)
            results[f"tracking_rmse/{dim}"] = math.sqrt(mean_square) if mean_square >= 0 \
                else math.nan
            if "still_error" in records:
                results[f"still_error/{dim}"] = _masked_mean(
                    np.abs(records["still_error"][..., i]), mask)
            if "still_error" in records and dim in _VELOCITY_DIMS:
                # At rest a velocity is 0, so the still error is -command exactly.
                command = -records["still_error"][..., i]
                results[f"tracking_gain/{dim}"] = _gain(command, command + error[..., i], alive)
        results["tracking/heading_mode_fraction"] = _masked_mean(heading, alive)
    if "since_push" in records:
        results.update(_where_falls_happen(records, alive, ended, terminated & ~nonfinite,
                                           step_s))
    return results


def _where_falls_happen(records: dict[str, Any], alive: np.ndarray, ended: np.ndarray,
                        fell: np.ndarray, step_s: float) -> dict[str, float]:
    """The `fall/` and `steps/` keys of the module docstring: each fall's moment (its push
    history and command) against the share of alive steps with the same property."""
    fall_step = np.argmax(ended, axis=0)[fell]  # first ending step of each fallen episode
    fallen = np.flatnonzero(fell)
    after_push = records["since_push"] <= PUSH_WINDOW_S  # [T, N]
    standing = records["moving"] == 0
    count = len(fallen)
    share = lambda flags: float(flags[fall_step, fallen].mean()) if count else math.nan

    def per_minute(flags: np.ndarray) -> float:
        minutes = (flags * alive).sum() * step_s / 60.0
        falls = flags[fall_step, fallen].sum() if count else 0
        return float(falls / minutes) if minutes > 0 else math.nan

    return {
        "fall/count": count,
        "fall/step_median": float(np.median(fall_step)) if count else math.nan,
        "fall/within_1s_of_push_fraction": share(after_push),
        "fall/while_standing_fraction": share(standing),
        "fall/per_walking_minute": per_minute(~standing),
        "fall/per_standing_minute": per_minute(standing),
        "steps/within_1s_of_push_fraction": _masked_mean(after_push, alive),
        "steps/standing_fraction": _masked_mean(standing, alive),
    }


def evaluate(env: Env, policy_fn: PolicyFn, num_episodes: int, seed: int,
             episode_length: int | None = None) -> dict[str, float]:
    """Run `num_episodes` seeded episodes of the raw env under `policy_fn` (batched obs in,
    batched actions out) and summarise them; the keys are listed in this module's docstring."""
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    episode_length = default_episode_length(env) if episode_length is None else episode_length
    records = rollout_episodes(env, policy_fn, num_episodes, episode_length, seed)
    return summarize_episodes(records, episode_length, seed, getattr(env, "dt", math.nan))


def write_eval(path: str, results: dict[str, Any]) -> str:
    """JSON with NaN written as null (strict JSON readers reject NaN)."""
    clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
             for k, v in results.items()}
    tmp_path = path + ".partial"
    with open(tmp_path, "w") as f:
        json.dump(clean, f, indent=2, sort_keys=True)
    os.replace(tmp_path, path)
    return path


def undisturbed(config: RLConfig) -> RLConfig:
    """The G1 run's config without the per-step disturbances of training (pushes, observation
    noise, action latency): the conditions of a robot standing in a quiet lab."""
    if config.env_name != "g1_locomotion":
        raise ValueError(f"only the G1 has disturbances to switch off, not {config.env_name!r}")
    quiet = dataclasses.replace(config.g1.randomization, push_velocity=0.0, obs_noise_level=0.0,
                                action_delay_steps=0)
    return dataclasses.replace(config, g1=dataclasses.replace(config.g1, randomization=quiet))


def in_task_physics(config: RLConfig, task_name: str) -> RLConfig:
    """The G1 run's config in the physics of task config `task_name` (`configs.tasks`): that
    task's robot (timestep, solver budget, gains, the full model) stepped at the run's own
    control period, so each policy tick spans as many physics steps as it does under the task.
    Everything else (commands, disturbances, rewards) stays the run's. A task whose physics
    rate is not a whole multiple of the run's control rate is refused, naming both."""
    if config.env_name != "g1_locomotion":
        raise ValueError(f"only a G1 run has task physics to run in, not {config.env_name!r}")
    task = get_task_config(task_name).task
    ctrl_dt = config.g1.robot.ctrl_dt
    substeps = task.physics_hz * ctrl_dt
    if abs(substeps - round(substeps)) > 1e-6 or round(substeps) < 1:
        raise ValueError(f"task {task_name!r}: its physics rate {task.physics_hz:g} Hz "
                         "(task.robot.n_substeps / task.robot.ctrl_dt) is not a whole multiple "
                         f"of the run's control rate {1.0 / ctrl_dt:g} Hz (g1.robot.ctrl_dt)")
    robot = dataclasses.replace(task.robot, ctrl_dt=ctrl_dt, n_substeps=round(substeps))
    return dataclasses.replace(config, g1=dataclasses.replace(config.g1, robot=robot))


def evaluation_model(config: RLConfig, full_model: bool | None = None) -> RLConfig:
    """The config of the env a run is evaluated on: its own, except that a run trained with
    welded fingers goes to the full model unless `full_model` (None: the run's
    `evaluation.full_model`) is False."""
    full = config.evaluation.full_model if full_model is None else full_model
    if not (config.fingers_locked and full):
        return config
    robot = dataclasses.replace(config.g1.robot, lock_fingers=False)
    return dataclasses.replace(config, g1=dataclasses.replace(config.g1, robot=robot))


def evaluate_run(run_dir: str, env: Env | None = None, step: int | None = None,
                 num_episodes: int | None = None, seed: int | None = None,
                 render: bool | None = None, nominal: bool = False,
                 full_model: bool | None = None, task_physics: str = ""
                 ) -> tuple[str, str | None]:
    """Evaluate a run's checkpoint (newest by default) and render one rollout; unset arguments
    come from the run's saved `evaluation` config. `nominal` switches the training disturbances
    off (see `undisturbed`) and writes `eval_nominal.json` instead of `eval.json`; `full_model`
    picks the model of a run trained with welded fingers (see `evaluation_model`);
    `task_physics`, a task config name, runs it in that task's physics (see `in_task_physics`)
    and appends `_physics_<name>` to the file names. Returns (eval json path, video path|None)."""
    policy_fn, assets = load_policy(run_dir, step)
    config = config_from_assets(assets, run_dir)
    settings = config.evaluation
    if nominal:
        if env is not None:
            raise ValueError("pass either env or nominal=True: a given env keeps its disturbances")
        config = undisturbed(config)
    evaluated = evaluation_model(config, full_model)
    if task_physics:
        # The tasks simulate the full model, whatever the run trained on.
        evaluated = in_task_physics(evaluated, task_physics)
    if env is not None and evaluated != config:
        raise ValueError("pass either env or another model (the full model of a run trained "
                         "with welded fingers, or a task's physics): a given env is not rebuilt")
    if env is None:
        env = make_env(evaluated)
    num_episodes = settings.num_episodes if num_episodes is None else num_episodes
    seed = settings.seed if seed is None else seed
    render = settings.render if render is None else render
    episode_length = settings.episode_length or config.env_episode_length
    view = None
    if render:
        view = rendering.view_of(env)
    # The video shows the first evaluation episode when it is long enough: one compile, not two
    # (an MJX rollout compiles for tens of seconds).
    reuse = view is not None and settings.video_steps <= episode_length
    records = rollout_episodes(env, policy_fn, num_episodes, episode_length, seed,
                               to_qpos=view[1] if reuse else None)
    results = summarize_episodes(records, episode_length, seed, getattr(env, "dt", math.nan))
    results["checkpoint_update"] = assets["checkpoint_step"]
    results["env_name"] = assets["env_name"]
    results["disturbances"] = "none" if nominal else "training"
    if evaluated.env_name == "g1_locomotion":
        results["model"] = "fingers_locked" if evaluated.fingers_locked else "full"
        robot = evaluated.g1.robot
        results["physics"] = {"task": task_physics or None, "timestep": robot.physics_dt,
                              "n_substeps": robot.n_substeps, "iterations": robot.iterations,
                              "ls_iterations": robot.ls_iterations}
    name = ("eval_nominal" if nominal else "eval") + (f"_physics_{task_physics}"
                                                      if task_physics else "")
    eval_path = write_eval(os.path.join(run_dir, f"{name}.json"), results)
    print(f"[psi0_jax.system0] update {assets['checkpoint_step']}: return "
          f"{results['episode/return_mean']:.3f}, fall rate {results['episode/fall_rate']:.2f}, "
          f"length {results['episode/length_mean']:.1f} -> {eval_path}", flush=True)
    if results.get("fall/count"):
        print(f"[psi0_jax.system0] {results['fall/count']} falls: "
              f"{results['fall/within_1s_of_push_fraction']:.0%} within 1 s of a push "
              f"({results['steps/within_1s_of_push_fraction']:.0%} of steps), "
              f"{results['fall/while_standing_fraction']:.0%} while standing "
              f"({results['steps/standing_fraction']:.0%} of steps)", flush=True)
    if "still_error/vx" in results:
        print("[psi0_jax.system0] tracking error (standing-still baseline): " + ", ".join(
            f"{dim} {results[f'tracking_error/{dim}']:.3f} ({results[f'still_error/{dim}']:.3f})"
            for dim in COMMAND_DIMS), flush=True)
        print("[psi0_jax.system0] tracking gain (measured on commanded velocity, 1 follows): "
              + ", ".join(f"{dim} {results[f'tracking_gain/{dim}']:.2f}"
                          for dim in _VELOCITY_DIMS), flush=True)
    video_path = None
    if view is not None:
        path = os.path.join(run_dir, name.replace("eval", "rollout", 1) + ".mp4")
        size = {"width": settings.video_width, "height": settings.video_height}
        if reuse:
            model, _, camera = view
            frames = rendering.render_frames(model, records["qpos"][:settings.video_steps + 1],
                                             camera=camera, **size)
            video_path = rendering.write_mp4(path, frames, fps=1.0 / float(env.dt))
        else:
            video_path = rendering.render_policy_video(env, policy_fn, path, seed=seed,
                                                       num_steps=settings.video_steps, **size)
        print(f"[psi0_jax.system0] video -> {video_path}", flush=True)
    return eval_path, video_path


@dataclasses.dataclass(frozen=True)
class EvalArgs:
    """Evaluate a System-0 run directory."""

    run_dir: str = ""  # the run to evaluate; "" = runs/rl/<config>
    config: str = "debug"  # registry name whose default run directory to use when run_dir is ""
    step: int | None = None  # checkpoint update to load; None = the newest
    num_episodes: int | None = None  # None = the run's evaluation.num_episodes
    seed: int | None = None  # None = the run's evaluation.seed
    render: bool | None = None  # None = the run's evaluation.render
    nominal: bool = False  # no pushes, observation noise or action latency; writes eval_nominal.json
    # A run trained with welded fingers: True evaluates it on the full 43-actuator model, False
    # on its locked training model; None = the run's evaluation.full_model (True by default).
    full_model: bool | None = None
    # A task config name (e.g. "reach"): evaluate in that task's physics (its timestep, solver
    # and robot), where the closed loop will run the policy; writes eval_physics_<name>.json.
    task_physics: str = ""


def main(argv: list[str] | None = None) -> None:
    args = tyro.cli(EvalArgs, args=argv, prog="python -m psi0_jax.system0.evaluate")
    run_dir = args.run_dir or f"runs/rl/{args.config}"
    if not os.path.isdir(run_dir):
        raise SystemExit(f"error: no run directory {run_dir}; train it first "
                         f"(make rl CONFIG={args.config}) or pass --run-dir")
    if args.task_physics and args.task_physics not in TASK_CONFIGS.names():
        raise SystemExit(f"error: --task-physics {args.task_physics!r} is not a task config "
                         f"(known: {', '.join(TASK_CONFIGS.names())})")
    use_compilation_cache()
    try:
        evaluate_run(run_dir, step=args.step, num_episodes=args.num_episodes, seed=args.seed,
                     render=args.render, nominal=args.nominal, full_model=args.full_model,
                     task_physics=args.task_physics)
    except (CheckpointError, RenderError, ValueError) as error:
        raise SystemExit(f"error: {error}") from None


if __name__ == "__main__":
    run_main(main)
