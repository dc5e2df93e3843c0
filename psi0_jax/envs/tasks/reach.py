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
  (`tasks.common.LowerBodyController`, or a stateless `policy(inputs, commands) -> 15
  targets`, legs then waist).
- obs: {"state": proprioception in the g1_36 layout [36] (current hand and arm joint positions,
  torso rpy vs. the pelvis heading frame, pelvis height, vx, vy in the heading frame, yaw rate,
  pelvis yaw), "target": the target in the robot frame [3] (pelvis origin, heading axes)}.
  System-2 features come from the instruction text: `task.instruction(state.info[
  "instruction_id"])`.
- info: "hand" (0 left, 1 right), "instruction_id", "target_world" [3], "touch_steps",
  "success" (latched predicate), "fallen" (latched), "last_action" [36], plus the lower-body
  controllers' state ("lower_target", "lower_body_state": one entry per controller,
  "physics_step", "lower_body": which of the task's controllers drives the world) and "rng".

Rates. One `step` is one 30 Hz control step (`robot.ctrl_dt`), the rate the demos record, so
every step is a demo frame and nothing is resampled. Inside it the physics runs
`robot.n_substeps` steps (300 Hz by default); the lower-body controller acts on a global physics
step counter every physics_hz / 50 steps, so it runs at exactly 50 Hz as System-0 was trained,
with its targets held between ticks. 30 and 50 Hz do not divide each other, so its ticks fall
at varying points within a control step (2, 2, 1 per step, repeating every 0.1 s); the counter
carries the phase across steps. Upper-body targets are held for the whole control step.

Lower-body controller (`tasks.common`, shared by every G1 task). The default,
`make_stance_policy`, holds the default leg and waist pose with an ankle strategy (the PD
stance alone falls forward within ~2 s); it ignores the commands, so the task runs without a
trained System-0. A trained System-0 plugs in through `make_system0_policy`:

    policy, params, assets = psi0_jax.system0.checkpoint.restore_policy(run_dir)
    task = ReachTask(config)                                # builds the model once
    task = task.with_lower_body_policy(make_system0_policy(task, policy, params, assets))

The plugged System-0 observes and acts exactly as in `G1LocomotionEnv` (no noise), from what
its checkpoint records: its `obs_history` frames of `interface.ACTOR_FRAME` (kept in its state,
with its last action), its gait clock on its own ticks since the episode began, and its actions
mapped to targets around its reference pose with its per-joint scales
(`interface.LowerBodyActions`).

Positions read from `mjx.Data` after a step (sites, centre of mass, Jacobians) are those the
last physics substep computed, one physics step (3-7 ms) older than qpos: the same convention as
the locomotion env, and saves a kinematics pass per control step.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jaxtyping import Array, Bool, Float, Int, Key
from mujoco import mjx

from psi0_jax.configs.tasks import ReachTaskConfig
from psi0_jax.envs.g1 import constants as c
from psi0_jax.envs.g1.interface import rotation_z
from psi0_jax.envs.g1.model import build_g1_spec
from psi0_jax.envs.tasks.common import (  # noqa: F401  (re-exported: the reach API's home)
    ARM_JOINTS_BY_SIDE,
    HAND_JOINTS_BY_SIDE,
    G1ManipulationTask,
    LowerBodyPolicy,
    TaskProgress,
    checked_config,
    make_stance_policy,
    make_system0_policy,
    side_instructions,
    side_sign,
)

# What this task adds to the G1 model, by name.
TARGET_BODY = "reach_target"  # mocap body: the episode's target point
TARGET_GEOM = "reach_target_marker"  # the drawn sphere on it, for cameras: collides with nothing
FINGERTIP_SITES = tuple(f"{side}_index_tip" for side in c.SIDES)
# The index finger's distal link of each hand (the last index link of the finger chain).
FINGERTIP_BODIES = tuple(
    [body for body in c.HAND_BODIES if body.startswith(f"{side}_") and "_index_" in body][-1]
    for side in c.SIDES
)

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
INSTRUCTIONS = side_instructions(INSTRUCTION_TEMPLATES)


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
    # A geom rather than a site, because the ray-cast head camera draws geoms only; with
    # contype = conaffinity = 0 and no contact pair it takes no part in the physics, and on a
    # mocap body its mass moves nothing.
    target.add_geom(name=TARGET_GEOM, type=mujoco.mjtGeom.mjGEOM_SPHERE,
                    size=[config.target_radius, 0, 0], rgba=[0.9, 0.1, 0.1, 1.0],
                    contype=0, conaffinity=0, group=0)
    return spec.compile()


class ReachTask(G1ManipulationTask):
    """Reach-and-touch on the standing G1: g1_36 actions in, 30 Hz, success as a predicate."""

    instruction_templates = INSTRUCTION_TEMPLATES
    instructions = INSTRUCTIONS

    def __init__(self, config: ReachTaskConfig | None = None,
                 lower_body_policy: LowerBodyPolicy | None = None,
                 mj_model: mujoco.MjModel | None = None):
        config = checked_config(config, ReachTaskConfig, "ReachTask")
        if mj_model is None:
            mj_model = build_reach_model(config)
        super().__init__(config, mj_model, lower_body_policy)
        m = mj_model
        self.fingertip_sites = c.site_ids(m, FINGERTIP_SITES)
        self.fingertip_bodies = m.site_bodyid[self.fingertip_sites].astype(np.int32)
        self._target_mocap = int(m.body_mocapid[c.body_ids(m, [TARGET_BODY])[0]])

    # ---------------------------------------------------------------- interface sizes
    @property
    def observation_size(self) -> dict[str, tuple[int, ...]]:
        return {"state": (self.action_size,), "target": (3,)}

    # ---------------------------------------------------------------- sensing
    def fingertip_pos(self, data: mjx.Data, hand: Int[Array, ""]) -> Float[Array, "3"]:
        return data.site_xpos[jnp.asarray(self.fingertip_sites)[hand]]

    def target_in_robot_frame(self, data: mjx.Data, target_world: Float[Array, "3"]
                              ) -> Float[Array, "3"]:
        """The target relative to the pelvis, in its heading frame (x forward, z up)."""
        return self.in_robot_frame(data, target_world)

    # ---------------------------------------------------------------- episodes
    def _new_episode(self, rng: Key[Array, ""]) -> tuple[mjx.Data, dict]:
        """Initial physics and per-episode info."""
        cfg = self.config
        k_hand, k_template, k_target, k_yaw, k_arm = jax.random.split(rng, 5)
        hand = jax.random.choice(k_hand, jnp.asarray(self._hand_ids))
        template = jax.random.randint(k_template, (), 0, len(INSTRUCTION_TEMPLATES))
        yaw = jnp.where(cfg.init_yaw,
                        jax.random.uniform(k_yaw, (), minval=-math.pi, maxval=math.pi), 0.0)
        qpos, upper = self._start_qpos(yaw, k_arm)

        target_world, target_info = self._draw_target(
            k_target, hand, yaw, qpos[self._addr.root_qpos:self._addr.root_qpos + 3])

        mocap = jnp.asarray(self.mocap_pos0).at[self._target_mocap].set(target_world)
        data = self._start_data(qpos, upper, mocap_pos=mocap)
        info = {
            "hand": hand.astype(jnp.int32),
            "instruction_id": (hand * len(INSTRUCTION_TEMPLATES) + template).astype(jnp.int32),
            "target_world": target_world,
            "touch_steps": jnp.zeros((), jnp.int32),
            "success": jnp.zeros((), bool),
            "fallen": jnp.zeros((), bool),
            **target_info,
            **self._start_controller_info(data, upper, self.stand_still_commands(yaw)),
        }
        return data, info

    def _draw_target(self, key: Key[Array, ""], hand: Int[Array, ""], yaw: Float[Array, ""],
                     pelvis: Float[Array, "3"]) -> tuple[Float[Array, "3"], dict[str, Array]]:
        """The episode's target in the world at reset, and any info entries a task variant
        needs to move it later (none here: the target stays put)."""
        local = jax.random.uniform(key, (3,), minval=self._target_box[0],
                                   maxval=self._target_box[1])
        return pelvis + rotation_z(yaw) @ self._mirror(local, hand), {}

    @property
    def _target_box(self) -> Float[Array, "2 3"]:
        """The box targets are drawn from, in the heading frame with the outward axis as +y:
        rows low, high; columns forward, outward, height."""
        cfg = self.config
        return jnp.array([[cfg.target_forward[0], cfg.target_outward[0], cfg.target_height[0]],
                          [cfg.target_forward[1], cfg.target_outward[1], cfg.target_height[1]]])

    @staticmethod
    def _mirror(local: Float[Array, "3"], hand: Int[Array, ""]) -> Float[Array, "3"]:
        """A heading-frame offset whose y is outward, turned to the chosen hand's side."""
        return local.at[1].multiply(side_sign(hand))

    def _observe(self, data: mjx.Data, info: dict) -> dict[str, Array]:
        return {"state": self.proprioception(data),
                "target": jnp.nan_to_num(self.target_in_robot_frame(data, info["target_world"]))}

    def _distance(self, data: mjx.Data, info: dict) -> Float[Array, ""]:
        return jnp.linalg.norm(self.fingertip_pos(data, info["hand"]) - info["target_world"])

    def _progress(self, data: mjx.Data, info: dict, fallen: Bool[Array, ""]) -> TaskProgress:
        cfg = self.config
        touch_steps, success_now = reach_predicate(
            self.fingertip_pos(data, info["hand"]), info["target_world"], info["touch_steps"],
            fallen, cfg.success_radius, cfg.success_hold_steps)
        return TaskProgress({"touch_steps": touch_steps}, success_now, jnp.zeros((), bool))
