"""A scripted whole-body expert for `ReachTask`, and a recorder that turns thousands of a
task's expert episodes (reach, or push with `push_expert`) into g1_36 demonstrations with one
jitted, vmapped rollout.

The reach expert, per 30 Hz control step (a pure function of the task state):
- chosen arm: a kinematic reference pose that damped-least-squares IK (`arm_ik.ArmIK`) moves
  toward the target, dq = J^T (J J^T + lambda^2 I)^-1 e over the arm's 7 joints, with the
  fingertip and J (`mjx.jac`) evaluated on the model posed at the *reference* (one kinematics +
  centre-of-mass pass). The fingertip error e is clipped to `max_step` far away and scaled by
  `ik_gain` near the target, so the reference glides in and lands softly. Closing the loop on
  the *measured* arm instead rings: the arms' PD (kp 40, kd 1) is lightly damped and lags a
  control step or more, and an IK that chases the measured tip overshoots by several
  centimetres. The reference is carried by the previous action (state.info["last_action"]),
  so the expert stays a function of state;
- gravity compensation: each arm joint's target gets its bias force / kp added, so the PD holds
  the reference instead of sagging under the arm's weight (a sag of several centimetres at the
  fingertip, about the success radius);
- the other arm holds its default pose (with the same compensation); the chosen hand takes a
  pointing pose (index extended), the other hand keeps its default;
- the 8 commands ask to stand still: torso level, nominal height, zero velocity, and the current
  heading as target yaw.

`record_demonstrations` runs `lax.scan` over time of frames vmapped over episodes, in one `jit`.
Each frame t records the proprioception `states[t]` the expert saw and the action `actions[t]`
it sent (the LeRobot convention: both rows share a timestamp), at the task's 30 Hz; with a
camera, also the head camera's frame of the same physics state, ray-cast inside the program
(`envs.camera`, as the closed loop renders it), so frame t is what the robot saw when it chose
action t. With the camera's visual randomisation on, each episode keeps one draw of colours,
light and camera mount for all its frames, and each frame adds its own sensor noise.
`demonstrations_to_episodes` turns the arrays into `JointEpisode`s on the host: by default each
successful episode is cut `hold_after_success` frames after its success step (the predicate's
last touching frame), so a policy learns to reach and then hold, not to idle for the rest of a
fixed window; `trim_after_success=False` keeps the fixed length.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Key

from psi0_jax.configs.camera import CameraConfig
from psi0_jax.configs.tasks import DemoRecordingConfig, ReachExpertConfig
from psi0_jax.data.episodes import JointEpisode
from psi0_jax.data.layouts import G1_36
from psi0_jax.envs.base import State
from psi0_jax.envs.camera import VISUAL_KEY_SALT, VisualParams, make_camera_renderer
from psi0_jax.envs.g1 import constants as c
from psi0_jax.envs.tasks.arm_ik import ArmIK, ExpertPolicy, curl_pose, g1_36_action
from psi0_jax.envs.tasks.common import LocoManipulationTask
from psi0_jax.envs.tasks.push import PushTask
from psi0_jax.envs.tasks.push_expert import make_push_expert
from psi0_jax.envs.tasks.reach import ReachTask

__all__ = ["ExpertPolicy", "demonstrations_to_episodes", "make_demo_rollout",
           "make_reach_expert", "make_task_expert", "pointing_pose", "record_demonstrations"]


def pointing_pose(task: ReachTask, config: ReachExpertConfig) -> np.ndarray:
    """Per side, the 7 hand joint targets of the pointing pose: [2, 7] (HAND_JOINTS order)."""
    return curl_pose(task, config.pointing_curl)


def make_reach_expert(task: ReachTask, config: ReachExpertConfig | None = None
                      ) -> ExpertPolicy:
    """`expert_action(state) -> g1_36 action` for `task`: pure, jittable, vmappable."""
    config = ReachExpertConfig() if config is None else config
    config.validate()
    ik = ArmIK(task, task.fingertip_sites, config.ik_damping, config.gravity_compensation)
    pointing = jnp.asarray(pointing_pose(task, config))  # [2, 7]
    height = task.default_height if config.nominal_height is None else config.nominal_height

    def expert_action(state: State) -> Float[Array, "36"]:
        data = state.pipeline_state
        hand = state.info["hand"]
        offset = ik.gravity_offset(data)  # [2, 7]
        reference = ik.last_reference(state, hand, offset)
        posed, tip = ik.pose(data, hand, reference)
        reference = ik.step(posed, tip, hand, reference, state.info["target_world"],
                            config.ik_gain, config.max_step)
        yaw = state.obs["state"][G1_36.slice("target_yaw")][0]
        return g1_36_action(ik.upper_targets(hand, reference, offset, pointing),
                            task.stand_still_commands(yaw, height))

    return expert_action


# ------------------------------------------------------------------------------ recording
def make_demo_rollout(task: LocoManipulationTask, expert: ExpertPolicy, num_episodes: int,
                      episode_steps: int, camera: CameraConfig | None = None,
                      depth: bool = False) -> Callable[[Key[Array, ""]], dict[str, Array]]:
    """One jitted program: reset `num_episodes` worlds and roll the expert `episode_steps`
    control steps in all of them (`lax.scan` over time of frames vmapped over episodes). With
    `camera`, every frame also renders the head camera (and its depth with `depth`); with
    `camera.randomization` on, each episode draws its visual parameters once at reset, from a
    key of its own, and every frame its noise from that key folded with the frame index."""
    # Built on the host once: the geoms to cast against and the camera, resolved by name.
    render = None if camera is None else make_camera_renderer(task.mj_model, camera,
                                                              c.HEAD_CAMERA)
    randomized = render is not None and render.randomized

    def frame(state: State, visual: VisualParams | None, frame_key: Key[Array, ""] | None
              ) -> tuple[State, dict[str, Array]]:
        action = expert(state)
        after = task.step(state, action)
        record = {"states": state.obs["state"], "actions": action,
                  "scene_states": task.scene_state(state.obs),
                  "success": after.info["success"], "fallen": after.info["fallen"],
                  "distance": after.metrics["distance"],
                  "nonfinite": after.metrics["nonfinite_resets"] > 0}
        if render is not None:
            rgb, z_depth, _ = render(state.pipeline_state, visual, frame_key)
            record["images"] = rgb
            if depth:
                record["depth"] = z_depth
        return after, record

    def summary(start: State, final: State, trajectory: dict[str, Array]) -> dict[str, Array]:
        """One episode's record from its [T, ...] trajectory."""
        succeeded = jnp.any(trajectory["success"])
        # The step at which the predicate first held (episode_steps if never).
        success_step = jnp.where(succeeded, jnp.argmax(trajectory["success"]), episode_steps)
        frames = {key: trajectory[key] for key in ("images", "depth") if key in trajectory}
        return {
            **frames,
            "states": trajectory["states"],
            "actions": trajectory["actions"],
            "scene_states": trajectory["scene_states"],
            "distance": trajectory["distance"],
            # Success is the predicate, and only in an episode that never fell or diverged.
            "success": final.info["success"] & ~jnp.any(trajectory["fallen"])
                       & ~jnp.any(trajectory["nonfinite"]),
            "success_step": success_step.astype(jnp.int32),
            "fell": jnp.any(trajectory["fallen"]),
            "nonfinite_resets": jnp.sum(trajectory["nonfinite"]).astype(jnp.int32),
            "hand": start.info["hand"],
            "instruction_id": start.info["instruction_id"],
            "target_robot": start.obs["target"],
            "target_world": start.info["target_world"],
        }

    @jax.jit
    def rollout(key: Key[Array, ""]) -> dict[str, Array]:
        # A scan of batched frames rather than a vmap of per-episode scans: the same program,
        # but vmapping a scan makes JAX re-batch the traced MJX step until its carry's batch
        # axes settle, which takes longer than tracing the step itself.
        episode_keys = jax.random.split(key, num_episodes)
        start = jax.vmap(task.reset)(episode_keys)
        visual_keys = visual = None
        if randomized:
            visual_keys = jax.vmap(lambda k: jax.random.fold_in(k, VISUAL_KEY_SALT))(episode_keys)
            visual = jax.vmap(render.draw)(visual_keys)

        def step(carry, t):
            state, visual = carry
            frame_keys = (None if visual_keys is None else
                          jax.vmap(lambda k: jax.random.fold_in(k, t))(visual_keys))
            after, record = jax.vmap(frame)(state, visual, frame_keys)
            return (after, visual), record

        (final, _), trajectory = jax.lax.scan(step, (start, visual),
                                              jnp.arange(episode_steps, dtype=jnp.int32))
        trajectory = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), trajectory)  # [E, T, ...]
        return jax.vmap(summary)(start, final, trajectory)

    return rollout


# Each task's scripted expert with its default config, most specific task type first.
_DEFAULT_EXPERTS: tuple[tuple[type, Callable[..., ExpertPolicy]], ...] = (
    (PushTask, make_push_expert),
    (ReachTask, make_reach_expert),
)


def make_task_expert(task: LocoManipulationTask, config: Any = None) -> ExpertPolicy:
    """The scripted expert of `task` (reach or push), with `config` (None: its default)."""
    for task_type, make_expert in _DEFAULT_EXPERTS:
        if isinstance(task, task_type):
            return make_expert(task, config)
    raise TypeError(f"no scripted expert for a {type(task).__name__}; pass `expert`")


@functools.lru_cache(maxsize=8)
def _default_expert(task: LocoManipulationTask) -> ExpertPolicy:
    # One expert per task, so repeated recordings hit the compiled rollout's cache.
    return make_task_expert(task)


@functools.lru_cache(maxsize=8)
def _cached_rollout(task: LocoManipulationTask, expert: ExpertPolicy, num_episodes: int,
                    episode_steps: int, camera: CameraConfig | None, depth: bool
                    ) -> Callable[[Key[Array, ""]], dict[str, Array]]:
    return make_demo_rollout(task, expert, num_episodes, episode_steps, camera, depth)


def record_demonstrations(task: LocoManipulationTask, num_episodes: int, episode_steps: int,
                          key: Key[Array, ""], expert: ExpertPolicy | None = None,
                          camera: CameraConfig | None = None, depth: bool = False
                          ) -> dict[str, Any]:
    """Expert episodes as host arrays, from one jitted rollout (compiled once per task, expert
    and sizes); `expert` defaults to the task's scripted expert (reach or push):

    - states [E, T, 36], actions [E, T, 36]: g1_36 proprioception and action per 30 Hz frame;
    - scene_states [E, T, S]: the task's scene state (`task.scene_state`) at each frame;
    - distance [E, T]: the task's distance to its goal after each action (reach: fingertip to
      target; push: box to spot in the table plane);
    - success [E] (the task predicate held, no fall, no diverged physics), success_step [E]
      (frame whose action completed the predicate; T when it never held), fell [E],
      nonfinite_resets [E];
    - hand [E] (0 left, 1 right), instruction_id [E], instructions (list of E str),
      target_robot [E, 3] (robot frame at reset), target_world [E, 3] (reach: the target;
      push: the spot);
    - fps, layout;
    - with `camera`: images [E, T, H, W, 3] uint8, the head camera's RGB frame of each frame's
      state (what the expert saw), and with `depth` also depth [E, T, H, W] (z-depth in
      metres, 0 where nothing is hit). `camera.randomization` (`VisualRandomizationConfig`)
      randomises those frames per episode and per frame; the physics, and so every other
      array, is the same as without it.
    """
    if num_episodes < 1 or episode_steps < 1:
        raise ValueError(f"num_episodes ({num_episodes}) and episode_steps ({episode_steps}) "
                         "must be >= 1")
    expert = _default_expert(task) if expert is None else expert
    if depth and camera is None:
        raise ValueError("depth renders with the camera: pass a CameraConfig")
    rollout = _cached_rollout(task, expert, int(num_episodes), int(episode_steps), camera,
                              bool(depth))
    demos = {name: np.asarray(value) for name, value in jax.device_get(rollout(key)).items()}
    demos["instructions"] = [task.instruction(i) for i in demos["instruction_id"]]
    demos["fps"] = float(task.config.control_hz)
    demos["layout"] = G1_36.name
    return demos


def demonstrations_to_episodes(demos: dict[str, Any], recording: DemoRecordingConfig | None = None,
                               source: str = "sim:reach") -> list[JointEpisode]:
    """Per-episode records for the LeRobot writer, in the order recorded.

    With `recording.only_successful` failed episodes are dropped; with
    `recording.trim_after_success` each kept successful one ends `hold_after_success` frames
    after its success step (never beyond the recorded length). Paths are
    `{source}#episode_index={i}`, i the index in the rollout.
    """
    return list(iter_demonstration_episodes(demos, recording, source))


def iter_demonstration_episodes(demos: dict[str, Any],
                                recording: DemoRecordingConfig | None = None,
                                source: str = "sim:reach") -> Iterator[JointEpisode]:
    """`demonstrations_to_episodes` one episode at a time, so a writer that consumes them as
    they come holds the rollout's arrays and one episode's copy, not a second rollout."""
    recording = DemoRecordingConfig() if recording is None else recording
    num_frames = demos["states"].shape[1]
    for index in range(demos["states"].shape[0]):
        success = bool(demos["success"][index])
        if recording.only_successful and not success:
            continue
        end = num_frames
        if recording.trim_after_success and success:
            end = min(num_frames,
                      int(demos["success_step"][index]) + 1 + recording.hold_after_success)
        yield JointEpisode(
            path=f"{source}#episode_index={index}",
            states=demos["states"][index, :end],
            actions=demos["actions"][index, :end],
            instruction=demos["instructions"][index],
            layout=demos["layout"],
            fps=demos["fps"],
            environment_state=(demos["scene_states"][index, :end] if "scene_states" in demos
                               else None),
            images=demos["images"][index, :end] if "images" in demos else None,
            depth=demos["depth"][index, :end] if "depth" in demos else None,
        )
