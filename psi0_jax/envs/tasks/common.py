"""What every loco-manipulation task on the G1 shares: the g1_36 interface, the 30 Hz control
step with the lower-body controller on its own 50 Hz clock, the proprioception, the fall test,
the pluggable lower-body controllers, and the protocol the closed loop drives.

A task subclasses `G1ManipulationTask`, builds its MuJoCo model on top of `build_g1_spec`, and
adds its objects, its episode sampling, observation and predicate; see `tasks.reach` for the
rates and the conventions (which this module implements once for all tasks).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple, Protocol, Self, runtime_checkable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jaxtyping import Array, Bool, Float, Int, Key
from mujoco import mjx

from psi0_jax.configs.envs import G1LocomotionConfig
from psi0_jax.configs.tasks import G1TaskConfig
from psi0_jax.data.layouts import G1_36, G1_LOCOMOTION_COMMANDS, G1_UPPER_BODY
from psi0_jax.envs import gait
from psi0_jax.envs.base import MjxEnv, State, physics_is_healthy, tree_where
from psi0_jax.envs.g1 import constants as c
from psi0_jax.envs.g1.interface import (
    ACTOR_FRAME,
    COMMANDS,
    actor_frame,
    roll_pitch_yaw,
    rotation_z,
    yaw_of,
)
from psi0_jax.envs.g1.model import default_qpos

LowerBodyPolicy = Callable[[Mapping[str, Array], Float[Array, "8"]], Float[Array, "15"]]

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
        # The plugged System-0's gait clock (the trained configs' frequency).
        self._gait_frequency = G1LocomotionConfig().gait.frequency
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
        self.lower_body_policies: tuple[LowerBodyPolicy, ...] = (
            make_stance_policy(self) if lower_body_policy is None else lower_body_policy,)

    @property
    def lower_body_policy(self) -> LowerBodyPolicy:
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
        task.lower_body_policies = tuple(make_stance_policy(task) if p is None else p
                                         for p in policies)
        return task

    def _lower_body_target(self, obs: Mapping[str, Array], command: Float[Array, "8"],
                           index: Int[Array, ""]) -> Float[Array, "15"]:
        if len(self.lower_body_policies) == 1:
            return self.lower_body_policies[0](obs, command)
        targets = jnp.stack([policy(obs, command) for policy in self.lower_body_policies])
        return targets[index]

    # ---------------------------------------------------------------- interface sizes
    @property
    def action_size(self) -> int:
        return G1_36.dim

    @property
    def system0_obs_size(self) -> int:
        return ACTOR_FRAME.dim * self.config.system0_obs_history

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

    def _system0_frame(self, data: mjx.Data, command: Float[Array, "8"],
                       last_action: Float[Array, "15"]) -> Float[Array, " frame"]:
        """One System-0 actor frame (the interface's, without noise). The gait clock runs on
        physics time here (the env's runs on its own control steps)."""
        phase = gait.gait_phase(data.time, self._gait_frequency, self._moving_command(command))
        return actor_frame(data, self._addr, self._pelvis, self.default_lower, self.default_upper,
                           command, last_action, phase)

    def _moving_command(self, command: Float[Array, "8"]) -> Float[Array, ""]:
        """1.0 where a command asks to move (the gait clock runs), as the locomotion env says."""
        velocity = command[COMMANDS.slice("base_velocity")]
        threshold = G1LocomotionConfig().commands.moving_threshold
        moving = (jnp.linalg.norm(velocity[:2]) > threshold) | (jnp.abs(velocity[2]) > threshold)
        return moving.astype(jnp.float32)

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
        data = mjx.com_pos(self.sys, data)
        data = mjx.com_vel(self.sys, data)
        return mjx.rne(self.sys, data)

    def _start_controller_info(self, data: mjx.Data, upper: Float[Array, "28"],
                               command: Float[Array, "8"]) -> dict[str, Array]:
        """The info entries of the control loop at reset: the last action holds the start pose
        with `command`, the lower-body controller its default targets and a full history."""
        last_lower_action = jnp.zeros(len(c.LOWER_BODY_JOINTS))
        frame = self._system0_frame(data, command, last_lower_action)
        last_action = jnp.zeros(G1_36.dim).at[G1_UPPER_BODY].set(upper)
        last_action = last_action.at[G1_LOCOMOTION_COMMANDS].set(command)
        return {
            "last_action": last_action,
            "lower_target": jnp.asarray(self.default_lower),
            "system0_last_action": last_lower_action,
            "system0_history": jnp.tile(frame, self.config.system0_obs_history),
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
            new_target = self._lower_body_target(obs, command, info["lower_body"])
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
def make_stance_policy(task: G1ManipulationTask) -> LowerBodyPolicy:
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


def make_system0_policy(task: G1ManipulationTask,
                        policy: Callable[[Any, Mapping[str, Array]], Array],
                        params: Any, assets: Mapping[str, Any]) -> LowerBodyPolicy:
    """A trained System-0 (`rl.checkpoint.restore_policy`) as the task's lower-body controller.

    Refuses a checkpoint whose joints, rates, history, action scale or default pose differ from
    the task's, since its actions would then mean other joint targets.
    """
    cfg = task.config
    task_name = type(task).__name__

    def require(ok: bool, what: str) -> None:
        if not ok:
            raise ValueError(f"System-0 checkpoint does not fit the {task_name}: {what}")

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
    # Policies trained with per-joint scales or a commanded reference pose (issue 24) mean
    # other targets than `default + scale * action`; the tasks do not build those yet.
    require(assets.get("reference_pose", "default") == "default",
            f"reference_pose {assets.get('reference_pose')!r}: the task applies actions around "
            "the default pose only")
    if "action_scales" in assets:
        require(np.allclose(assets["action_scales"], cfg.system0_action_scale),
                f"per-joint action_scales {assets['action_scales']} != task.system0_action_scale "
                f"{cfg.system0_action_scale}")
    scale, clip = float(assets["action_scale"]), float(assets["action_clip"])
    default = jnp.asarray(default)

    def system0(obs: Mapping[str, Array], commands: Float[Array, "8"]) -> Float[Array, "15"]:
        del commands  # already inside obs["state"], as System-0 was trained to read them
        action = policy(params, {actor_key: obs["state"]})
        action = jnp.nan_to_num(action, nan=0.0, posinf=0.0, neginf=0.0)
        return default + scale * jnp.clip(action, -clip, clip)

    return system0
