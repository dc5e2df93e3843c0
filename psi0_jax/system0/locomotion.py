"""System-0's task (AMO-style): follow 8 locomotion commands with the legs and waist while the
arms and hands move on their own.

Interface (DESIGN.md section 2):
- action: 15 position-target offsets for the 12 leg and 3 waist joints (`LOWER_BODY_JOINTS`
  order), target = reference pose + per-joint scale * clip(action), at 50 Hz; the reference is
  the standing pose or, by default, the pose squatted to the commanded height with the waist at
  the commanded torso angles (`envs.gait.ReferencePose`), so every command is reachable;
- commands (`COMMANDS` layout, the last 8 dims of g1_36): torso roll, pitch, yaw (torso vs. the
  pelvis heading frame), base height, vx, vy (pelvis heading frame), yaw rate, target yaw
  (world). With probability `heading_probability` a command is in heading mode: the yaw-rate
  command then follows the heading error. The actor sees the target yaw as that error, since it
  has no odometry to compare an absolute heading with;
- the 28 upper-body joints track a per-episode sum of sinusoids: a disturbance standing in for
  whatever System-1 does with the arms;
- with `robot.lock_fingers` the model welds the 14 finger joints (faster training). The actor
  frame keeps its 28 upper-body entries: each finger reads its commanded target as its position
  and the target's rate of change as its velocity (at rest in an episode's first frame, as the
  full model starts), which is what the light, stiffly tracking fingers of the full model read
  to within their lag. A zero velocity would be simpler, but a normaliser fitted to it would
  divide the full model's real finger velocities (~1 rad/s) by the noise's spread alone. So a
  policy trained on the locked model runs on the full one unchanged;
- observations: {"state": the last `obs_history` actor frames (oldest first, flattened),
  "privileged_state": the clean current frame plus what only a simulator knows}.

RNG lives in `state.info["rng"]`; episodes, vmap and auto-reset belong to brax's wrappers.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jaxtyping import Array, Bool, Float, Key
from mujoco import mjx

from psi0_jax.configs.envs import G1LocomotionConfig
from psi0_jax.data.layouts import ActionLayout
from psi0_jax.envs import gait
from psi0_jax.envs.base import MjxEnv, State, physics_is_healthy, tree_where
from psi0_jax.envs.g1 import constants as c
from psi0_jax.envs.g1.interface import (
    ACTOR_FRAME,
    COMMANDS,
    GaitClock,
    LowerBodyActions,
    actor_frame,
    is_moving_command,
    roll_pitch_yaw,
    rotation_z,
    stack_frame,
    wrap_angle,
    yaw_of,
)
from psi0_jax.envs.g1.model import build_g1_model, default_qpos, upper_body_pose
from psi0_jax.envs.wrappers import CURRICULUM_PROGRESS
from psi0_jax.system0 import rewards as rw

# What the critic sees beyond the clean actor frame.
PRIVILEGED_EXTRAS = ActionLayout(
    "g1_locomotion_privileged_extras",
    (
        ("linear_velocity", 3),  # pelvis, body frame, m/s
        ("base_height", 1),  # m
        ("foot_contact", 2),  # 0/1 per foot
        ("foot_force", 2),  # normal floor force per foot, in units of the robot's weight
        ("foot_height", 2),  # above each foot's standing height, m
        ("friction", 1),  # foot-floor friction of this world
        ("mass_ratio", 1),  # total mass vs. nominal
        ("kp_ratio", 1),  # mean leg/waist stiffness vs. nominal
        ("kd_ratio", 1),  # mean leg/waist damping vs. nominal
    ),
)

_GRAVITY = 9.81


class G1LocomotionEnv(MjxEnv):
    """The G1 with Dex3-1 hands on a flat floor, driven by System-0's 15 lower-body targets."""

    def __init__(self, config: G1LocomotionConfig | None = None,
                 mj_model: mujoco.MjModel | None = None):
        config = G1LocomotionConfig() if config is None else config
        config.validate()
        if mj_model is None:
            mj_model = build_g1_model(config.robot)
        super().__init__(mj_model, config.robot.n_substeps)
        self.config = config
        m = mj_model
        qpos0 = default_qpos(m, config.robot)
        self._qpos0 = qpos0
        self._addr = c.g1_addresses(m)
        self._default_lower = qpos0[self._addr.lower_qpos]
        # All 28 upper-body joints, welded fingers included (their targets are still observed).
        default_upper, upper_range = upper_body_pose(m, qpos0)
        self._default_upper = default_upper
        lower_range = m.jnt_range[c.joint_ids(m, c.LOWER_BODY_JOINTS)]
        self._lower_range = lower_range.astype(np.float32)
        self._upper_range = upper_range.astype(np.float32)
        upper_names = np.array(c.UPPER_BODY_JOINTS_G1_36)
        self._upper_is_hand = np.isin(upper_names, c.HAND_JOINTS)
        self._upper_is_right = np.char.startswith(upper_names, "right_")
        low, high = upper_range[:, 0], upper_range[:, 1]
        # Each joint's limit farther from its default: where a finger closes (or opens) to.
        self._upper_far = np.where(default_upper - low > high - default_upper, low,
                                   high).astype(np.float32)
        # Left and right hip roll / hip yaw, as indices into the 15 lower-body joints.
        lower_names = list(c.LOWER_BODY_JOINTS)
        self._hip_roll = np.array([lower_names.index(f"{side}_hip_roll_joint") for side in c.SIDES])
        self._hip_yaw = np.array([lower_names.index(f"{side}_hip_yaw_joint") for side in c.SIDES])
        self._pelvis = int(c.body_ids(m, [c.PELVIS_BODY])[0])
        self._torso = int(c.body_ids(m, [c.TORSO_BODY])[0])
        self._foot_sites = c.site_ids(m, c.FOOT_SITES)
        self._foot_site_bodies = m.site_bodyid[self._foot_sites]
        kind = config.robot.foot_collider
        # Per foot, the sensordata addresses of its colliders' (found, force xyz) readings.
        self._foot_sensor_adr = np.stack([
            m.sensor_adr[c.sensor_ids(m, c.foot_contact_sensor_names(side, kind))]
            for side in c.SIDES
        ])
        # The (found, ...) reading of each leg self-collision pair; none without the capsules.
        self._self_contact_adr = (
            m.sensor_adr[c.sensor_ids(m, c.self_contact_sensor_names())]
            if config.robot.leg_self_collision else np.zeros((0,), np.int64))
        data = mujoco.MjData(m)
        data.qpos[:] = qpos0
        mujoco.mj_kinematics(m, data)
        self._foot_stance_z = data.site_xpos[self._foot_sites, 2].copy()
        self._weight = float(m.body_mass.sum()) * _GRAVITY
        self._nominal_mass = float(m.body_mass.sum())
        self._nominal_kp = m.actuator_gainprm[self._addr.lower_act, 0].copy()
        self._nominal_kd = -m.actuator_biasprm[self._addr.lower_act, 2].copy()
        floor = c.geom_ids(m, [c.FLOOR_GEOM])[0]
        self._floor_pairs = np.flatnonzero((m.pair_geom1 == floor) | (m.pair_geom2 == floor))
        self._nominal_friction = float(m.pair_friction[self._floor_pairs[0], 0])
        frame = ACTOR_FRAME
        noise = np.zeros(frame.dim, dtype=np.float32)
        r = config.randomization
        noise[frame.slice("gravity")] = r.gravity_noise
        noise[frame.slice("angular_velocity")] = r.gyro_noise
        noise[frame.slice("joint_pos")] = r.joint_pos_noise
        noise[frame.slice("joint_vel")] = r.joint_vel_noise
        noise[frame.slice("upper_body_pos")] = r.joint_pos_noise
        noise[frame.slice("upper_body_vel")] = r.joint_vel_noise
        self._obs_noise = noise * r.obs_noise_level
        self._upper_qvel = self._addr.upper_qvel
        if not config.per_joint_action_scales:
            scales = np.full(self.action_size, config.action_scale)
        else:
            scales = np.asarray(config.joint_action_scales.per_joint(c.LOWER_BODY_JOINTS))
        # Shared with the tasks that run the trained policy (rebuilt there from the checkpoint).
        self.actions = LowerBodyActions.build(m, qpos0, config.reference_pose, scales,
                                              config.action_clip)
        self.gait_clock = GaitClock(config.gait.frequency, config.commands.moving_threshold,
                                    self.dt)

    # ---------------------------------------------------------------- action parameterisation
    @property
    def action_scales(self) -> np.ndarray:
        """rad of target offset per unit action, `LOWER_BODY_JOINTS` order."""
        return self.actions.scales

    def reference_pose(self, command: Float[Array, "8"]) -> Float[Array, "15"]:
        """The lower-body targets that zero actions ask for under `command`."""
        return self.actions.reference_pose(command)

    def lower_body_target(self, command: Float[Array, "8"], action: Float[Array, "15"]
                          ) -> Float[Array, "15"]:
        """PD targets of the legs and waist for an (already clipped) action."""
        return self.actions.target(command, action)

    def gait_phase(self, info: dict[str, Array]) -> Float[Array, "2"]:
        """The gait clock at `info`'s step, for its command (stance while standing)."""
        return self.gait_clock.phase(info["step"], info["command"])

    def disturbance_scale(self, progress: Float[Array, ""]) -> Float[Array, ""]:
        """Multiplier of arm-motion amplitude and push velocity at a run's `progress`."""
        return self._ramp(self.config.curriculum.disturbance_start, progress)

    def command_scale(self, progress: Float[Array, ""]) -> Float[Array, ""]:
        """Multiplier of the vx, vy and yaw-rate ranges at a run's `progress`."""
        return self._ramp(self.config.curriculum.command_start, progress)

    def _ramp(self, start: float, progress: Float[Array, ""]) -> Float[Array, ""]:
        fraction = jnp.clip(progress / self.config.curriculum.ramp_fraction, 0.0, 1.0)
        return start + (1.0 - start) * fraction

    # ---------------------------------------------------------------- interface sizes
    @property
    def action_size(self) -> int:
        return len(c.LOWER_BODY_JOINTS)

    @property
    def actor_obs_size(self) -> int:
        return ACTOR_FRAME.dim * self.config.obs_history

    @property
    def critic_obs_size(self) -> int:
        return ACTOR_FRAME.dim + PRIVILEGED_EXTRAS.dim

    @property
    def observation_size(self) -> dict[str, tuple[int, ...]]:
        return {"state": (self.actor_obs_size,), "privileged_state": (self.critic_obs_size,)}

    # ---------------------------------------------------------------- sampling
    def _sample_command(self, rng: Key[Array, ""], yaw: Float[Array, ""],
                        scale: Float[Array, ""] | float = 1.0
                        ) -> tuple[Float[Array, "8"], Float[Array, ""]]:
        """A fresh command and its heading-mode flag (1.0: yaw rate follows the target yaw);
        `scale` shrinks the velocity ranges (`command_scale`)."""
        cfg = self.config.commands
        keys = jax.random.split(rng, 10)

        def uniform(key, bounds):
            return jax.random.uniform(key, (), minval=bounds[0], maxval=bounds[1])

        vx, vy, yaw_rate = (scale * uniform(key, bounds) for key, bounds in
                            zip(keys[:3], (cfg.vx, cfg.vy, cfg.yaw_rate), strict=True))
        standing = jax.random.bernoulli(keys[3], cfg.standing_probability)
        heading = jax.random.bernoulli(keys[4], cfg.heading_probability) & ~standing
        target_yaw = jnp.where(heading, yaw + uniform(keys[5], (-math.pi, math.pi)), yaw)
        moving = 1.0 - standing.astype(jnp.float32)
        command = jnp.zeros(COMMANDS.dim)
        command = command.at[COMMANDS.slice("torso_rpy")].set(jnp.stack([
            uniform(keys[6], cfg.torso_roll), uniform(keys[7], cfg.torso_pitch),
            uniform(keys[8], cfg.torso_yaw)]))
        command = command.at[COMMANDS.slice("base_height")].set(uniform(keys[9], cfg.base_height))
        command = command.at[COMMANDS.slice("base_velocity")].set(
            jnp.stack([vx, vy, yaw_rate]) * moving)
        command = command.at[COMMANDS.slice("target_yaw")].set(wrap_angle(target_yaw))
        return command, heading.astype(jnp.float32)

    def _follow_heading(self, command: Float[Array, "8"], heading: Float[Array, ""],
                        yaw: Float[Array, ""], scale: Float[Array, ""] | float = 1.0
                        ) -> Float[Array, "8"]:
        """In heading mode the yaw-rate command steers toward the target yaw (within the
        yaw-rate range times `scale`); otherwise the target yaw follows the robot, so its error
        (what the actor sees) stays zero."""
        cfg = self.config.commands
        target = command[COMMANDS.slice("target_yaw")][0]
        low, high = cfg.yaw_rate
        steer = jnp.clip(cfg.heading_gain * wrap_angle(target - yaw), scale * low, scale * high)
        rate_index = COMMANDS.slice("base_velocity").start + 2
        rate = jnp.where(heading > 0, steer, command[rate_index])
        command = command.at[rate_index].set(rate)
        target = jnp.where(heading > 0, target, yaw)
        return command.at[COMMANDS.slice("target_yaw")].set(wrap_angle(target))

    def _sample_upper_body(self, rng: Key[Array, ""]) -> dict[str, Float[Array, "28 ..."]]:
        """One episode's upper-body motion: per joint, `num_sinusoids` sinusoids (amplitude,
        frequency, phase [28, k]) about the default plus a constant `offset` [28] (a held hand
        shape; 0 elsewhere)."""
        cfg = self.config.upper_body
        shape = (len(c.UPPER_BODY_JOINTS_G1_36), cfg.num_sinusoids)
        k_amp, k_freq, k_phase, k_hold, k_shape = jax.random.split(rng, 5)
        # Arms swing a fraction of their half range about the default; fingers as far as their
        # farther limit (clipped at the nearer one), so closed and open hands are both seen.
        arm_scale = cfg.amplitude * 0.5 * (self._upper_range[:, 1] - self._upper_range[:, 0])
        hand_scale = cfg.hand_amplitude * np.abs(self._upper_far - self._default_upper)
        scale = np.where(self._upper_is_hand, hand_scale, arm_scale)
        # Each sinusoid gets a random share of the total, so the sum never exceeds it.
        share = jax.random.uniform(k_amp, shape) / cfg.num_sinusoids
        # A holding hand (left, right) keeps one random shape instead of swinging.
        hand_holds = jax.random.bernoulli(k_hold, cfg.hand_hold_probability, (2,))
        holding = jnp.asarray(self._upper_is_hand) & hand_holds[self._upper_is_right.astype(int)]
        fraction = jax.random.uniform(k_shape, (shape[0],))
        offset = fraction * (self._upper_far - self._default_upper)
        return {
            "amplitude": jnp.where(holding[:, None], 0.0, share * scale[:, None]),
            "frequency": jax.random.uniform(k_freq, shape, minval=cfg.frequency[0],
                                            maxval=cfg.frequency[1]),
            "phase": jax.random.uniform(k_phase, shape, minval=0.0, maxval=2 * math.pi),
            "offset": jnp.where(holding, offset, 0.0),
        }

    def _upper_body_target(self, params: dict[str, Array], time: Float[Array, ""],
                           strength: Float[Array, ""] | float = 1.0) -> Float[Array, "28"]:
        return self._upper_body_motion(params, time, strength)[0]

    def _upper_body_motion(self, params: dict[str, Array], time: Float[Array, ""],
                           strength: Float[Array, ""] | float = 1.0
                           ) -> tuple[Float[Array, "28"], Float[Array, "28"]]:
        """The 28 upper-body targets at `time` and their rate of change (rad/s; 0 while a
        joint's target is clipped at its range)."""
        angle = 2 * math.pi * params["frequency"] * time + params["phase"]
        amplitude = strength * params["amplitude"]
        raw = self._default_upper + strength * params["offset"] + jnp.sum(
            amplitude * jnp.sin(angle), axis=-1)
        rate = jnp.sum(amplitude * 2 * math.pi * params["frequency"] * jnp.cos(angle), axis=-1)
        low, high = self._upper_range[:, 0], self._upper_range[:, 1]
        inside = (raw > low) & (raw < high)
        return jnp.clip(raw, low, high), jnp.where(inside, rate, 0.0)

    def _upper_body_at_rest(self, params: dict[str, Array], progress: Float[Array, ""] | float
                            ) -> tuple[Float[Array, "28"], Float[Array, "28"]]:
        """An episode's first upper-body targets, at rest: what `_new_episode` puts the joints
        at, as the locked fingers report it."""
        target = self._upper_body_target(params, jnp.zeros(()),
                                         self.disturbance_scale(jnp.asarray(progress)))
        return target, jnp.zeros_like(target)

    def _sample_push_countdown(self, rng: Key[Array, ""]) -> Array:
        low, high = self.config.randomization.push_interval
        steps = jax.random.uniform(rng, (), minval=low, maxval=high) / self.dt
        return jnp.round(steps).astype(jnp.int32)

    def _ctrl(self, lower_target: Float[Array, "15"], upper_target: Float[Array, "28"]
              ) -> Float[Array, " nu"]:
        ctrl = jnp.zeros(self.mj_model.nu)
        return ctrl.at[self._addr.lower_act].set(lower_target).at[self._addr.upper_act].set(
            self._present_upper(upper_target))

    def _present_upper(self, upper: Float[Array, "28"]) -> Float[Array, " n_upper"]:
        """The entries of a 28-joint upper-body vector for the joints this model has."""
        return upper[self._addr.upper_present] if self._addr.fingers_locked else upper

    # ---------------------------------------------------------------- episodes
    def _new_episode(self, rng: Key[Array, ""], progress: Float[Array, ""] | float = 1.0
                     ) -> tuple[mjx.Data, dict]:
        """Initial physics and per-episode info.

        Only kinematics run here (poses of bodies and sites), not a full forward pass: that is
        all the observations need, `mjx.step` recomputes everything else from qpos/qvel/ctrl,
        and it keeps this cheap enough to evaluate every step for in-place resets (and halves
        the compile time). Contact sensors therefore read zero in the first observation.
        """
        r = self.config.randomization
        k_joint, k_yaw, k_cmd, k_upper, k_push, k_vel = jax.random.split(rng, 6)
        yaw = jnp.where(r.init_yaw, jax.random.uniform(k_yaw, (), minval=-math.pi,
                                                       maxval=math.pi), 0.0)
        qpos = jnp.asarray(self._qpos0, dtype=jnp.float32)
        quat = jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])
        qpos = qpos.at[self._addr.root_qpos + 3:self._addr.root_qpos + 7].set(quat)
        command, heading = self._sample_command(k_cmd, yaw,
                                                self.command_scale(jnp.asarray(progress)))
        # Start in the command's reference pose: starting from the standing pose, a low height
        # command would snap the knees ~1.2 rad on the first step and topple the robot.
        lower = self.reference_pose(command) + jax.random.uniform(
            k_joint, (self.action_size,), minval=-r.init_joint_noise, maxval=r.init_joint_noise)
        lower = jnp.clip(lower, self._lower_range[:, 0], self._lower_range[:, 1])
        upper_params = self._sample_upper_body(k_upper)
        upper = self._upper_body_target(upper_params, jnp.zeros(()),
                                        self.disturbance_scale(jnp.asarray(progress)))
        qpos = qpos.at[self._addr.lower_qpos].set(lower).at[self._addr.upper_qpos].set(
            self._present_upper(upper))
        ref = self.actions.reference
        if ref is not None:  # lower the squatted pelvis onto its feet
            height = jnp.clip(command[COMMANDS.slice("base_height")][0],
                              float(ref.squat_heights.min()), ref.standing_height)
            qpos = qpos.at[self._addr.root_qpos + 2].add(height - ref.standing_height)
        # The pelvis starts moving (world frame): linear xy, then angular about all three axes.
        k_lin, k_ang = jax.random.split(k_vel)
        linear = jax.random.uniform(k_lin, (2,), minval=-1.0, maxval=1.0) * r.init_base_velocity
        angular = jax.random.uniform(k_ang, (3,), minval=-1.0,
                                     maxval=1.0) * r.init_base_angular_velocity
        root = self._addr.root_qvel
        qvel = jnp.zeros(self.mj_model.nv).at[root:root + 2].set(linear)
        qvel = qvel.at[root + 3:root + 6].set(angular)
        data = mjx.make_data(self.sys)
        data = data.replace(qpos=qpos, qvel=qvel,
                            ctrl=self._ctrl(jnp.asarray(self._default_lower, jnp.float32), upper))
        data = mjx.kinematics(self.sys, data)
        info = {
            "command": command,
            "heading_mode": heading,
            "upper_body": upper_params,
            "last_action": jnp.zeros(self.action_size),
            "feet_air_time": jnp.zeros(2),
            "last_contact": jnp.ones(2),
            "push_countdown": self._sample_push_countdown(k_push),
            "step": jnp.zeros((), jnp.int32),
        }
        return data, info

    def reset(self, rng: Key[Array, ""]) -> State:
        rng, k_episode, k_noise = jax.random.split(rng, 3)
        data, info = self._new_episode(k_episode)
        info["rng"] = rng
        # Full strength unless a trainer says otherwise (`wrappers.set_curriculum_progress`).
        info[CURRICULUM_PROGRESS] = jnp.ones(())
        commanded = self._upper_body_at_rest(info["upper_body"], 1.0)
        frame, privileged = self._observe(data, info, k_noise, commanded)
        obs = {"state": jnp.tile(frame, self.config.obs_history), "privileged_state": privileged}
        metrics = {f"reward/{name}": jnp.zeros(()) for name in rw.REWARD_NAMES}
        metrics["nonfinite_resets"] = jnp.zeros(())
        return State(pipeline_state=data, obs=obs, reward=jnp.zeros(()), done=jnp.zeros(()),
                     metrics=metrics, info=info)

    def push_due(self, info: dict[str, Array]) -> Bool[Array, ""]:
        """Whether the next `step` from a state with this `info` kicks the pelvis."""
        return (info["push_countdown"] <= 0) & (self.config.randomization.push_velocity > 0)

    def is_moving_command(self, command: Float[Array, "8"]) -> Bool[Array, ""]:
        """Whether a command asks to move (the gait rewards apply) rather than stand."""
        return is_moving_command(command, self.config.commands.moving_threshold)

    # ---------------------------------------------------------------- step
    def step(self, state: State, action: Float[Array, "15"]) -> State:
        cfg = self.config
        info = dict(state.info)
        rng, k_push, k_interval, k_resample, k_command, k_noise, k_reset = jax.random.split(
            info["rng"], 7)

        # NaN actions (a diverged policy) become zero offsets: hold the reference pose.
        action = self.actions.clip_action(action)
        applied = info["last_action"] if cfg.randomization.action_delay_steps else action
        lower_target = self.lower_body_target(info["command"], applied)
        time = info["step"].astype(jnp.float32) * self.dt
        progress = info[CURRICULUM_PROGRESS]
        strength = self.disturbance_scale(progress)
        commanded = self._upper_body_motion(info["upper_body"], time, strength)
        ctrl = self._ctrl(lower_target, commanded[0])

        data = state.pipeline_state
        push_now = self.push_due(info)
        kick = jax.random.uniform(k_push, (2,), minval=-1.0, maxval=1.0)
        kick = kick * cfg.randomization.push_velocity * strength * push_now
        data = data.replace(qvel=data.qvel.at[self._addr.root_qvel:self._addr.root_qvel + 2].add(kick))
        countdown = jnp.where(push_now, self._sample_push_countdown(k_interval),
                              info["push_countdown"] - 1)

        data = self.physics_step(data, ctrl)
        healthy = physics_is_healthy(data, cfg.max_joint_velocity)

        # Everything measured after the step, with the command that was in force during it.
        pelvis_rot = data.xmat[self._pelvis]
        gravity = -pelvis_rot[2]
        yaw = yaw_of(pelvis_rot)
        heading_rot = rotation_z(yaw)
        qvel = data.qvel
        velocity_world = qvel[self._addr.root_qvel:self._addr.root_qvel + 3]
        angular_body = qvel[self._addr.root_qvel + 3:self._addr.root_qvel + 6]
        velocity_heading = heading_rot.T @ velocity_world
        yaw_rate = (pelvis_rot @ angular_body)[2]
        height = data.qpos[self._addr.root_qpos + 2]
        torso_rpy = roll_pitch_yaw(heading_rot.T @ data.xmat[self._torso])
        contact, _ = self._foot_contacts(data)
        air_time, first_contact, touchdown_air = rw.update_air_time(
            info["feet_air_time"], contact, info["last_contact"], self.dt)
        foot_height = data.site_xpos[self._foot_sites, 2] - self._foot_stance_z
        foot_velocity_xy = self._foot_velocity(data)[:, :2]
        foot_speed = jnp.linalg.norm(foot_velocity_xy, axis=-1)
        command = info["command"]
        velocity_command = command[COMMANDS.slice("base_velocity")]
        moving = self.is_moving_command(command)
        lateral = jnp.abs(velocity_command[1]) > cfg.commands.moving_threshold
        lower_qpos = data.qpos[self._addr.lower_qpos]
        reference = self.reference_pose(command)
        # The clock at the end of this step: where the feet should be now.
        phase = self.gait_phase({"step": info["step"] + 1, "command": command})
        tilt = jnp.arccos(jnp.clip(-gravity[2], -1.0, 1.0))
        fell = (height < cfg.fall_height) | (tilt > cfg.fall_tilt)
        rc = cfg.rewards
        terms = {
            "tracking_lin_vel": rw.tracking_lin_vel(velocity_command[:2], velocity_heading[:2],
                                                    rc.tracking_sigma),
            "tracking_yaw_rate": rw.tracking_yaw_rate(velocity_command[2], yaw_rate,
                                                      rc.tracking_sigma),
            "base_height": rw.tracking_base_height(command[COMMANDS.slice("base_height")][0],
                                                   height, rc.height_sigma),
            "torso_orientation": rw.tracking_torso_orientation(
                command[COMMANDS.slice("torso_rpy")], torso_rpy, rc.orientation_sigma),
            "feet_air_time": rw.feet_air_time(touchdown_air, first_contact,
                                              rc.air_time_window, moving.astype(jnp.float32)),
            "feet_phase": rw.feet_phase(foot_height,
                                        gait.swing_height_target(phase, rc.swing_height),
                                        rc.feet_phase_sigma),
            "feet_slip": rw.feet_slip(contact, foot_velocity_xy),
            "self_collision": rw.self_collision(
                (data.sensordata[self._self_contact_adr] > 0).astype(jnp.float32)),
            "stand_still": rw.stand_still(lower_qpos, reference, moving.astype(jnp.float32)),
            "hip_deviation": rw.hip_deviation(
                lower_qpos[self._hip_roll], lower_qpos[self._hip_yaw], reference[self._hip_roll],
                reference[self._hip_yaw], lateral.astype(jnp.float32)),
            "feet_clearance": rw.feet_clearance(foot_height, foot_speed, rc.clearance_target),
            "upright": rw.upright(gravity),
            "torque": rw.torque(data.actuator_force[self._addr.lower_act]),
            "action_rate": rw.action_rate(action, info["last_action"]),
            "joint_limit": rw.joint_limit(lower_qpos, self._lower_range[:, 0],
                                          self._lower_range[:, 1], rc.soft_limit_factor),
            "termination": rw.termination(fell),
        }
        # A diverged world earns nothing this step and must not leak NaN into any sum.
        weighted = {name: jnp.where(healthy, jnp.nan_to_num(self.reward_scale(name) * value), 0.0)
                    for name, value in terms.items()}
        reward = sum(weighted.values())

        # Commands: resample now and then, and steer toward the target yaw in heading mode.
        resample = jax.random.bernoulli(k_resample, self.dt / cfg.commands.resample_interval)
        commands_scale = self.command_scale(progress)
        new_command, new_heading = self._sample_command(k_command, yaw, commands_scale)
        command = jnp.where(resample, new_command, command)
        heading = jnp.where(resample, new_heading, info["heading_mode"])
        command = self._follow_heading(command, heading, yaw, commands_scale)

        info.update(
            rng=rng,
            command=command,
            heading_mode=heading,
            last_action=action,
            feet_air_time=air_time,
            last_contact=contact,
            push_countdown=countdown,
            step=info["step"] + 1,
        )

        # A world whose physics blew up restarts in place from a fresh episode.
        fresh_data, fresh_info = self._new_episode(k_reset, progress)
        fresh_info["rng"] = rng
        data = tree_where(healthy, data, fresh_data)
        commanded = tree_where(healthy, commanded,
                               self._upper_body_at_rest(fresh_info["upper_body"], progress))
        # Only the env's own keys: wrappers' bookkeeping (episode metrics, ...) carries on.
        for key, fresh_value in fresh_info.items():
            info[key] = tree_where(healthy, info[key], fresh_value)

        frame, privileged = self._observe(data, info, k_noise, commanded)
        history = jnp.where(healthy, stack_frame(state.obs["state"], frame),
                            jnp.tile(frame, cfg.obs_history))
        obs = {"state": history, "privileged_state": privileged}

        metrics = dict(state.metrics)
        metrics.update({f"reward/{name}": value for name, value in weighted.items()})
        metrics["nonfinite_resets"] = (~healthy).astype(jnp.float32)
        # A reset world is done too, so no return is bootstrapped across the discontinuity.
        done = (fell | ~healthy).astype(jnp.float32)
        return state.replace(pipeline_state=data, obs=obs, reward=jnp.nan_to_num(reward),
                             done=done, metrics=metrics, info=info)

    def reward_scale(self, name: str) -> float:
        """A term's weight in the step reward: its config scale, per control step when the
        config scales by dt (termination is a one-off and never is)."""
        scale = getattr(self.config.rewards, name)
        if self.config.rewards.scale_by_dt and name != "termination":
            scale *= self.dt
        return scale

    # ---------------------------------------------------------------- sensing
    def _foot_contacts(self, data: mjx.Data) -> tuple[Float[Array, "2"], Float[Array, "2"]]:
        """Per foot: touching (0/1) and the floor's normal force (N)."""
        readings = data.sensordata
        found = readings[self._foot_sensor_adr] > 0  # [feet, colliders]
        # Force is in the contact frame, normal first. Readings only count where found: MJX
        # picks a reading per sensor by force, which is only meaningful for a real contact.
        normal = jnp.abs(readings[self._foot_sensor_adr + 1]) * found
        return jnp.any(found, axis=-1).astype(jnp.float32), jnp.sum(normal, axis=-1)

    def _foot_velocity(self, data: mjx.Data) -> Float[Array, "2 3"]:
        def one(site, body):
            jacp, _ = mjx.jac(self.sys, data, data.site_xpos[site], body)
            return jacp.T @ data.qvel

        return jnp.stack([one(s, b) for s, b in
                          zip(self._foot_sites, self._foot_site_bodies, strict=True)])

    def _observe(self, data: mjx.Data, info: dict, rng: Key[Array, ""],
                 commanded_upper: tuple[Float[Array, "28"], Float[Array, "28"]] | None = None
                 ) -> tuple[Float[Array, " frame"], Float[Array, " critic"]]:
        """(noisy actor frame, privileged critic vector), both free of NaN. `commanded_upper`:
        the upper-body (targets, rates) in force, which welded fingers report as their state
        (needed with `robot.lock_fingers` only)."""
        pelvis_rot = data.xmat[self._pelvis]
        qvel = data.qvel
        frame = actor_frame(data, self._addr, self._pelvis, self._default_lower,
                            self._default_upper, info["command"], info["last_action"],
                            self.gait_phase(info), commanded_upper)
        noise = jax.random.uniform(rng, frame.shape, minval=-1.0, maxval=1.0) * self._obs_noise
        contact, force = self._foot_contacts(data)
        sys = self.sys
        extras = jnp.concatenate([
            pelvis_rot.T @ qvel[self._addr.root_qvel:self._addr.root_qvel + 3],
            data.qpos[self._addr.root_qpos + 2:self._addr.root_qpos + 3],
            contact,
            force / self._weight,
            data.site_xpos[self._foot_sites, 2] - self._foot_stance_z,
            sys.pair_friction[self._floor_pairs[0], 0:1] / self._nominal_friction,
            jnp.sum(sys.body_mass, keepdims=True) / self._nominal_mass,
            jnp.mean(sys.actuator_gainprm[self._addr.lower_act, 0] / self._nominal_kp, keepdims=True),
            jnp.mean(-sys.actuator_biasprm[self._addr.lower_act, 2] / self._nominal_kd, keepdims=True),
        ])
        privileged = jnp.nan_to_num(jnp.concatenate([frame, extras]))
        return frame + noise, privileged
