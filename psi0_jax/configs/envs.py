"""Typed, frozen configs for the simulated G1 and System-0's locomotion task.

Every field carries a comment; `validate()` rejects out-of-range values before any model is
built, with a message naming the field. Angles are radians, lengths metres, times seconds.
"""

from __future__ import annotations

import dataclasses
import math

from psi0_jax.configs.base import Registry, check, check_choice

SOLVERS = ("newton", "cg")
REFERENCE_POSES = ("default", "commanded")
FOOT_COLLIDERS = ("spheres", "box")


def _check_range(value: tuple[float, float], field: str, lo: float = -math.inf,
                 hi: float = math.inf) -> None:
    check(len(value) == 2, field, f"expected (low, high), got {value!r}")
    check(value[0] <= value[1], field, f"low {value[0]} exceeds high {value[1]}")
    check(lo <= value[0] and value[1] <= hi, field, f"{value} must lie within [{lo}, {hi}]")


@dataclasses.dataclass(frozen=True)
class PDGains:
    """Stiffness and damping of one joint group's position actuators."""

    kp: float  # N*m/rad
    kd: float  # N*m*s/rad

    def validate(self, prefix: str) -> None:
        check(self.kp > 0, f"{prefix}.kp", f"must be positive, got {self.kp}")
        check(self.kd >= 0, f"{prefix}.kd", f"must be non-negative, got {self.kd}")


@dataclasses.dataclass(frozen=True)
class G1RobotConfig:
    """How the MjSpec of the G1 is edited into an MJX-friendly model."""

    assets_dir: str = ""  # folder holding g1_with_hands.xml; "" finds the installed assets
    ctrl_dt: float = 0.02  # control period: System-0 runs at 50 Hz
    n_substeps: int = 4  # physics steps per control step (physics dt = ctrl_dt / n_substeps)
    solver: str = "newton"  # constraint solver; Newton converges in few iterations on GPU
    iterations: int = 4  # solver iterations (few: MJX unrolls them, cost grows linearly)
    ls_iterations: int = 8  # line-search iterations per solver iteration
    disable_eulerdamp: bool = True  # implicitfast already treats damping implicitly
    hip: PDGains = PDGains(kp=100.0, kd=2.5)  # hip pitch, roll, yaw
    knee: PDGains = PDGains(kp=150.0, kd=4.0)  # knees carry the most load
    ankle: PDGains = PDGains(kp=40.0, kd=2.0)  # ankles: soft, so feet comply with the floor
    waist: PDGains = PDGains(kp=150.0, kd=4.0)  # waist yaw, roll, pitch
    arm: PDGains = PDGains(kp=40.0, kd=1.0)  # shoulders and elbows
    wrist: PDGains = PDGains(kp=10.0, kd=0.3)  # wrists (5 N*m limit)
    hand: PDGains = PDGains(kp=2.0, kd=0.05)  # Dex3-1 fingers (1.4-2.45 N*m limits)
    joint_frictionloss: float = 0.3  # dry friction of body joints (N*m), as in the XML
    hand_frictionloss: float = 0.0  # finger dry friction; the XML's 0.3 would stall kp=2 fingers
    foot_collider: str = "spheres"  # "spheres": 4 per foot at the sole corners; "box": 1 per foot
    foot_sphere_radius: float = 0.015  # m; spheres keep the sole's lowest point where the XML has it
    foot_friction: float = 0.8  # sliding friction of foot colliders (they win by priority)
    # Capsules along the soles and shins that collide left with right (feet, shins, each foot
    # with the other shin), so crossing legs meet as on the robot; invisible, massless.
    leg_self_collision: bool = True
    hand_colliders: bool = True  # add capsule colliders to palms and fingers (no pairs yet)
    hand_collider_radius: float = 0.01  # m, finger capsules
    palm_collider_radius: float = 0.025  # m, palm capsule
    visual_meshes: bool = True  # keep mesh geoms for rendering when the mesh files exist
    # Weld the 14 Dex3-1 finger joints at their standing angles and drop their actuators (the
    # finger bodies keep their masses, inertias and colliders): nq, nv and nu fall by 14, for
    # faster System-0 training. The locomotion env still observes 28 upper-body joints (the
    # fingers read their commanded targets), so the policy runs on the full model unchanged.
    lock_fingers: bool = False
    default_hip_pitch: float = -0.2  # standing pose: slightly crouched, so knees can extend
    default_knee: float = 0.42  # standing-pose knee flexion
    default_ankle_pitch: float = -0.23  # standing-pose ankle pitch (keeps the sole flat)

    @property
    def physics_dt(self) -> float:
        return self.ctrl_dt / self.n_substeps

    def validate(self, prefix: str = "robot") -> None:
        check(self.ctrl_dt > 0, f"{prefix}.ctrl_dt", f"must be positive, got {self.ctrl_dt}")
        check(self.n_substeps >= 1, f"{prefix}.n_substeps", f"must be >= 1, got {self.n_substeps}")
        check_choice(self.solver, SOLVERS, f"{prefix}.solver")
        check(self.iterations >= 1, f"{prefix}.iterations", "must be >= 1")
        check(self.ls_iterations >= 1, f"{prefix}.ls_iterations", "must be >= 1")
        for name in ("hip", "knee", "ankle", "waist", "arm", "wrist", "hand"):
            getattr(self, name).validate(f"{prefix}.{name}")
        check(self.joint_frictionloss >= 0, f"{prefix}.joint_frictionloss", "must be >= 0")
        check(self.hand_frictionloss >= 0, f"{prefix}.hand_frictionloss", "must be >= 0")
        check_choice(self.foot_collider, FOOT_COLLIDERS, f"{prefix}.foot_collider")
        check(0 < self.foot_sphere_radius <= 0.05, f"{prefix}.foot_sphere_radius",
              f"must lie in (0, 0.05] m, got {self.foot_sphere_radius}")
        check(self.foot_friction > 0, f"{prefix}.foot_friction", "must be positive")
        check(self.hand_collider_radius > 0, f"{prefix}.hand_collider_radius", "must be positive")
        check(self.palm_collider_radius > 0, f"{prefix}.palm_collider_radius", "must be positive")


@dataclasses.dataclass(frozen=True)
class CommandConfig:
    """Ranges of the 8 System-0 commands (AMO's public ranges bound every default here)."""

    vx: tuple[float, float] = (-1.0, 1.0)  # forward velocity, m/s (Playground's G1: +-1.0)
    vy: tuple[float, float] = (-0.5, 0.5)  # lateral velocity, m/s (Playground's G1: +-0.5)
    yaw_rate: tuple[float, float] = (-1.0, 1.0)  # rad/s
    base_height: tuple[float, float] = (0.60, 0.78)  # pelvis height, m (AMO: 0.45-0.80)
    torso_roll: tuple[float, float] = (-0.3, 0.3)  # torso roll vs. the pelvis heading frame (AMO +-0.7)
    torso_pitch: tuple[float, float] = (-0.2, 0.5)  # torso pitch (AMO -0.52..1.57)
    torso_yaw: tuple[float, float] = (-0.5, 0.5)  # torso yaw relative to pelvis yaw (AMO +-1.57)
    standing_probability: float = 0.15  # chance a sampled command asks to stand still
    heading_probability: float = 0.3  # chance the yaw rate is driven by a target yaw instead
    heading_gain: float = 0.5  # yaw-rate command per radian of heading error, heading mode
    resample_interval: float = 5.0  # mean seconds between command resamples (memoryless)
    moving_threshold: float = 0.1  # |v| command (m/s) below which gait rewards switch off

    def validate(self, prefix: str = "commands") -> None:
        _check_range(self.vx, f"{prefix}.vx")
        _check_range(self.vy, f"{prefix}.vy")
        _check_range(self.yaw_rate, f"{prefix}.yaw_rate")
        _check_range(self.base_height, f"{prefix}.base_height", 0.3, 1.0)
        _check_range(self.torso_roll, f"{prefix}.torso_roll", -math.pi / 2, math.pi / 2)
        _check_range(self.torso_pitch, f"{prefix}.torso_pitch", -math.pi / 2, math.pi / 2)
        _check_range(self.torso_yaw, f"{prefix}.torso_yaw", -math.pi, math.pi)
        for name in ("standing_probability", "heading_probability"):
            value = getattr(self, name)
            check(0.0 <= value <= 1.0, f"{prefix}.{name}", f"must lie in [0, 1], got {value}")
        check(self.heading_gain > 0, f"{prefix}.heading_gain", "must be positive")
        check(self.resample_interval > 0, f"{prefix}.resample_interval", "must be positive")
        check(self.moving_threshold >= 0, f"{prefix}.moving_threshold", "must be >= 0")


@dataclasses.dataclass(frozen=True)
class RewardConfig:
    """Scales of the named reward terms (0 switches a term off) and their shape parameters.

    The step reward is the plain sum of scale * term; each product is logged as reward/<name>.
    """

    tracking_lin_vel: float = 1.5  # exp(-|v_cmd - v|^2 / sigma), heading frame, xy
    tracking_yaw_rate: float = 0.8  # exp(-(w_cmd - w_z)^2 / sigma)
    base_height: float = 0.5  # exp(-(h_cmd - h)^2 / height_sigma)
    torso_orientation: float = 0.5  # exp(-|rpy_cmd - rpy|^2 / orientation_sigma)
    feet_air_time: float = 2.0  # sum over touchdowns of clip(air - low, max=high - low), moving
    feet_phase: float = 1.0  # exp(-|z_feet - z_clock|^2 / feet_phase_sigma): swing on the clock
    feet_slip: float = -0.25  # sum over feet in contact of |v_xy|^2 (penalty)
    self_collision: float = -1.0  # legs touching each other (pairs in contact, robot.leg_self_collision)
    stand_still: float = -0.5  # sum |q - q_ref| of the legs and waist when told to stand (penalty)
    # Playground's G1 joystick has this term (its joint_deviation_hip, -0.25): without it the
    # gait twists the pelvis on its hip yaw joints and the yaw rate swings about any command.
    hip_deviation: float = -0.25  # sum |q - q_ref| of hip yaw, and roll unless stepping sideways
    # Off: feet_phase already asks for the swing height, and both at once fight over it.
    feet_clearance: float = 0.0  # sum over feet of (z - target)^2 * |v_xy| (penalty)
    upright: float = -2.0  # |projected gravity xy|^2 of the pelvis (penalty)
    torque: float = -1e-5  # sum of squared actuator forces (penalty)
    action_rate: float = -0.01  # sum of squared action changes (penalty)
    joint_limit: float = -2.0  # radians beyond the soft joint limits (penalty)
    # Not multiplied by the control step (a one-off, not a rate): with dt-scaled step rewards of
    # ~0.1 and gamma 0.97, living on is worth ~3, so -5 makes a fall cost about three times that.
    termination: float = -5.0  # once, on a fall
    # Playground's convention: a term's scale is per second, so returns do not depend on the
    # control rate and value targets stay O(1) (unscaled, 50 Hz targets reached ~69).
    scale_by_dt: bool = True  # multiply every step term except termination by the control step
    tracking_sigma: float = 0.25  # (m/s)^2 and (rad/s)^2 width of the velocity kernels
    height_sigma: float = 0.01  # m^2 width of the height kernel
    orientation_sigma: float = 0.1  # rad^2 width of the torso orientation kernel
    air_time_window: tuple[float, float] = (0.2, 0.5)  # s; below low costs, above high pays no more
    clearance_target: float = 0.08  # m, swing-foot height above its standing height
    swing_height: float = 0.08  # m, the gait clock's peak foot height (feet_phase's target)
    feet_phase_sigma: float = 0.01  # m^2 width of the feet_phase kernel
    soft_limit_factor: float = 0.95  # fraction of each joint's range before the penalty starts

    def validate(self, prefix: str = "rewards") -> None:
        for name in ("tracking_sigma", "height_sigma", "orientation_sigma"):
            check(getattr(self, name) > 0, f"{prefix}.{name}", "must be positive")
        _check_range(self.air_time_window, f"{prefix}.air_time_window", 0.0, 5.0)
        check(self.swing_height >= 0, f"{prefix}.swing_height", "must be >= 0")
        check(self.feet_phase_sigma > 0, f"{prefix}.feet_phase_sigma", "must be positive")
        check(self.clearance_target >= 0, f"{prefix}.clearance_target", "must be >= 0")
        check(0 < self.soft_limit_factor <= 1, f"{prefix}.soft_limit_factor",
              f"must lie in (0, 1], got {self.soft_limit_factor}")
        for name in ("upright", "torque", "action_rate", "joint_limit", "termination",
                     "feet_clearance", "feet_slip", "stand_still", "self_collision",
                     "hip_deviation"):
            check(getattr(self, name) <= 0, f"{prefix}.{name}", "a penalty scale must be <= 0")


@dataclasses.dataclass(frozen=True)
class RandomizationConfig:
    """Domain randomisation: model fields per world, plus pushes, noise and latency per step."""

    friction: tuple[float, float] = (0.4, 1.25)  # foot sliding friction, sampled per world
    mass_scale: tuple[float, float] = (0.9, 1.1)  # per-body mass (and inertia) multiplier
    torso_added_mass: tuple[float, float] = (-1.0, 2.0)  # kg added to the torso link
    kp_scale: tuple[float, float] = (0.9, 1.1)  # per-actuator stiffness multiplier
    kd_scale: tuple[float, float] = (0.9, 1.1)  # per-actuator damping multiplier
    push_interval: tuple[float, float] = (5.0, 10.0)  # seconds between pushes
    push_velocity: float = 0.5  # max horizontal velocity kick (m/s); 0 disables pushes
    obs_noise_level: float = 1.0  # multiplies every per-channel noise scale below; 0 disables
    gravity_noise: float = 0.05  # uniform noise on projected gravity
    gyro_noise: float = 0.2  # rad/s, on base angular velocity
    joint_pos_noise: float = 0.01  # rad
    joint_vel_noise: float = 1.5  # rad/s
    action_delay_steps: int = 0  # 0: act now; 1: the physics sees last step's action
    # Wide enough that the policy must recover from poses and motion it did not choose, which
    # is what a push or a hand-off from another controller leaves it in.
    init_joint_noise: float = 0.15  # rad, uniform, on lower-body joints at reset
    init_base_velocity: float = 0.3  # m/s, uniform per horizontal axis, pelvis at reset
    init_base_angular_velocity: float = 0.3  # rad/s, uniform per axis, pelvis at reset
    init_yaw: bool = True  # random initial heading

    def validate(self, prefix: str = "randomization") -> None:
        _check_range(self.friction, f"{prefix}.friction", 0.01, 5.0)
        _check_range(self.mass_scale, f"{prefix}.mass_scale", 0.1, 10.0)
        _check_range(self.torso_added_mass, f"{prefix}.torso_added_mass", -5.0, 20.0)
        _check_range(self.kp_scale, f"{prefix}.kp_scale", 0.1, 10.0)
        _check_range(self.kd_scale, f"{prefix}.kd_scale", 0.0, 10.0)
        _check_range(self.push_interval, f"{prefix}.push_interval", 0.02, math.inf)
        for name in ("push_velocity", "obs_noise_level", "gravity_noise", "gyro_noise",
                     "joint_pos_noise", "joint_vel_noise", "init_joint_noise",
                     "init_base_velocity", "init_base_angular_velocity"):
            check(getattr(self, name) >= 0, f"{prefix}.{name}", "must be >= 0")
        check(self.action_delay_steps in (0, 1), f"{prefix}.action_delay_steps",
              f"must be 0 or 1, got {self.action_delay_steps}")


@dataclasses.dataclass(frozen=True)
class UpperBodyConfig:
    """The arms and hands follow a random sum of sinusoids: a disturbance the legs must absorb."""

    num_sinusoids: int = 3  # sinusoids per joint, fresh each episode
    amplitude: float = 0.3  # arms: total amplitude as a fraction of each joint's half range
    # Hands: total amplitude as a fraction of each finger joint's distance from its default to
    # its farther limit; above 1 the targets clip at the limits, so a hand dwells there, closed
    # or open, as the tasks' hands do (the push expert makes a fist). An actor that never saw
    # its fingers there reads their positions as nonsense and falls.
    hand_amplitude: float = 1.5
    # Swinging fingers pass their far limits only in passing; a task holds a hand closed (or
    # pointing) for seconds, and an actor that reads its finger joints drifts off under a pose
    # held that long. So each hand, with this chance per episode, holds one random shape
    # instead: each finger a uniform fraction of the way from its default to its far limit.
    hand_hold_probability: float = 0.5
    frequency: tuple[float, float] = (0.05, 0.8)  # Hz

    def validate(self, prefix: str = "upper_body") -> None:
        check(self.num_sinusoids >= 1, f"{prefix}.num_sinusoids", "must be >= 1")
        check(0 <= self.amplitude <= 1, f"{prefix}.amplitude", "must lie in [0, 1]")
        check(0 <= self.hand_amplitude <= 2, f"{prefix}.hand_amplitude", "must lie in [0, 2]")
        check(0 <= self.hand_hold_probability <= 1, f"{prefix}.hand_hold_probability",
              f"must lie in [0, 1], got {self.hand_hold_probability}")
        _check_range(self.frequency, f"{prefix}.frequency", 0.0, 25.0)


@dataclasses.dataclass(frozen=True)
class GaitConfig:
    """The gait clock the actor and critic see and feet_phase rewards (see `envs.gait`)."""

    frequency: float = 1.25  # Hz, full cycles (two steps) per second; Playground's G1 uses 1.25-1.5

    def validate(self, prefix: str = "gait") -> None:
        check(0 < self.frequency <= 5.0, f"{prefix}.frequency", "must lie in (0, 5] Hz")


@dataclasses.dataclass(frozen=True)
class CurriculumConfig:
    """Disturbances (arm-motion amplitude, push velocity) and the velocity commands ramp up over
    the run: full strength from the first step buries the balance signal, and a robot that
    cannot yet step learns little from commands it cannot follow. Progress is env steps / the
    run's total, set by the trainer each update; outside training (evaluation, tests) it is 1
    (full strength, full ranges)."""

    disturbance_start: float = 0.2  # fraction of full disturbance strength at progress 0
    # Fraction of the vx, vy and yaw-rate ranges drawn from at progress 0 (legged_gym grows its
    # velocity range as tracking improves; here it grows with progress, like the disturbances).
    command_start: float = 0.5
    ramp_fraction: float = 0.5  # progress at which both reach full strength

    def validate(self, prefix: str = "curriculum") -> None:
        check(0 <= self.disturbance_start <= 1, f"{prefix}.disturbance_start",
              "must lie in [0, 1]")
        check(0 < self.command_start <= 1, f"{prefix}.command_start", "must lie in (0, 1]")
        check(0 < self.ramp_fraction <= 1, f"{prefix}.ramp_fraction", "must lie in (0, 1]")


@dataclasses.dataclass(frozen=True)
class JointActionScales:
    """rad of target offset per unit action, per joint kind (both sides alike). Sized so that,
    around the commanded reference pose, a leg can place its foot 0.2 m ahead or behind and
    0.1 m outward (a 1 m/s, 0.5 m/s lateral stride at 1.25 Hz) with |action| < 1 (pinned by
    tests/envs/test_reachability.py); larger ones make early exploration topple the robot."""

    hip_pitch: float = 0.5  # stride length
    hip_roll: float = 0.35  # lateral steps
    hip_yaw: float = 0.35  # turning steps
    knee: float = 0.5  # swing clearance and height
    ankle_pitch: float = 0.35  # sole flat over the stride
    ankle_roll: float = 0.2  # sole flat sideways
    waist_yaw: float = 0.3  # around the commanded torso yaw
    waist_roll: float = 0.2  # around the commanded torso roll
    waist_pitch: float = 0.2  # around the commanded torso pitch

    def per_joint(self, joint_names) -> tuple[float, ...]:
        """The scales in `joint_names` order (names like "left_hip_pitch_joint")."""
        def kind(name: str) -> str:
            for side in ("left_", "right_"):
                name = name.removeprefix(side)
            return name.removesuffix("_joint")

        return tuple(float(getattr(self, kind(name))) for name in joint_names)

    def validate(self, prefix: str = "joint_action_scales") -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            check(0 < value <= 2.0, f"{prefix}.{field.name}", f"must lie in (0, 2] rad, got {value}")


@dataclasses.dataclass(frozen=True)
class G1LocomotionConfig:
    """System-0's task: 8 commands in, 15 leg and waist targets out, at 50 Hz."""

    robot: G1RobotConfig = G1RobotConfig()
    commands: CommandConfig = CommandConfig()
    rewards: RewardConfig = RewardConfig()
    randomization: RandomizationConfig = RandomizationConfig()
    upper_body: UpperBodyConfig = UpperBodyConfig()
    gait: GaitConfig = GaitConfig()
    curriculum: CurriculumConfig = CurriculumConfig()
    # Five frames (0.1 s) let the actor estimate its own velocity, which it does not observe.
    obs_history: int = 5  # actor frames stacked, oldest first
    action_scale: float = 0.25  # rad of target offset per unit action, if not per_joint_action_scales
    per_joint_action_scales: bool = True  # use joint_action_scales; False: action_scale for all
    joint_action_scales: JointActionScales = JointActionScales()  # rad per unit action, per joint
    # "commanded": actions offset a pose squatted to the commanded height with the waist at the
    # commanded torso angles (`envs.gait.ReferencePose`); "default": offsets of the standing pose.
    reference_pose: str = "commanded"
    action_clip: float = 1.0  # actions are clipped to +-this before scaling (NaN becomes 0)
    fall_height: float = 0.3  # m; a pelvis lower than this ends the episode
    fall_tilt: float = 1.0  # rad; a pelvis tilted further ends the episode
    max_joint_velocity: float = 100.0  # rad/s; faster means the physics diverged: reset in place
    episode_length: int = 1000  # control steps per episode (for brax's EpisodeWrapper)

    def validate(self, prefix: str = "env") -> None:
        self.robot.validate(f"{prefix}.robot")
        self.commands.validate(f"{prefix}.commands")
        self.rewards.validate(f"{prefix}.rewards")
        self.randomization.validate(f"{prefix}.randomization")
        self.upper_body.validate(f"{prefix}.upper_body")
        self.gait.validate(f"{prefix}.gait")
        self.curriculum.validate(f"{prefix}.curriculum")
        self.joint_action_scales.validate(f"{prefix}.joint_action_scales")
        check_choice(self.reference_pose, REFERENCE_POSES, f"{prefix}.reference_pose")
        check(self.obs_history >= 1, f"{prefix}.obs_history", "must be >= 1")
        check(self.action_scale > 0, f"{prefix}.action_scale", "must be positive")
        check(self.action_clip > 0, f"{prefix}.action_clip", "must be positive")
        check(0 < self.fall_height < self.commands.base_height[0], f"{prefix}.fall_height",
              f"must lie in (0, lowest height command {self.commands.base_height[0]})")
        check(0 < self.fall_tilt < math.pi, f"{prefix}.fall_tilt", "must lie in (0, pi)")
        check(self.max_joint_velocity > 0, f"{prefix}.max_joint_velocity", "must be positive")
        check(self.episode_length >= 1, f"{prefix}.episode_length", "must be >= 1")


ENV_CONFIGS: Registry[G1LocomotionConfig] = Registry("env")


@ENV_CONFIGS.register("g1_locomotion")
def _g1_locomotion() -> G1LocomotionConfig:
    # The real G1 acts on a command one control tick after the state it was computed from, so
    # the policy that ships trains with that latency (and with observation noise, on by default).
    return G1LocomotionConfig(randomization=RandomizationConfig(action_delay_steps=1))


@ENV_CONFIGS.register("debug")
def _debug() -> G1LocomotionConfig:
    # Small enough to compile and run on a laptop CPU in tests: two physics substeps, a short
    # history, one sinusoid per upper-body joint, and a brief episode.
    return G1LocomotionConfig(
        robot=G1RobotConfig(n_substeps=2, iterations=2, ls_iterations=4),
        upper_body=UpperBodyConfig(num_sinusoids=1),
        obs_history=2,
        episode_length=50,
    )


def get_env_config(name: str) -> G1LocomotionConfig:
    config = ENV_CONFIGS.get(name)
    config.validate()
    return config
