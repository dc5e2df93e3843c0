"""What every loco-manipulation task on the G1 shares: the g1_36 interface, the 30 Hz control
step with the lower-body controller on its own 50 Hz clock, the proprioception, the fall test,
the pluggable lower-body controllers, and the protocol the closed loop drives.

A task subclasses `G1ManipulationTask`, builds its MuJoCo model on top of `build_g1_spec`, and
adds its objects, its episode sampling, observation and predicate; see `tasks.reach` for the
rates and the conventions (which this module implements once for all tasks).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple, Protocol, Self, runtime_checkable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jaxtyping import Array, Bool, Float, Int, Key
from mujoco import mjx

from psi0_jax.configs.tasks import G1TaskConfig
from psi0_jax.data.layouts import G1_36, G1_LOCOMOTION_COMMANDS, G1_UPPER_BODY
from psi0_jax.envs.base import MjxEnv, State, physics_is_healthy, tree_where
from psi0_jax.envs.g1 import constants as c
from psi0_jax.envs.g1.interface import (
    ACTOR_FRAME,
    COMMANDS,
    REFERENCE_POSES,
    GaitClock,
    LowerBodyActions,
    actor_frame,
    roll_pitch_yaw,
    rotation_z,
    stack_frame,
    yaw_of,
)
from psi0_jax.envs.g1.model import default_qpos


class LowerBodyInputs(NamedTuple):
    """What a task hands its lower-body controller on each of the controller's ticks."""

    data: mjx.Data  # the physics state now
    step: Int[Array, ""]  # controller ticks since the episode began: the gait clock's time
    com_offset: Float[Array, "2"]  # centre of mass over the feet vs. the default pose's, heading xy
    com_velocity: Float[Array, "2"]  # pelvis velocity, heading frame xy


def _no_state(inputs: LowerBodyInputs, command: Float[Array, "8"]) -> tuple[()]:
    del inputs, command
    return ()


@dataclasses.dataclass(frozen=True)
class LowerBodyController:
    """A lower-body controller whose state the task carries from tick to tick (in
    info["lower_body_state"]): `init(inputs, command) -> state` at reset, then
    `act(inputs, command, state) -> (15 targets, state)` on every tick (legs, then waist)."""

    act: Callable[[LowerBodyInputs, Float[Array, "8"], Any], tuple[Float[Array, "15"], Any]]
    init: Callable[[LowerBodyInputs, Float[Array, "8"]], Any] = _no_state


# What the tasks take: a controller, or a stateless `policy(inputs, command) -> 15 targets`.
LowerBodyPolicy = (LowerBodyController
                   | Callable[[LowerBodyInputs, Float[Array, "8"]], Float[Array, "15"]])


def as_controller(policy: LowerBodyPolicy) -> LowerBodyController:
    """`policy` as a `LowerBodyController` (a stateless function gets an empty state)."""
    if isinstance(policy, LowerBodyController):
        return policy

    def act(inputs: LowerBodyInputs, command: Float[Array, "8"], state: Any
            ) -> tuple[Float[Array, "15"], Any]:
        return policy(inputs, command), state

    return LowerBodyController(act=act)

ARM_JOINTS_BY_SIDE = (c.LEFT_ARM_JOINTS, c.RIGHT_ARM_JOINTS)
HAND_JOINTS_BY_SIDE = (c.LEFT_HAND_JOINTS, c.RIGHT_HAND_JOINTS)

assert G1_LOCOMOTION_COMMANDS == G1_36.span(COMMANDS.field_names[0], COMMANDS.field_names[-1])


def side_instructions(templates: Sequence[str]) -> tuple[str, ...]:
    """Every template for the left hand, then every one for the right ("{side}" filled in):
    instruction_id // len(templates) is then the hand (0 left, 1 right)."""
    return tuple(template.format(side=side) for side in c.SIDES for template in templates)


def checked_config(config: G1TaskConfig | None, config_class: type[G1TaskConfig],
                   task_name: str) -> G1TaskConfig:
    """The task's config (its defaults when None), refused with a TypeError when it is another
    task's and validated."""
    config = config_class() if config is None else config
    if not isinstance(config, config_class):
        raise TypeError(f"{task_name} needs a {config_class.__name__}, got "
                        f"{type(config).__name__} (psi0_jax.envs.tasks.make_task builds the task "
                        "a config names)")
    config.validate()
    return config


def side_sign(hand: Array) -> Array:
    """+1 for the left hand, -1 for the right: the outward direction of the hand along the
    heading frame's y axis (left is +y)."""
    return jnp.where(hand == 0, 1.0, -1.0)


def yaw_quat(yaw: Float[Array, ""]) -> Float[Array, "4"]:
    """The unit quaternion (w, x, y, z) of a turn by `yaw` about the vertical."""
    return jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])


@runtime_checkable
class LocoManipulationTask(Protocol):
    """What the closed loop (`pipeline.closed_loop.Pipeline`) and the demo recorder need of a
    task: brax's pure reset/step on the g1_36 action, the instruction texts its episodes draw
    (state.info["instruction_id"] indexes them), and a copy around another lower-body policy.

    Its states carry obs["state"] [36] (g1_36 proprioception) and obs["target"] [3] (the goal
    in the robot frame), info "hand", "instruction_id", "target_world" [3], latched "success"
    and "fallen", "lower_body" (which of its lower-body controllers drives the world), and
    metrics "distance" (to the goal, m) and "nonfinite_resets".
    """

    config: Any
    mj_model: mujoco.MjModel
    instructions: tuple[str, ...]
    scene_keys: tuple[str, ...]  # obs entries (3-vectors, robot frame) that describe the scene

    @property
    def action_size(self) -> int: ...

    @property
    def scene_dim(self) -> int: ...

    @property
    def scene_state_names(self) -> tuple[str, ...]: ...

    def scene_state(self, obs: Mapping[str, Array]) -> Float[Array, "*b s"]: ...

    @property
    def dt(self) -> float: ...

    def instruction(self, instruction_id: int) -> str: ...

    def reset(self, rng: Key[Array, ""]) -> State: ...

    def step(self, state: State, action: Float[Array, "36"]) -> State: ...

    def with_lower_body_policy(self, lower_body_policy: LowerBodyPolicy) -> Self: ...

    def with_lower_body_policies(self, policies: Sequence[LowerBodyPolicy | None]) -> Self: ...


class TaskProgress(NamedTuple):
    """What a task's predicate says after a control step (`G1ManipulationTask._progress`)."""

    info: dict[str, Array]  # the task's own info entries, updated (e.g. hold counters)
    success_now: Bool[Array, ""]  # the predicate completed on this step
    failed: Bool[Array, ""]  # a task failure that ends the episode (beyond falling)


class G1ManipulationTask(MjxEnv):
    """The G1 with g1_36 actions at 30 Hz: upper-body targets straight to the PD actuators, the
    8 commands through the lower-body controller. Subclasses set `instruction_templates` and
    `instructions` and implement the four methods under "what each task adds"; reset and step
    are shared."""

    instruction_templates: tuple[str, ...] = ()  # "{side}" templates, in id order per hand
    instructions: tuple[str, ...] = ()  # side_instructions(instruction_templates)
    # What a camera would show System-2 beyond the robot: these obs entries (3-vectors in the
    # robot frame), concatenated, are the scene state demos record as
    # observation.environment_state and the closed loop turns into the scene token.
    scene_keys: tuple[str, ...] = ("target",)

    def __init__(self, config: G1TaskConfig, mj_model: mujoco.MjModel,
                 lower_body_policy: LowerBodyPolicy | None = None):
        super().__init__(mj_model, config.robot.n_substeps)
        self.config = config
        m = mj_model
        qpos0 = default_qpos(m, config.robot)
        self._qpos0 = qpos0.astype(np.float32)
        self._addr = c.g1_addresses(m)
        self._upper_qvel = c.joint_indices(m, c.UPPER_BODY_JOINTS_G1_36, "qvel")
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
        # Mocap poses as the model places them; tasks move their own mocap bodies at reset.
        self.mocap_pos0 = data.mocap_pos.astype(np.float32)
        self.mocap_quat0 = data.mocap_quat.astype(np.float32)
        self._ticks = config.physics_steps_per_system0
        # Every world runs lower_body_policies[info["lower_body"]]; one controller unless the
        # task was built by `with_lower_body_policies` to compare several in one program.
        self.lower_body_policies: tuple[LowerBodyController, ...] = (as_controller(
            make_stance_policy(self) if lower_body_policy is None else lower_body_policy),)

    @property
    def lower_body_policy(self) -> LowerBodyController:
        """The controller of worlds whose info["lower_body"] is 0 (all, by default)."""
        return self.lower_body_policies[0]

    def with_lower_body_policy(self, lower_body_policy: LowerBodyPolicy) -> Self:
        """The same task (sharing its MuJoCo model) around another lower-body controller."""
        return type(self)(self.config, lower_body_policy=lower_body_policy,
                          mj_model=self.mj_model)

    def with_lower_body_policies(self, policies: Sequence[LowerBodyPolicy | None]) -> Self:
        """The same task with several lower-body controllers (None: the scripted stance), each
        world picking one by its info["lower_body"] index (0 after reset; set it on the reset
        state to choose). Every controller is evaluated on every world and the world's own
        result kept, so one compiled program compares them on the same episodes; the
        controllers are small beside a physics step."""
        if not policies:
            raise ValueError("with_lower_body_policies needs at least one controller")
        task = type(self)(self.config, mj_model=self.mj_model)
        task.lower_body_policies = tuple(as_controller(make_stance_policy(task) if p is None
                                                       else p) for p in policies)
        return task

    def _lower_body_act(self, inputs: LowerBodyInputs, command: Float[Array, "8"],
                        states: tuple[Any, ...], index: Int[Array, ""]
                        ) -> tuple[Float[Array, "15"], tuple[Any, ...]]:
        """The world's controller's targets, and every controller's next state."""
        acted = [policy.act(inputs, command, state)
                 for policy, state in zip(self.lower_body_policies, states, strict=True)]
        targets = [target for target, _ in acted]
        target = targets[0] if len(targets) == 1 else jnp.stack(targets)[index]
        return target, tuple(state for _, state in acted)

    # ---------------------------------------------------------------- interface sizes
    @property
    def action_size(self) -> int:
        return G1_36.dim

    @property
    def scene_dim(self) -> int:
        return 3 * len(self.scene_keys)

    @property
    def scene_state_names(self) -> tuple[str, ...]:
        return tuple(f"{key}_{axis}" for key in self.scene_keys for axis in "xyz")

    def scene_state(self, obs: Mapping[str, Array]) -> Float[Array, "*b s"]:
        """The scene state of one observation (or a batch of them): `scene_keys` in order."""
        return jnp.concatenate([obs[key] for key in self.scene_keys], axis=-1)

    def instruction(self, instruction_id: int) -> str:
        """The instruction text of an episode (host side: strings never enter JAX)."""
        return self.instructions[int(instruction_id)]

    def instruction_hand(self, instruction_id: int) -> str:
        """The hand ("left" or "right") an instruction names."""
        return c.SIDES[int(instruction_id) // len(self.instruction_templates)]

    def stand_still_commands(self, yaw: Float[Array, ""], height: float | None = None
                             ) -> Float[Array, "8"]:
        """Torso level, `height` (default: the standing pose's), no motion, keep the heading."""
        height = self.default_height if height is None else height
        command = jnp.zeros(COMMANDS.dim)
        command = command.at[COMMANDS.slice("base_height")].set(height)
        return command.at[COMMANDS.slice("target_yaw")].set(yaw)

    # ---------------------------------------------------------------- sensing
    def _heading(self, data: mjx.Data) -> tuple[Float[Array, ""], Float[Array, "3 3"]]:
        yaw = yaw_of(data.xmat[self._pelvis])
        return yaw, rotation_z(yaw)

    def pelvis_pos(self, data: mjx.Data) -> Float[Array, "3"]:
        return data.qpos[self._addr.root_qpos:self._addr.root_qpos + 3]

    def in_robot_frame(self, data: mjx.Data, point_world: Float[Array, "3"]) -> Float[Array, "3"]:
        """A world point relative to the pelvis, in its heading frame (x forward, z up)."""
        _, heading = self._heading(data)
        return heading.T @ (point_world - self.pelvis_pos(data))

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
            roll_pitch_yaw(heading.T @ data.xmat[self._torso]))
        state = state.at[G1_36.slice("base_height")].set(data.qpos[self._addr.root_qpos + 2])
        state = state.at[G1_36.slice("base_velocity")].set(
            jnp.stack([velocity[0], velocity[1], yaw_rate]))
        state = state.at[G1_36.slice("target_yaw")].set(yaw)
        return jnp.nan_to_num(state)

    def system0_frame(self, data: mjx.Data, command: Float[Array, "8"],
                      last_action: Float[Array, "15"], gait_phase: Float[Array, "2"]
                      ) -> Float[Array, " frame"]:
        """One System-0 actor frame of this robot (the interface's, without noise)."""
        return actor_frame(data, self._addr, self._pelvis, self.default_lower, self.default_upper,
                           command, last_action, gait_phase)

    def lower_body_inputs(self, data: mjx.Data, step: Int[Array, ""]) -> LowerBodyInputs:
        """What the lower-body controller reads at its `step`-th tick of the episode: the
        physics state and, for the scripted stance, the centre-of-mass offset and pelvis
        velocity (heading frame, xy) that a simulator knows."""
        _, heading = self._heading(data)
        feet = jnp.mean(data.site_xpos[self._foot_sites], axis=0)
        com = heading.T @ (data.subtree_com[self._pelvis] - feet)
        velocity = heading.T @ data.qvel[self._addr.root_qvel:self._addr.root_qvel + 3]
        return LowerBodyInputs(data=data, step=jnp.asarray(step, jnp.int32),
                               com_offset=jnp.nan_to_num(com[:2] - self.default_com_offset),
                               com_velocity=jnp.nan_to_num(velocity[:2]))

    # ---------------------------------------------------------------- episodes
    def _start_qpos(self, yaw: Float[Array, ""], arm_key: Key[Array, ""]
                    ) -> tuple[Float[Array, " nq"], Float[Array, "28"]]:
        """The standing pose turned to `yaw`, with `init_arm_noise` on the arms (clipped to the
        joint ranges): (qpos, its upper-body joint positions in g1_36 order)."""
        qpos = jnp.asarray(self._qpos0)
        qpos = qpos.at[self._addr.root_qpos + 3:self._addr.root_qpos + 7].set(yaw_quat(yaw))
        noise = jax.random.uniform(arm_key, qpos.shape, minval=-1.0, maxval=1.0)
        qpos = qpos + self.config.init_arm_noise * noise * self._arm_qpos_noise_mask
        upper = jnp.clip(qpos[self._addr.upper_qpos], self.upper_range[:, 0],
                         self.upper_range[:, 1])
        return qpos.at[self._addr.upper_qpos].set(upper), upper

    def _start_data(self, qpos: Float[Array, " nq"], upper: Float[Array, "28"],
                    mocap_pos: Float[Array, "nmocap 3"] | None = None,
                    mocap_quat: Float[Array, "nmocap 4"] | None = None) -> mjx.Data:
        """Physics at rest in `qpos`, the PD targets holding the pose.

        Beyond kinematics, reset runs the centre-of-mass pass and the bias forces (gravity at
        rest), so an expert's Jacobians and gravity compensation are valid from the first step
        without the collision and constraint work of a full forward pass.
        """
        data = mjx.make_data(self.sys)
        ctrl = jnp.zeros(self.mj_model.nu).at[self._addr.lower_act].set(self.default_lower)
        ctrl = ctrl.at[self._addr.upper_act].set(upper)
        data = data.replace(qpos=qpos, qvel=jnp.zeros(self.mj_model.nv), ctrl=ctrl)
        if mocap_pos is not None:
            data = data.replace(mocap_pos=mocap_pos)
        if mocap_quat is not None:
            data = data.replace(mocap_quat=mocap_quat)
        data = mjx.kinematics(self.sys, data)
        # Kinematics leaves the cameras at the origin (MuJoCo poses them in a pass of their
        # own): without it a camera rendering the reset state sees nothing.
        data = mjx.camlight(self.sys, data)
        data = mjx.com_pos(self.sys, data)
        data = mjx.com_vel(self.sys, data)
        return mjx.rne(self.sys, data)

    def _start_controller_info(self, data: mjx.Data, upper: Float[Array, "28"],
                               command: Float[Array, "8"]) -> dict[str, Array]:
        """The info entries of the control loop at reset: the last action holds the start pose
        with `command`, the lower-body targets the default pose, and every lower-body
        controller its initial state."""
        inputs = self.lower_body_inputs(data, jnp.zeros((), jnp.int32))
        last_action = jnp.zeros(G1_36.dim).at[G1_UPPER_BODY].set(upper)
        last_action = last_action.at[G1_LOCOMOTION_COMMANDS].set(command)
        return {
            "last_action": last_action,
            "lower_target": jnp.asarray(self.default_lower),
            "lower_body_state": tuple(policy.init(inputs, command)
                                      for policy in self.lower_body_policies),
            "physics_step": jnp.zeros((), jnp.int32),
            "step": jnp.zeros((), jnp.int32),
            "lower_body": jnp.zeros((), jnp.int32),  # index into lower_body_policies
        }

    # ---------------------------------------------------------------- what each task adds
    def _new_episode(self, rng: Key[Array, ""]) -> tuple[mjx.Data, dict]:
        """A fresh episode's physics state and info (its goal, instruction and counters)."""
        raise NotImplementedError

    def _observe(self, data: mjx.Data, info: dict) -> dict[str, Array]:
        """The task's observation: "state" (g1_36 proprioception) and its scene entries."""
        raise NotImplementedError

    def _distance(self, data: mjx.Data, info: dict) -> Float[Array, ""]:
        """Distance to the goal (m), penalised every step and logged as `distance`."""
        raise NotImplementedError

    def _progress(self, data: mjx.Data, info: dict, fallen: Bool[Array, ""]) -> TaskProgress:
        """This step's predicate bookkeeping, after the physics."""
        raise NotImplementedError

    # ---------------------------------------------------------------- reset and step
    def reset(self, rng: Key[Array, ""]) -> State:
        rng, k_episode = jax.random.split(rng)
        data, info = self._new_episode(k_episode)
        info["rng"] = rng
        metrics = {"distance": self._distance(data, info), "success": jnp.zeros(()),
                   "nonfinite_resets": jnp.zeros(())}
        return State(pipeline_state=data, obs=self._observe(data, info), reward=jnp.zeros(()),
                     done=jnp.zeros(()), metrics=metrics, info=info)

    def step(self, state: State, action: Float[Array, "36"]) -> State:
        """One 30 Hz control step: physics with the lower-body controller, then the task's
        predicate. Success is latched and lost to a fall or a task failure, both terminal."""
        cfg = self.config
        info = dict(state.info)
        rng, k_reset = jax.random.split(info["rng"])
        action = self._sanitize(action, info["last_action"])
        data, info = self._physics(state.pipeline_state, info, action)
        healthy = physics_is_healthy(data, cfg.max_joint_velocity)

        fallen = self._fallen(data, info["fallen"])
        progress = self._progress(data, info, fallen)
        success = (info["success"] | progress.success_now) & ~fallen & ~progress.failed
        distance = self._distance(data, info)
        reward = cfg.reward_distance * distance + cfg.reward_success * progress.success_now
        info.update(progress.info, rng=rng, success=success, fallen=fallen, last_action=action,
                    step=info["step"] + 1)

        # A world whose physics blew up restarts in place; the recorder sees the count.
        fresh_data, fresh_info = self._new_episode(k_reset)
        fresh_info.update(rng=rng, lower_body=info["lower_body"])  # same controller after it
        data, info = self._restart_unhealthy(healthy, data, info, (fresh_data, fresh_info))

        metrics = dict(state.metrics)
        metrics.update(distance=jnp.where(healthy, jnp.nan_to_num(distance), 0.0),
                       success=info["success"].astype(jnp.float32),
                       nonfinite_resets=(~healthy).astype(jnp.float32))
        done = (fallen | progress.failed | ~healthy).astype(jnp.float32)
        return state.replace(pipeline_state=data, obs=self._observe(data, info),
                             reward=jnp.where(healthy, jnp.nan_to_num(reward), 0.0), done=done,
                             metrics=metrics, info=info)

    def _sanitize(self, action: Float[Array, "36"], last_action: Float[Array, "36"]
                  ) -> Float[Array, "36"]:
        """NaN/inf entries keep last step's value; joint targets stay within joint ranges."""
        action = jnp.where(jnp.isfinite(action), action, last_action)
        upper = jnp.clip(action[G1_UPPER_BODY], self.upper_range[:, 0], self.upper_range[:, 1])
        return action.at[G1_UPPER_BODY].set(upper)

    def _physics(self, data: mjx.Data, info: dict, action: Float[Array, "36"]
                 ) -> tuple[mjx.Data, dict]:
        """n_substeps physics steps; the lower-body controller acts on its own 50 Hz ticks.

        The controller is evaluated every substep and its output and state kept only on ticks
        (a select, which is what a `lax.cond` on a per-world flag becomes under vmap anyway); a
        trained System-0 is a small MLP, cheap beside a physics step. The physics step counter
        starts at 0 with the episode, so the controller's tick count is its episode time.
        """
        command = action[G1_LOCOMOTION_COMMANDS]
        upper_target = action[G1_UPPER_BODY]

        def substep(carry, _):
            data, lower_target, states, counter = carry
            tick = counter % self._ticks == 0
            inputs = self.lower_body_inputs(data, counter // self._ticks)
            new_target, new_states = self._lower_body_act(inputs, command, states,
                                                          info["lower_body"])
            lower_target = jnp.where(tick, new_target, lower_target)
            states = tree_where(tick, new_states, states)
            ctrl = data.ctrl.at[self._addr.lower_act].set(lower_target)
            ctrl = ctrl.at[self._addr.upper_act].set(upper_target)
            data = mjx.step(self.sys, data.replace(ctrl=ctrl))
            return (data, lower_target, states, counter + 1), None

        carry = (data, info["lower_target"], info["lower_body_state"], info["physics_step"])
        (data, lower_target, states, counter), _ = jax.lax.scan(
            substep, carry, None, length=self.config.robot.n_substeps)
        info = dict(info, lower_target=lower_target, lower_body_state=states,
                    physics_step=counter)
        return data, info

    def _fallen(self, data: mjx.Data, fallen_before: Bool[Array, ""]) -> Bool[Array, ""]:
        """Latched: the pelvis is below `fall_height` or tilted beyond `fall_tilt`."""
        pelvis_rot = data.xmat[self._pelvis]
        height = data.qpos[self._addr.root_qpos + 2]
        tilt = jnp.arccos(jnp.clip(pelvis_rot[2, 2], -1.0, 1.0))
        return fallen_before | (height < self.config.fall_height) | (tilt > self.config.fall_tilt)

    def _restart_unhealthy(self, healthy: Bool[Array, ""], data: mjx.Data, info: dict,
                           fresh: tuple[mjx.Data, dict]) -> tuple[mjx.Data, dict]:
        """A world whose physics blew up restarts in place from `fresh` (a new episode, whose
        rng entry is set by the caller); the recorder sees the count in the metrics."""
        fresh_data, fresh_info = fresh
        data = tree_where(healthy, data, fresh_data)
        info = dict(info)
        for key, fresh_value in fresh_info.items():
            info[key] = tree_where(healthy, info[key], fresh_value)
        return data, info


# ------------------------------------------------------------------------ lower-body policies
def make_stance_policy(task: G1ManipulationTask
                       ) -> Callable[[LowerBodyInputs, Float[Array, "8"]], Float[Array, "15"]]:
    """Hold the default leg and waist pose, balancing with the ankles; ignores the commands.

    The ankle-pitch targets move with the forward offset of the centre of mass over the feet
    (and its velocity), which raises the stance's effective stiffness above the m*g*h it needs.
    Sideways, the feet are wide enough apart that the plain PD holds.
    """
    gains = task.config.stance
    default = jnp.asarray(task.default_lower)
    ankles = np.asarray([c.LOWER_BODY_JOINTS.index(j) for j in c.ANKLE_PITCH_JOINTS])
    pitch_mask = jnp.zeros(len(c.LOWER_BODY_JOINTS)).at[ankles].set(1.0)

    def stance(inputs: LowerBodyInputs, commands: Float[Array, "8"]) -> Float[Array, "15"]:
        del commands
        lean = (gains.com_gain * inputs.com_offset[0]
                + gains.com_velocity_gain * inputs.com_velocity[0])
        return default + lean * pitch_mask

    return stance


def make_system0_policy(task: G1ManipulationTask,
                        policy: Callable[[Any, Mapping[str, Array]], Array],
                        params: Any, assets: Mapping[str, Any]) -> LowerBodyController:
    """A trained System-0 (`system0.checkpoint.restore_policy`) as the task's lower-body
    controller, observing and acting exactly as in its locomotion env: the same actor frames
    (`interface.actor_frame`, stacked `obs_history` deep, the gait clock on the controller's
    own ticks since the episode began), and the same targets from its actions
    (`interface.LowerBodyActions`), all rebuilt from the checkpoint's assets.

    A policy trained with one step of action latency (`randomization.action_delay_steps` in its
    config) gets it here too: it learned to act for the step after next, so its targets drive
    the legs one tick late, as in training. Observation noise stays off: a task's rollout is
    the deterministic evaluation.

    Refuses, naming the field, a checkpoint whose joints, rate, commands, actor frame or
    default pose differ from the task's, since its actions would then mean other targets.
    """
    actions, clock, obs_history = system0_interface(task, assets)
    delayed = bool(trained_action_delay(assets))
    actor_key = assets.get("actor_obs_key", "state")

    def observe(inputs: LowerBodyInputs, command: Float[Array, "8"],
                last_action: Float[Array, "15"]) -> Float[Array, " frame"]:
        return task.system0_frame(inputs.data, command, last_action,
                                  clock.phase(inputs.step, command))

    def init(inputs: LowerBodyInputs, command: Float[Array, "8"]) -> dict[str, Array]:
        last_action = jnp.zeros(len(c.LOWER_BODY_JOINTS))
        frame = observe(inputs, command, last_action)
        return {"history": jnp.tile(frame, obs_history), "last_action": last_action}

    def act(inputs: LowerBodyInputs, command: Float[Array, "8"], state: dict[str, Array]
            ) -> tuple[Float[Array, "15"], dict[str, Array]]:
        history = stack_frame(state["history"], observe(inputs, command, state["last_action"]))
        action = actions.clip_action(policy(params, {actor_key: history}))
        applied = state["last_action"] if delayed else action
        return actions.target(command, applied), {"history": history, "last_action": action}

    return LowerBodyController(act=act, init=init)


def trained_action_delay(assets: Mapping[str, Any]) -> int:
    """Control steps between a System-0 action and the physics seeing it, as its checkpoint's
    env config trained it (0 for a config without the field)."""
    g1 = assets.get("config", {}).get("g1", {}) if isinstance(assets.get("config"), Mapping) \
        else {}
    delay = int(g1.get("randomization", {}).get("action_delay_steps", 0))
    if delay not in (0, 1):
        raise ValueError(f"System-0 checkpoint: config.g1.randomization.action_delay_steps "
                         f"{delay} must be 0 or 1")
    return delay


def system0_interface(task: G1ManipulationTask, assets: Mapping[str, Any]
                      ) -> tuple[LowerBodyActions, GaitClock, int]:
    """(what the checkpoint's actions mean on `task`'s robot, its gait clock, its number of
    stacked actor frames), from System-0 checkpoint assets; a ValueError names any field that
    does not fit the task, with both values."""
    cfg = task.config
    where = f"System-0 checkpoint does not fit the {type(task).__name__}"

    def field(name: str) -> Any:
        if name not in assets:
            raise ValueError(f"{where}: its assets have no {name!r} (not a G1 locomotion "
                             "checkpoint?)")
        return assets[name]

    def require(ok: bool, what: str) -> None:
        if not ok:
            raise ValueError(f"{where}: {what}")

    def require_close(name: str, want: np.ndarray, what: str) -> None:
        got = np.asarray(field(name), np.float32)
        require(got.shape == want.shape and np.allclose(got, want, atol=1e-5),
                f"{name} {got.tolist()} != the task's {what} {want.tolist()}")

    joints = list(field("controlled_joints"))
    require(joints == list(c.LOWER_BODY_JOINTS),
            f"controlled_joints {joints} != {list(c.LOWER_BODY_JOINTS)}")
    ctrl_dt = float(field("ctrl_dt"))
    require(math.isclose(ctrl_dt, 1.0 / cfg.system0_hz, rel_tol=1e-6),
            f"ctrl_dt {ctrl_dt} != 1/task.system0_hz = {1.0 / cfg.system0_hz}")
    commands = [list(f) for f in field("commands")]
    require(commands == [list(f) for f in COMMANDS.fields],
            f"commands {commands} != {[list(f) for f in COMMANDS.fields]}")
    frame = [list(f) for f in field("actor_frame")]
    require(frame == [list(f) for f in ACTOR_FRAME.fields],
            f"actor_frame {frame} != {[list(f) for f in ACTOR_FRAME.fields]}")
    obs_history = int(field("obs_history"))
    require(obs_history >= 1, f"obs_history {obs_history} must be >= 1")
    shapes = field("obs_shapes")
    actor_key = assets.get("actor_obs_key", "state")
    actor_shape = shapes.get(actor_key) if isinstance(shapes, Mapping) else shapes
    actor_shape = None if actor_shape is None else list(actor_shape)
    require(actor_shape == [ACTOR_FRAME.dim * obs_history],
            f"obs_shapes[{actor_key!r}] {actor_shape} != [{ACTOR_FRAME.dim * obs_history}] "
            f"({obs_history} actor frames of {ACTOR_FRAME.dim})")
    # The actor reads joint positions relative to these poses (the robot configs' standing
    # pose must match).
    require_close("default_joint_pos", task.default_lower, "default leg/waist pose")
    require_close("default_upper_body_pos", task.default_upper, "default upper-body pose")
    kind = field("reference_pose")
    require(kind in REFERENCE_POSES, f"reference_pose {kind!r} is not one of {REFERENCE_POSES}")
    scales = np.asarray(field("action_scales"), np.float32)
    require(scales.shape == (len(c.LOWER_BODY_JOINTS),) and bool(np.all(scales > 0)),
            f"action_scales {scales.tolist()} must be {len(c.LOWER_BODY_JOINTS)} positive values")
    clip = float(field("action_clip"))
    require(clip > 0, f"action_clip {clip} must be positive")
    qpos0 = default_qpos(task.mj_model, cfg.robot)
    actions = LowerBodyActions.build(task.mj_model, qpos0, kind, scales, clip)
    if actions.reference is not None:
        require_close("reference_squat_heights", actions.reference.squat_heights,
                      "reference squat heights (pelvis heights of its squat table)")
    frequency, threshold = float(field("gait_frequency")), float(field("moving_threshold"))
    require(frequency > 0, f"gait_frequency {frequency} must be positive")
    return actions, GaitClock(frequency, threshold, ctrl_dt), obs_history
