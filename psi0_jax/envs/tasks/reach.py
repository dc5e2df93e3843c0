"""Reach and touch a target point with the left or right hand while standing.

The G1 (43 DoF, Dex3-1 hands) stands on a flat floor; each episode draws a hand and a target
point (a mocap body with a drawn marker, no collider) in front of the robot within that hand's
reach, and an instruction from templates that name the hand. Success is a checked predicate,
not a reward threshold: the chosen hand's index fingertip stays within `success_radius` of the
target for `success_hold_steps` consecutive control steps, and the robot has not fallen.

Interface (brax `Env`, pure `reset(rng)` / `step(state, action)`):
- action: the g1_36 vector (`layouts.G1_36`): 14 hand + 14 arm joint position targets (rad),
  applied directly to the upper body's PD actuators, then the 8 System-0 commands (torso rpy,
  base height, vx, vy, yaw rate, target yaw), handed to a pluggable lower-body controller
  `lower_body_policy(obs_for_system0, commands) -> 15 targets` (legs, then waist).
- obs: {"state": proprioception in the g1_36 layout [36] (current hand and arm joint positions,
  torso rpy vs. the pelvis heading frame, pelvis height, vx, vy in the heading frame, yaw rate,
  pelvis yaw), "target": the target in the robot frame [3] (pelvis origin, heading axes)}.
  System-2 features come from the instruction text: `task.instruction(state.info[
  "instruction_id"])`.
- info: "hand" (0 left, 1 right), "instruction_id", "target_world" [3], "touch_steps",
  "success" (latched predicate), "fallen" (latched), "last_action" [36], plus the lower-body
  controller's state ("lower_target", "system0_last_action", "system0_history",
  "physics_step") and "rng".

Rates. One `step` is one 30 Hz control step (`robot.ctrl_dt`), the rate the demos record, so
every step is a demo frame and nothing is resampled. Inside it the physics runs
`robot.n_substeps` steps (300 Hz by default); the lower-body controller acts on a global physics
step counter every physics_hz / 50 steps, so it runs at exactly 50 Hz as System-0 was trained,
with its targets held between ticks. 30 and 50 Hz do not divide each other, so its ticks fall
at varying points within a control step (2, 2, 1 per step, repeating every 0.1 s); the counter
carries the phase across steps. Upper-body targets are held for the whole control step.

Lower-body controller. The default, `make_stance_policy`, holds the default leg and waist pose
with an ankle strategy (the PD stance alone falls forward within ~2 s); it ignores the commands,
so the task runs without a trained System-0. A trained System-0 plugs in through
`make_system0_policy`:

    policy, params, assets = psi0_jax.rl.checkpoint.restore_policy(run_dir)
    task = ReachTask(config)                                # builds the model once
    task = ReachTask(config, mj_model=task.mj_model,
                     lower_body_policy=make_system0_policy(task, policy, params, assets))

`obs_for_system0["state"]` is System-0's actor observation exactly as `G1LocomotionEnv` builds
it (no noise), `obs_history` frames of `locomotion.ACTOR_FRAME`, so the policy reads it as is.

Positions read from `mjx.Data` after a step (sites, centre of mass, Jacobians) are those the
last physics substep computed, one physics step (3-7 ms) older than qpos: the same convention as
the locomotion env, and saves a kinematics pass per control step.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jaxtyping import Array, Bool, Float, Int, Key
from mujoco import mjx

from psi0_jax.configs.tasks import ReachTaskConfig
from psi0_jax.envs import rewards as rw
from psi0_jax.envs.base import MjxEnv, State, physics_is_healthy, tree_where
from psi0_jax.envs.g1 import constants as c
from psi0_jax.envs.g1.model import build_g1_spec, default_qpos
from psi0_jax.envs.locomotion import (
    ACTOR_FRAME,
    COMMANDS,
    _roll_pitch_yaw,
    _rotation_z,
    _yaw_of,
)
from psi0_jax.layouts import G1_36, G1_LOCOMOTION_COMMANDS, G1_UPPER_BODY

# What this task adds to the G1 model, by name.
TARGET_BODY = "reach_target"  # mocap body: the episode's target point
TARGET_SITE = "reach_target_marker"  # drawn sphere on it (sites never collide)
FINGERTIP_SITES = tuple(f"{side}_index_tip" for side in c.SIDES)
# The index finger's distal link of each hand (the last index link of the finger chain).
FINGERTIP_BODIES = tuple(
    [body for body in c.HAND_BODIES if body.startswith(f"{side}_") and "_index_" in body][-1]
    for side in c.SIDES
)
ARM_JOINTS_BY_SIDE = (c.LEFT_ARM_JOINTS, c.RIGHT_ARM_JOINTS)
HAND_JOINTS_BY_SIDE = (c.LEFT_HAND_JOINTS, c.RIGHT_HAND_JOINTS)

# Instruction variants; "{side}" becomes "left" or "right". Every variant names the hand, and
# the target always lies on that hand's side, so "the marker on your right" is also true.
INSTRUCTION_TEMPLATES = (
    "touch the red target with your {side} hand",
    "reach out and tap the marker on your {side}",
    "use your {side} hand to touch the red ball",
    "point at the red dot with your {side} index finger and touch it",
    "with your {side} hand, reach for the target in front of you",
    "tap the red sphere using the {side} hand",
)
# All instructions, every template for the left hand first, then for the right:
# instruction_id // len(INSTRUCTION_TEMPLATES) is the hand (0 left, 1 right).
INSTRUCTIONS = tuple(template.format(side=side) for side in c.SIDES
                     for template in INSTRUCTION_TEMPLATES)

LowerBodyPolicy = Callable[[Mapping[str, Array], Float[Array, "8"]], Float[Array, "15"]]

assert G1_LOCOMOTION_COMMANDS == G1_36.span(COMMANDS.field_names[0], COMMANDS.field_names[-1])


def instruction_hand(instruction_id: int) -> str:
    """The hand ("left" or "right") an instruction names."""
    return c.SIDES[int(instruction_id) // len(INSTRUCTION_TEMPLATES)]


def reach_predicate(tip_pos: Float[Array, "3"], target_pos: Float[Array, "3"],
                    touch_steps: Int[Array, ""], fallen: Bool[Array, ""], radius: float,
                    hold_steps: int) -> tuple[Int[Array, ""], Bool[Array, ""]]:
    """The success predicate, one control step of it: (touch_steps after this step, success).

    A step counts as touching when the fingertip lies within `radius` of the target and the
    robot is upright; success is `hold_steps` consecutive touching steps. Pure, broadcasts.
    """
    touching = (jnp.linalg.norm(tip_pos - target_pos, axis=-1) < radius) & ~fallen
    touch_steps = jnp.where(touching, touch_steps + 1, 0)
    return touch_steps, touch_steps >= hold_steps


def build_reach_model(config: ReachTaskConfig) -> mujoco.MjModel:
    """The G1 of `build_g1_spec`, plus an index-fingertip site per hand and the target mocap."""
    config.validate()
    spec, _ = build_g1_spec(config.robot)
    for site, body_name in zip(FINGERTIP_SITES, FINGERTIP_BODIES, strict=True):
        body = spec.body(body_name)
        # A distal link's centre of mass sits about halfway along it (as the model builder
        # assumes for the finger colliders), so the tip is at twice the inertial offset.
        body.add_site(name=site, pos=2.0 * np.asarray(body.ipos, dtype=np.float64),
                      size=[0.005, 0, 0], rgba=[0.1, 0.8, 0.1, 1.0])
    target = spec.worldbody.add_body(name=TARGET_BODY, mocap=True, pos=[0.3, 0.0, 1.0])
    target.add_site(name=TARGET_SITE, size=[config.target_radius, 0, 0],
                    rgba=[0.9, 0.1, 0.1, 1.0])
    return spec.compile()


class ReachTask(MjxEnv):
    """Reach-and-touch on the standing G1: g1_36 actions in, 30 Hz, success as a predicate."""

    def __init__(self, config: ReachTaskConfig | None = None,
                 lower_body_policy: LowerBodyPolicy | None = None,
                 mj_model: mujoco.MjModel | None = None):
        config = ReachTaskConfig() if config is None else config
        config.validate()
        if mj_model is None:
            mj_model = build_reach_model(config)
        super().__init__(mj_model, config.robot.n_substeps)
        self.config = config
        m = mj_model
        qpos0 = default_qpos(m, config.robot)
        self._qpos0 = qpos0.astype(np.float32)
        self._addr = c.g1_addresses(m)
        self.default_lower = self._qpos0[self._addr.lower_qpos]
        self.default_upper = self._qpos0[self._addr.upper_qpos]
        self.upper_range = m.jnt_range[c.joint_ids(m, c.UPPER_BODY_JOINTS_G1_36)].astype(
            np.float32)
        # Per side, the arm joints' addresses: [2, 7] each.
        self.arm_qpos = np.stack([c.joint_indices(m, j, "qpos") for j in ARM_JOINTS_BY_SIDE])
        self.arm_qvel = np.stack([c.joint_indices(m, j, "qvel") for j in ARM_JOINTS_BY_SIDE])
        self._arm_qpos_noise_mask = np.zeros(m.nq, dtype=np.float32)
        self._arm_qpos_noise_mask[self.arm_qpos.reshape(-1)] = 1.0
        self._pelvis = int(c.body_ids(m, [c.PELVIS_BODY])[0])
        self._torso = int(c.body_ids(m, [c.TORSO_BODY])[0])
        self._foot_sites = c.site_ids(m, c.FOOT_SITES)
        self.fingertip_sites = c.site_ids(m, FINGERTIP_SITES)
        self.fingertip_bodies = m.site_bodyid[self.fingertip_sites].astype(np.int32)
        self._target_mocap = int(m.body_mocapid[c.body_ids(m, [TARGET_BODY])[0]])
        self._hand_ids = np.asarray([c.SIDES.index(h) for h in config.hands], dtype=np.int32)
        # The whole-robot centre of mass (the pelvis is the root: its subtree is the robot)
        # relative to the midpoint of the feet, in the default pose: the stance's set point.
        data = mujoco.MjData(m)
        data.qpos[:] = qpos0
        mujoco.mj_forward(m, data)
        self.default_com_offset = (data.subtree_com[self._pelvis, :2]
                                   - data.site_xpos[self._foot_sites, :2].mean(axis=0)
                                   ).astype(np.float32)
        self.default_height = float(qpos0[self._addr.root_qpos + 2])
        self._ticks = config.physics_steps_per_system0
        self.lower_body_policy = (make_stance_policy(self) if lower_body_policy is None
                                  else lower_body_policy)

    # ---------------------------------------------------------------- interface sizes
    @property
    def action_size(self) -> int:
        return G1_36.dim

    @property
    def observation_size(self) -> dict[str, tuple[int, ...]]:
        return {"state": (G1_36.dim,), "target": (3,)}

    @property
    def system0_obs_size(self) -> int:
        return ACTOR_FRAME.dim * self.config.system0_obs_history

    def instruction(self, instruction_id: int) -> str:
        """The instruction text of an episode (host side: strings never enter JAX)."""
        return INSTRUCTIONS[int(instruction_id)]

    def stand_still_commands(self, yaw: Float[Array, ""], height: float | None = None
                             ) -> Float[Array, "8"]:
        """Torso level, `height` (default: the standing pose's), no motion, keep the heading."""
        height = self.default_height if height is None else height
        command = jnp.zeros(COMMANDS.dim)
        command = command.at[COMMANDS.slice("base_height")].set(height)
        return command.at[COMMANDS.slice("target_yaw")].set(yaw)

    # ---------------------------------------------------------------- sensing
    def _heading(self, data: mjx.Data) -> tuple[Float[Array, ""], Float[Array, "3 3"]]:
        yaw = _yaw_of(data.xmat[self._pelvis])
        return yaw, _rotation_z(yaw)

    def fingertip_pos(self, data: mjx.Data, hand: Int[Array, ""]) -> Float[Array, "3"]:
        return data.site_xpos[jnp.asarray(self.fingertip_sites)[hand]]

    def target_in_robot_frame(self, data: mjx.Data, target_world: Float[Array, "3"]
                              ) -> Float[Array, "3"]:
        """The target relative to the pelvis, in its heading frame (x forward, z up)."""
        _, heading = self._heading(data)
        pelvis = data.qpos[self._addr.root_qpos:self._addr.root_qpos + 3]
        return heading.T @ (target_world - pelvis)

    def proprioception(self, data: mjx.Data) -> Float[Array, "36"]:
        """The g1_36-layout state: what System-1 sees of its own body."""
        yaw, heading = self._heading(data)
        pelvis_rot = data.xmat[self._pelvis]
        qvel = data.qvel
        velocity = heading.T @ qvel[self._addr.root_qvel:self._addr.root_qvel + 3]
        yaw_rate = (pelvis_rot @ qvel[self._addr.root_qvel + 3:self._addr.root_qvel + 6])[2]
        state = jnp.zeros(G1_36.dim)
        state = state.at[G1_UPPER_BODY].set(data.qpos[self._addr.upper_qpos])
        state = state.at[G1_36.slice("torso_rpy")].set(
            _roll_pitch_yaw(heading.T @ data.xmat[self._torso]))
        state = state.at[G1_36.slice("base_height")].set(data.qpos[self._addr.root_qpos + 2])
        state = state.at[G1_36.slice("base_velocity")].set(
            jnp.stack([velocity[0], velocity[1], yaw_rate]))
        state = state.at[G1_36.slice("target_yaw")].set(yaw)
        return jnp.nan_to_num(state)

    def _system0_frame(self, data: mjx.Data, command: Float[Array, "8"],
                       last_action: Float[Array, "15"]) -> Float[Array, " frame"]:
        """One System-0 actor frame, as `G1LocomotionEnv._observe` builds it (without noise)."""
        pelvis_rot = data.xmat[self._pelvis]
        yaw = _yaw_of(pelvis_rot)
        heading_error = rw.wrap_angle(command[COMMANDS.slice("target_yaw")] - yaw)
        qvel = data.qvel
        frame = jnp.concatenate([
            -pelvis_rot[2],
            qvel[self._addr.root_qvel + 3:self._addr.root_qvel + 6],
            data.qpos[self._addr.lower_qpos] - self.default_lower,
            qvel[self._addr.lower_qvel],
            last_action,
            command.at[COMMANDS.slice("target_yaw")].set(heading_error),
            data.qpos[self._addr.upper_qpos] - self.default_upper,
        ])
        return jnp.nan_to_num(frame)

    def _system0_obs(self, data: mjx.Data, history: Float[Array, " hf"]) -> dict[str, Array]:
        """What the lower-body controller sees: System-0's stacked actor frames ("state") and,
        for the scripted stance, the centre-of-mass offset and pelvis velocity (heading frame,
        xy) that a simulator knows."""
        _, heading = self._heading(data)
        feet = jnp.mean(data.site_xpos[self._foot_sites], axis=0)
        com = heading.T @ (data.subtree_com[self._pelvis] - feet)
        velocity = heading.T @ data.qvel[self._addr.root_qvel:self._addr.root_qvel + 3]
        return {"state": history,
                "com_offset": jnp.nan_to_num(com[:2] - self.default_com_offset),
                "com_velocity": jnp.nan_to_num(velocity[:2])}

    # ---------------------------------------------------------------- episodes
    def _new_episode(self, rng: Key[Array, ""]) -> tuple[mjx.Data, dict]:
        """Initial physics and per-episode info.

        Beyond kinematics, reset runs the centre-of-mass pass and the bias forces (gravity at
        rest), so an expert's Jacobians and gravity compensation are valid from the first step
        without the collision and constraint work of a full forward pass.
        """
        cfg = self.config
        k_hand, k_template, k_target, k_yaw, k_arm = jax.random.split(rng, 5)
        hand = jax.random.choice(k_hand, jnp.asarray(self._hand_ids))
        template = jax.random.randint(k_template, (), 0, len(INSTRUCTION_TEMPLATES))
        yaw = jnp.where(cfg.init_yaw,
                        jax.random.uniform(k_yaw, (), minval=-math.pi, maxval=math.pi), 0.0)
        qpos = jnp.asarray(self._qpos0)
        quat = jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])
        qpos = qpos.at[self._addr.root_qpos + 3:self._addr.root_qpos + 7].set(quat)
        noise = jax.random.uniform(k_arm, qpos.shape, minval=-1.0, maxval=1.0)
        qpos = qpos + cfg.init_arm_noise * noise * self._arm_qpos_noise_mask
        upper = jnp.clip(qpos[self._addr.upper_qpos], self.upper_range[:, 0], self.upper_range[:, 1])
        qpos = qpos.at[self._addr.upper_qpos].set(upper)

        # Target: a point of the box in the heading frame, mirrored to the chosen hand's side.
        lo = jnp.array([cfg.target_forward[0], cfg.target_outward[0], cfg.target_height[0]])
        hi = jnp.array([cfg.target_forward[1], cfg.target_outward[1], cfg.target_height[1]])
        local = jax.random.uniform(k_target, (3,), minval=lo, maxval=hi)
        side_sign = jnp.where(hand == 0, 1.0, -1.0)  # left is +y in the heading frame
        local = local.at[1].multiply(side_sign)
        target_world = qpos[self._addr.root_qpos:self._addr.root_qpos + 3] + _rotation_z(yaw) @ local

        data = mjx.make_data(self.sys)
        mocap = data.mocap_pos.at[self._target_mocap].set(target_world)
        ctrl = jnp.zeros(self.mj_model.nu).at[self._addr.lower_act].set(self.default_lower)
        ctrl = ctrl.at[self._addr.upper_act].set(upper)
        data = data.replace(qpos=qpos, qvel=jnp.zeros(self.mj_model.nv), ctrl=ctrl,
                            mocap_pos=mocap)
        data = mjx.kinematics(self.sys, data)
        data = mjx.com_pos(self.sys, data)
        data = mjx.com_vel(self.sys, data)
        data = mjx.rne(self.sys, data)

        command = self.stand_still_commands(yaw)
        last_lower_action = jnp.zeros(len(c.LOWER_BODY_JOINTS))
        frame = self._system0_frame(data, command, last_lower_action)
        last_action = jnp.zeros(G1_36.dim).at[G1_UPPER_BODY].set(upper)
        last_action = last_action.at[G1_LOCOMOTION_COMMANDS].set(command)
        info = {
            "hand": hand.astype(jnp.int32),
            "instruction_id": (hand * len(INSTRUCTION_TEMPLATES) + template).astype(jnp.int32),
            "target_world": target_world,
            "touch_steps": jnp.zeros((), jnp.int32),
            "success": jnp.zeros((), bool),
            "fallen": jnp.zeros((), bool),
            "last_action": last_action,
            "lower_target": jnp.asarray(self.default_lower),
            "system0_last_action": last_lower_action,
            "system0_history": jnp.tile(frame, self.config.system0_obs_history),
            "physics_step": jnp.zeros((), jnp.int32),
            "step": jnp.zeros((), jnp.int32),
        }
        return data, info

    def _observe(self, data: mjx.Data, info: dict) -> dict[str, Array]:
        return {"state": self.proprioception(data),
                "target": jnp.nan_to_num(self.target_in_robot_frame(data, info["target_world"]))}

    def reset(self, rng: Key[Array, ""]) -> State:
        rng, k_episode = jax.random.split(rng)
        data, info = self._new_episode(k_episode)
        info["rng"] = rng
        metrics = {"distance": self._distance(data, info), "success": jnp.zeros(()),
                   "nonfinite_resets": jnp.zeros(())}
        return State(pipeline_state=data, obs=self._observe(data, info), reward=jnp.zeros(()),
                     done=jnp.zeros(()), metrics=metrics, info=info)

    def _distance(self, data: mjx.Data, info: dict) -> Float[Array, ""]:
        return jnp.linalg.norm(self.fingertip_pos(data, info["hand"]) - info["target_world"])

    # ---------------------------------------------------------------- step
    def _sanitize(self, action: Float[Array, "36"], last_action: Float[Array, "36"]
                  ) -> Float[Array, "36"]:
        """NaN/inf entries keep last step's value; joint targets stay within joint ranges."""
        action = jnp.where(jnp.isfinite(action), action, last_action)
        upper = jnp.clip(action[G1_UPPER_BODY], self.upper_range[:, 0], self.upper_range[:, 1])
        return action.at[G1_UPPER_BODY].set(upper)

    def _physics(self, data: mjx.Data, info: dict, action: Float[Array, "36"]
                 ) -> tuple[mjx.Data, dict]:
        """n_substeps physics steps; the lower-body controller acts on its own 50 Hz ticks.

        The controller is evaluated every substep and its output kept only on ticks (a select,
        which is what a `lax.cond` on a per-world flag becomes under vmap anyway); a trained
        System-0 is a small MLP, cheap beside a physics step.
        """
        command = action[G1_LOCOMOTION_COMMANDS]
        upper_target = action[G1_UPPER_BODY]
        scale = self.config.system0_action_scale
        history_shape = (self.config.system0_obs_history, ACTOR_FRAME.dim)

        def substep(carry, _):
            data, lower_target, last_lower, history, counter = carry
            tick = counter % self._ticks == 0
            frame = self._system0_frame(data, command, last_lower)
            stacked = jnp.concatenate([history.reshape(history_shape)[1:], frame[None]])
            obs = self._system0_obs(data, stacked.reshape(-1))
            new_target = self.lower_body_policy(obs, command)
            lower_target = jnp.where(tick, new_target, lower_target)
            last_lower = jnp.where(tick, (new_target - self.default_lower) / scale, last_lower)
            history = jnp.where(tick, stacked.reshape(-1), history)
            ctrl = data.ctrl.at[self._addr.lower_act].set(lower_target)
            ctrl = ctrl.at[self._addr.upper_act].set(upper_target)
            data = mjx.step(self.sys, data.replace(ctrl=ctrl))
            return (data, lower_target, last_lower, history, counter + 1), None

        carry = (data, info["lower_target"], info["system0_last_action"],
                 info["system0_history"], info["physics_step"])
        (data, lower_target, last_lower, history, counter), _ = jax.lax.scan(
            substep, carry, None, length=self.config.robot.n_substeps)
        info = dict(info, lower_target=lower_target, system0_last_action=last_lower,
                    system0_history=history, physics_step=counter)
        return data, info

    def step(self, state: State, action: Float[Array, "36"]) -> State:
        cfg = self.config
        info = dict(state.info)
        rng, k_reset = jax.random.split(info["rng"])
        action = self._sanitize(action, info["last_action"])
        data, info = self._physics(state.pipeline_state, info, action)
        healthy = physics_is_healthy(data, cfg.max_joint_velocity)

        pelvis_rot = data.xmat[self._pelvis]
        height = data.qpos[self._addr.root_qpos + 2]
        tilt = jnp.arccos(jnp.clip(pelvis_rot[2, 2], -1.0, 1.0))
        fallen = info["fallen"] | (height < cfg.fall_height) | (tilt > cfg.fall_tilt)
        distance = self._distance(data, info)
        touch_steps, success_now = reach_predicate(
            self.fingertip_pos(data, info["hand"]), info["target_world"], info["touch_steps"],
            fallen, cfg.success_radius, cfg.success_hold_steps)
        success = (info["success"] | success_now) & ~fallen
        reward = cfg.reward_distance * distance + cfg.reward_success * success_now
        info.update(rng=rng, touch_steps=touch_steps, success=success, fallen=fallen,
                    last_action=action, step=info["step"] + 1)

        # A world whose physics blew up restarts in place; the recorder sees the count.
        fresh_data, fresh_info = self._new_episode(k_reset)
        fresh_info["rng"] = rng
        data = tree_where(healthy, data, fresh_data)
        for key, fresh_value in fresh_info.items():
            info[key] = tree_where(healthy, info[key], fresh_value)

        metrics = dict(state.metrics)
        metrics.update(distance=jnp.where(healthy, jnp.nan_to_num(distance), 0.0),
                       success=info["success"].astype(jnp.float32),
                       nonfinite_resets=(~healthy).astype(jnp.float32))
        done = (fallen | ~healthy).astype(jnp.float32)
        return state.replace(pipeline_state=data, obs=self._observe(data, info),
                             reward=jnp.where(healthy, jnp.nan_to_num(reward), 0.0), done=done,
                             metrics=metrics, info=info)


# ------------------------------------------------------------------------ lower-body policies
def make_stance_policy(task: ReachTask) -> LowerBodyPolicy:
    """Hold the default leg and waist pose, balancing with the ankles; ignores the commands.

    The ankle-pitch targets move with the forward offset of the centre of mass over the feet
    (and its velocity), which raises the stance's effective stiffness above the m*g*h it needs.
    Sideways, the feet are wide enough apart that the plain PD holds.
    """
    gains = task.config.stance
    default = jnp.asarray(task.default_lower)
    ankles = np.asarray([c.LOWER_BODY_JOINTS.index(j) for j in c.ANKLE_PITCH_JOINTS])
    pitch_mask = jnp.zeros(len(c.LOWER_BODY_JOINTS)).at[ankles].set(1.0)

    def stance(obs: Mapping[str, Array], commands: Float[Array, "8"]) -> Float[Array, "15"]:
        del commands
        lean = (gains.com_gain * obs["com_offset"][0]
                + gains.com_velocity_gain * obs["com_velocity"][0])
        return default + lean * pitch_mask

    return stance


def make_system0_policy(task: ReachTask, policy: Callable[[Any, Mapping[str, Array]], Array],
                        params: Any, assets: Mapping[str, Any]) -> LowerBodyPolicy:
    """A trained System-0 (`rl.checkpoint.restore_policy`) as the task's lower-body controller.

    Refuses a checkpoint whose joints, rates, history, action scale or default pose differ from
    the task's, since its actions would then mean other joint targets.
    """
    cfg = task.config

    def require(ok: bool, what: str) -> None:
        if not ok:
            raise ValueError(f"System-0 checkpoint does not fit the reach task: {what}")

    require(list(assets.get("controlled_joints", [])) == list(c.LOWER_BODY_JOINTS),
            f"controlled_joints {assets.get('controlled_joints')} != {list(c.LOWER_BODY_JOINTS)}")
    require(math.isclose(float(assets["ctrl_dt"]), 1.0 / cfg.system0_hz, rel_tol=1e-6),
            f"ctrl_dt {assets['ctrl_dt']} != 1/system0_hz = {1.0 / cfg.system0_hz}")
    require(int(assets["obs_history"]) == cfg.system0_obs_history,
            f"obs_history {assets['obs_history']} != task.system0_obs_history "
            f"{cfg.system0_obs_history}")
    require(math.isclose(float(assets["action_scale"]), cfg.system0_action_scale),
            f"action_scale {assets['action_scale']} != task.system0_action_scale "
            f"{cfg.system0_action_scale}")
    require([list(f) for f in assets["commands"]] == [list(f) for f in COMMANDS.fields],
            f"command layout {assets['commands']} != {COMMANDS.fields}")
    default = np.asarray(assets["default_joint_pos"], dtype=np.float32)
    require(np.allclose(default, task.default_lower, atol=1e-5),
            "default leg/waist pose differs (robot configs' standing pose must match)")
    shapes = assets.get("obs_shapes", {})
    actor_key = assets.get("actor_obs_key", "state")
    if isinstance(shapes, Mapping) and actor_key in shapes:
        require(list(shapes[actor_key]) == [task.system0_obs_size],
                f"actor observation {shapes[actor_key]} != [{task.system0_obs_size}]")
    scale, clip = float(assets["action_scale"]), float(assets["action_clip"])
    default = jnp.asarray(default)

    def system0(obs: Mapping[str, Array], commands: Float[Array, "8"]) -> Float[Array, "15"]:
        del commands  # already inside obs["state"], as System-0 was trained to read them
        action = policy(params, {actor_key: obs["state"]})
        action = jnp.nan_to_num(action, nan=0.0, posinf=0.0, neginf=0.0)
        return default + scale * jnp.clip(action, -clip, clip)

    return system0
