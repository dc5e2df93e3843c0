"""A scripted whole-body expert for `ReachTask`, and a recorder that turns thousands of its
episodes into g1_36 demonstrations with one jitted, vmapped rollout.

The expert, per 30 Hz control step (a pure function of the task state):
- chosen arm: a kinematic reference pose that damped-least-squares IK moves toward the target,
  dq = J^T (J J^T + lambda^2 I)^-1 e over the arm's 7 joints, with the fingertip and J (`mjx.jac`)
  evaluated on the model posed at the *reference* (one kinematics + centre-of-mass pass). The
  fingertip error e is clipped to `max_step` far away and scaled by `ik_gain` near the target,
  so the reference glides in and lands softly. Closing the loop on the *measured* arm instead
  rings: the arms' PD (kp 40, kd 1) is lightly damped and lags a control step or more, and an
  IK that chases the measured tip overshoots by several centimetres. The reference is carried
  by the previous action (state.info["last_action"]), so the expert stays a function of state;
- gravity compensation: each arm joint's target gets its bias force / kp added, so the PD holds
  the reference instead of sagging under the arm's weight (a sag of several centimetres at the
  fingertip, about the success radius);
- the other arm holds its default pose (with the same compensation); the chosen hand takes a
  pointing pose (index extended), the other hand keeps its default;
- the 8 commands ask to stand still: torso level, nominal height, zero velocity, and the current
  heading as target yaw.

`record_demonstrations` runs `lax.scan` over time inside `vmap` over episodes, in one `jit`.
Each frame t records the proprioception `states[t]` the expert saw and the action `actions[t]`
it sent (the LeRobot convention: both rows share a timestamp), at the task's 30 Hz.
`demonstrations_to_episodes` turns the arrays into `JointEpisode`s on the host: by default each
successful episode is cut `hold_after_success` frames after its success step (the predicate's
last touching frame), so a policy learns to reach and then hold, not to idle for the rest of a
fixed window; `trim_after_success=False` keeps the fixed length.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Key
from mujoco import mjx

from psi0_jax.configs.tasks import DemoRecordingConfig, ReachExpertConfig
from psi0_jax.data.episodes import JointEpisode
from psi0_jax.envs.base import State
from psi0_jax.envs.g1 import constants as c
from psi0_jax.envs.tasks.reach import ARM_JOINTS_BY_SIDE, HAND_JOINTS_BY_SIDE, ReachTask
from psi0_jax.layouts import G1_36, G1_LOCOMOTION_COMMANDS, G1_UPPER_BODY

ExpertPolicy = Callable[[State], Float[Array, "36"]]


def pointing_pose(task: ReachTask, config: ReachExpertConfig) -> np.ndarray:
    """Per side, the 7 hand joint targets of the pointing pose: [2, 7] (HAND_JOINTS order)."""
    m = task.mj_model
    curl = dict(config.pointing_curl)
    poses = []
    for side, joints in zip(c.SIDES, HAND_JOINTS_BY_SIDE, strict=True):
        joint_range = m.jnt_range[c.joint_ids(m, joints)]
        # The end of each range farthest from 0 is the curling direction on either hand
        # (the two hands' ranges mirror each other in sign).
        far = np.where(np.abs(joint_range[:, 1]) >= np.abs(joint_range[:, 0]),
                       joint_range[:, 1], joint_range[:, 0])
        parts = [name.removeprefix(f"{side}_hand_").removesuffix("_joint") for name in joints]
        poses.append(np.asarray([curl[part] for part in parts]) * far)
    return np.stack(poses).astype(np.float32)


def make_reach_expert(task: ReachTask, config: ReachExpertConfig | None = None
                      ) -> ExpertPolicy:
    """`expert_action(state) -> g1_36 action` for `task`: pure, jittable, vmappable."""
    config = ReachExpertConfig() if config is None else config
    config.validate()
    m = task.mj_model
    upper = list(c.UPPER_BODY_JOINTS_G1_36)
    # Where each side's arm and hand joints sit inside the g1_36 vector (by name).
    arm_slots = jnp.asarray([[upper.index(j) for j in joints] for joints in ARM_JOINTS_BY_SIDE])
    hand_slots = jnp.asarray([[upper.index(j) for j in joints] for joints in HAND_JOINTS_BY_SIDE])
    arm_qpos, arm_qvel = jnp.asarray(task.arm_qpos), jnp.asarray(task.arm_qvel)
    arm_kp = jnp.asarray(np.stack([
        m.actuator_gainprm[c.joint_indices(m, joints, "actuator"), 0]
        for joints in ARM_JOINTS_BY_SIDE]), dtype=jnp.float32)
    arm_range = jnp.asarray(np.stack([m.jnt_range[c.joint_ids(m, joints)]
                                      for joints in ARM_JOINTS_BY_SIDE]), dtype=jnp.float32)
    default_upper = jnp.asarray(task.default_upper)
    default_arms = default_upper[arm_slots]  # [2, 7]
    pointing = jnp.asarray(pointing_pose(task, config))  # [2, 7]
    sites = jnp.asarray(task.fingertip_sites)
    bodies = jnp.asarray(task.fingertip_bodies)
    height = task.default_height if config.nominal_height is None else config.nominal_height
    sides = jnp.arange(len(c.SIDES))
    damping = config.ik_damping ** 2 * jnp.eye(3)

    def gravity_offset(data: mjx.Data) -> Float[Array, "2 7"]:
        """Per arm joint, the target offset at which the PD's force balances the bias force."""
        if not config.gravity_compensation:
            return jnp.zeros_like(default_arms)
        return data.qfrc_bias[arm_qvel] / arm_kp

    def reference_step(data: mjx.Data, hand: Array, reference: Float[Array, "7"],
                       target: Float[Array, "3"]) -> Float[Array, "7"]:
        """One damped-least-squares step of the arm's reference pose, on the kinematic model
        posed at the reference (not at the measured arm, whose lag and ringing would feed back)."""
        posed = data.replace(qpos=data.qpos.at[arm_qpos[hand]].set(reference))
        posed = mjx.com_pos(task.sys, mjx.kinematics(task.sys, posed))
        tip = posed.site_xpos[sites[hand]]
        error = target - tip
        # Far away: move max_step; close: close `ik_gain` of the gap, an exponential landing.
        norm = jnp.linalg.norm(error)
        error = error * jnp.minimum(config.ik_gain, config.max_step / jnp.maximum(norm, 1e-9))
        jacp, _ = mjx.jac(task.sys, posed, tip, bodies[hand])  # [nv, 3]
        jac = jacp[arm_qvel[hand]].T  # [3, 7]
        return reference + jac.T @ jnp.linalg.solve(jac @ jac.T + damping, error)

    def expert_action(state: State) -> Float[Array, "36"]:
        data = state.pipeline_state
        hand = state.info["hand"]
        offset = gravity_offset(data)  # [2, 7]
        # The reference is what the last action asked for, less its gravity offset (re-read
        # now: it changes little in one step, and the IK corrects what it does change).
        reference = state.info["last_action"][G1_UPPER_BODY][arm_slots[hand]] - offset[hand]
        reference = reference_step(data, hand, reference, state.info["target_world"])
        chosen = (sides == hand)[:, None]  # [2, 1]
        desired = jnp.where(chosen, reference[None], default_arms)
        desired = jnp.clip(desired, arm_range[..., 0], arm_range[..., 1]) + offset
        hands = jnp.where(chosen, pointing, default_upper[hand_slots])
        upper_target = default_upper.at[arm_slots].set(desired).at[hand_slots].set(hands)
        yaw = state.obs["state"][G1_36.slice("target_yaw")][0]
        action = jnp.zeros(G1_36.dim).at[G1_UPPER_BODY].set(upper_target)
        action = action.at[G1_LOCOMOTION_COMMANDS].set(task.stand_still_commands(yaw, height))
        return jnp.nan_to_num(action)

    return expert_action


# ------------------------------------------------------------------------------ recording
def make_demo_rollout(task: ReachTask, expert: ExpertPolicy, num_episodes: int,
                      episode_steps: int) -> Callable[[Key[Array, ""]], dict[str, Array]]:
    """One jitted program: reset `num_episodes` worlds and roll the expert `episode_steps`
    control steps in each (vmap over episodes, `lax.scan` over time)."""

    def one_episode(key: Key[Array, ""]) -> dict[str, Array]:
        start = task.reset(key)

        def frame(state: State, _):
            action = expert(state)
            after = task.step(state, action)
            record = {"states": state.obs["state"], "actions": action,
                      "success": after.info["success"], "fallen": after.info["fallen"],
                      "distance": after.metrics["distance"],
                      "nonfinite": after.metrics["nonfinite_resets"] > 0}
            return after, record

        final, trajectory = jax.lax.scan(frame, start, None, length=episode_steps)
        succeeded = jnp.any(trajectory["success"])
        # The step at which the predicate first held (episode_steps if never).
        success_step = jnp.where(succeeded, jnp.argmax(trajectory["success"]), episode_steps)
        return {
            "states": trajectory["states"],
            "actions": trajectory["actions"],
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
        return jax.vmap(one_episode)(jax.random.split(key, num_episodes))

    return rollout


@functools.lru_cache(maxsize=8)
def _default_expert(task: ReachTask) -> ExpertPolicy:
    # One expert per task, so repeated recordings hit the compiled rollout's cache.
    return make_reach_expert(task)


@functools.lru_cache(maxsize=8)
def _cached_rollout(task: ReachTask, expert: ExpertPolicy, num_episodes: int,
                    episode_steps: int) -> Callable[[Key[Array, ""]], dict[str, Array]]:
    return make_demo_rollout(task, expert, num_episodes, episode_steps)


def record_demonstrations(task: ReachTask, num_episodes: int, episode_steps: int,
                          key: Key[Array, ""], expert: ExpertPolicy | None = None
                          ) -> dict[str, Any]:
    """Expert episodes as host arrays, from one jitted rollout (compiled once per task, expert
    and sizes):

    - states [E, T, 36], actions [E, T, 36]: g1_36 proprioception and action per 30 Hz frame;
    - distance [E, T]: fingertip-to-target distance after each action;
    - success [E] (the task predicate held, no fall, no diverged physics), success_step [E]
      (frame whose action completed the predicate; T when it never held), fell [E],
      nonfinite_resets [E];
    - hand [E] (0 left, 1 right), instruction_id [E], instructions (list of E str),
      target_robot [E, 3] (robot frame at reset), target_world [E, 3];
    - fps, layout.
    """
    if num_episodes < 1 or episode_steps < 1:
        raise ValueError(f"num_episodes ({num_episodes}) and episode_steps ({episode_steps}) "
                         "must be >= 1")
    expert = _default_expert(task) if expert is None else expert
    rollout = _cached_rollout(task, expert, int(num_episodes), int(episode_steps))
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
    recording = DemoRecordingConfig() if recording is None else recording
    episodes = []
    num_frames = demos["states"].shape[1]
    for index in range(demos["states"].shape[0]):
        success = bool(demos["success"][index])
        if recording.only_successful and not success:
            continue
        end = num_frames
        if recording.trim_after_success and success:
            end = min(num_frames,
                      int(demos["success_step"][index]) + 1 + recording.hold_after_success)
        episodes.append(JointEpisode(
            path=f"{source}#episode_index={index}",
            states=demos["states"][index, :end],
            actions=demos["actions"][index, :end],
            instruction=demos["instructions"][index],
            layout=demos["layout"],
            fps=demos["fps"],
        ))
    return episodes
