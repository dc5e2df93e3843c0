"""Typed, frozen configs for the loco-manipulation tasks, their scripted expert and the demo
recorder.

Every field carries a comment; `validate()` rejects out-of-range values before any model is
built, naming the field. Angles are radians, lengths metres, times seconds. The task's rates:
System-1 acts at `control_hz` (30 Hz, the demos' rate, set by `robot.ctrl_dt`), the physics runs
`robot.n_substeps` steps per control step, and System-0 (the lower-body controller) acts every
physics_hz / system0_hz physics steps, so all three clocks are exact (physics_hz must be a common
multiple of 30 and 50: 150 or 300 Hz).
"""

from __future__ import annotations

import dataclasses
import math

from psi0_jax.configs.base import Registry, check
from psi0_jax.configs.envs import G1RobotConfig
from psi0_jax.layouts import HANDS as SIDES


def hand_parts() -> tuple[str, ...]:
    """The Dex3-1 joint parts ("thumb_0", ..., "index_1"), read off the G1 constants module
    (imported here, not at the top, so configs stay importable without MuJoCo)."""
    from psi0_jax.envs.g1 import constants as g1

    return tuple(name.removeprefix("left_hand_").removesuffix("_joint")
                 for name in g1.LEFT_HAND_JOINTS)


def _check_range(value: tuple[float, float], field: str, lo: float, hi: float) -> None:
    check(len(value) == 2, field, f"expected (low, high), got {value!r}")
    check(value[0] <= value[1], field, f"low {value[0]} exceeds high {value[1]}")
    check(lo <= value[0] and value[1] <= hi, field, f"{value} must lie within [{lo}, {hi}]")


def _rate_is_integer(rate: float) -> bool:
    return abs(rate - round(rate)) < 1e-6 * max(1.0, rate)


@dataclasses.dataclass(frozen=True)
class StanceConfig:
    """The default lower-body controller, used when no trained System-0 is plugged in.

    Holding the default leg pose with the PD gains alone topples the G1 forward within ~2 s
    (the two ankles' stiffness is below m*g*h), so the stance adds an ankle strategy: the ankle
    pitch targets move with the horizontal offset of the centre of mass from the feet.
    """

    com_gain: float = 10.0  # rad of ankle-pitch target per metre of forward COM offset
    com_velocity_gain: float = 1.5  # rad per m/s of forward pelvis velocity (damping)

    def validate(self, prefix: str = "stance") -> None:
        check(self.com_gain >= 0, f"{prefix}.com_gain", "must be >= 0")
        check(self.com_velocity_gain >= 0, f"{prefix}.com_velocity_gain", "must be >= 0")


@dataclasses.dataclass(frozen=True)
class ReachTaskConfig:
    """Reach and touch a target point with the left or right index fingertip while standing."""

    # 30 Hz control (the demo rate) with 10 physics steps each: 300 Hz physics, and System-0
    # every 6 physics steps (50 Hz), close to the 200 Hz physics it is trained at.
    robot: G1RobotConfig = G1RobotConfig(ctrl_dt=1.0 / 30.0, n_substeps=10)
    system0_hz: int = 50  # lower-body controller rate (DESIGN: System-0 runs at 50 Hz)
    system0_obs_history: int = 3  # System-0 actor frames stacked; must match a plugged checkpoint
    system0_action_scale: float = 0.25  # rad per unit System-0 action; must match the checkpoint
    stance: StanceConfig = StanceConfig()  # the default lower-body controller
    hands: tuple[str, ...] = SIDES  # hands an episode may ask for, drawn uniformly
    # Target box in the pelvis heading frame at reset (x forward, outward = +y for the left hand
    # and -y for the right, z above the pelvis). Every point is within the index fingertip's
    # reach of the chosen arm (shoulder ~0.29 m above the pelvis, 0.10 m off the midline).
    target_forward: tuple[float, float] = (0.25, 0.40)  # m ahead of the pelvis
    target_outward: tuple[float, float] = (0.05, 0.30)  # m from the midline toward the hand
    target_height: tuple[float, float] = (0.05, 0.35)  # m above the pelvis
    target_radius: float = 0.02  # m, the drawn marker only (it has no collider)
    success_radius: float = 0.04  # m, fingertip-to-target distance that counts as touching
    success_hold_steps: int = 5  # consecutive control steps of touching that make a success
    init_arm_noise: float = 0.05  # rad, uniform, on the arm joints at reset (demo diversity)
    init_yaw: bool = False  # random initial heading (the target turns with the robot)
    fall_height: float = 0.5  # m; a pelvis lower than this is a fall
    fall_tilt: float = 0.6  # rad; a pelvis tilted further is a fall
    max_joint_velocity: float = 100.0  # rad/s; faster means the physics diverged: reset in place
    reward_distance: float = -1.0  # per metre of fingertip-to-target distance, every step
    reward_success: float = 1.0  # every step the success predicate holds
    episode_length: int = 90  # control steps per episode (3 s), for brax's EpisodeWrapper

    @property
    def control_hz(self) -> float:
        return 1.0 / self.robot.ctrl_dt

    @property
    def physics_hz(self) -> float:
        return self.control_hz * self.robot.n_substeps

    @property
    def physics_steps_per_system0(self) -> int:
        return round(self.physics_hz / self.system0_hz)

    def validate(self, prefix: str = "task") -> None:
        self.robot.validate(f"{prefix}.robot")
        check(_rate_is_integer(self.control_hz), f"{prefix}.robot.ctrl_dt",
              f"1/ctrl_dt must be a whole number of Hz, got {self.control_hz:.4f}")
        check(self.system0_hz > 0, f"{prefix}.system0_hz", "must be positive")
        check(_rate_is_integer(self.physics_hz / self.system0_hz), f"{prefix}.robot.n_substeps",
              f"physics rate {self.physics_hz:.1f} Hz (control_hz * n_substeps) must be a "
              f"multiple of system0_hz={self.system0_hz}, e.g. n_substeps=5 or 10 at 30 Hz")
        check(self.physics_hz >= self.system0_hz, f"{prefix}.system0_hz",
              "cannot exceed the physics rate")
        check(self.system0_obs_history >= 1, f"{prefix}.system0_obs_history", "must be >= 1")
        check(self.system0_action_scale > 0, f"{prefix}.system0_action_scale", "must be positive")
        self.stance.validate(f"{prefix}.stance")
        check(len(self.hands) >= 1, f"{prefix}.hands", "must name at least one hand")
        for hand in self.hands:
            check(hand in SIDES, f"{prefix}.hands", f"{hand!r} is not one of {SIDES}")
        check(len(set(self.hands)) == len(self.hands), f"{prefix}.hands", "repeats a hand")
        _check_range(self.target_forward, f"{prefix}.target_forward", 0.0, 0.8)
        _check_range(self.target_outward, f"{prefix}.target_outward", -0.3, 0.6)
        _check_range(self.target_height, f"{prefix}.target_height", -0.5, 0.8)
        check(self.target_radius > 0, f"{prefix}.target_radius", "must be positive")
        check(0 < self.success_radius <= 0.2, f"{prefix}.success_radius",
              f"must lie in (0, 0.2] m, got {self.success_radius}")
        check(self.success_hold_steps >= 1, f"{prefix}.success_hold_steps", "must be >= 1")
        check(self.success_hold_steps <= self.episode_length, f"{prefix}.success_hold_steps",
              f"must not exceed episode_length={self.episode_length}")
        check(self.init_arm_noise >= 0, f"{prefix}.init_arm_noise", "must be >= 0")
        check(0 < self.fall_height < 0.75, f"{prefix}.fall_height", "must lie in (0, 0.75) m")
        check(0 < self.fall_tilt < math.pi, f"{prefix}.fall_tilt", "must lie in (0, pi)")
        check(self.max_joint_velocity > 0, f"{prefix}.max_joint_velocity", "must be positive")
        check(self.reward_distance <= 0, f"{prefix}.reward_distance", "a penalty must be <= 0")
        check(self.reward_success >= 0, f"{prefix}.reward_success", "must be >= 0")
        check(self.episode_length >= 1, f"{prefix}.episode_length", "must be >= 1")


@dataclasses.dataclass(frozen=True)
class ReachExpertConfig:
    """The scripted whole-body expert: resolved-rate IK for the arm, a pointing hand, standing."""

    ik_gain: float = 0.2  # near the target, the fraction of the gap the reference closes per step
    ik_damping: float = 0.05  # m; damped-least-squares lambda (keeps steps bounded near singularity)
    max_step: float = 0.03  # m of reference fingertip travel per control step (0.9 m/s at 30 Hz)
    # Add each arm joint's bias force / kp to its target, so the PD holds the IK pose against
    # gravity instead of sagging (a 40 N*m/rad shoulder sags ~0.1 rad with the arm outstretched).
    gravity_compensation: bool = True
    # Pointing pose of the chosen hand, per joint: the fraction of the way from 0 to the end of
    # the joint's range farthest from 0 (index extended, middle curled, thumb tucked).
    pointing_curl: tuple[tuple[str, float], ...] = (
        ("thumb_0", 0.0),
        ("thumb_1", 1.0),
        ("thumb_2", 0.6),
        ("middle_0", 0.85),
        ("middle_1", 0.85),
        ("index_0", 0.0),
        ("index_1", 0.0),
    )
    nominal_height: float | None = None  # base-height command, m; None: the default stance's

    def validate(self, prefix: str = "expert") -> None:
        check(0 < self.ik_gain <= 1.0, f"{prefix}.ik_gain", f"must lie in (0, 1], got {self.ik_gain}")
        check(self.ik_damping > 0, f"{prefix}.ik_damping", "must be positive")
        check(0 < self.max_step <= 0.2, f"{prefix}.max_step", "must lie in (0, 0.2] m")
        parts, known = [part for part, _ in self.pointing_curl], hand_parts()
        check(sorted(parts) == sorted(known), f"{prefix}.pointing_curl",
              f"must name each hand joint part {known} once, got {tuple(parts)}")
        for part, fraction in self.pointing_curl:
            check(0.0 <= fraction <= 1.0, f"{prefix}.pointing_curl.{part}",
                  f"must lie in [0, 1], got {fraction}")
        if self.nominal_height is not None:
            check(0.3 <= self.nominal_height <= 1.0, f"{prefix}.nominal_height",
                  "must lie in [0.3, 1.0] m")


@dataclasses.dataclass(frozen=True)
class DemoRecordingConfig:
    """How many expert episodes one jitted rollout records, and how they become episodes."""

    num_episodes: int = 4096  # episodes per rollout (vmapped)
    episode_steps: int = 75  # control steps recorded per episode (2.5 s at 30 Hz)
    trim_after_success: bool = True  # cut each episode `hold_after_success` steps after success
    hold_after_success: int = 10  # control steps kept after the success step (a brief hold)
    only_successful: bool = True  # drop episodes that fail the task predicate

    def validate(self, prefix: str = "recording") -> None:
        check(self.num_episodes >= 1, f"{prefix}.num_episodes", "must be >= 1")
        check(self.episode_steps >= 1, f"{prefix}.episode_steps", "must be >= 1")
        check(self.hold_after_success >= 0, f"{prefix}.hold_after_success", "must be >= 0")


@dataclasses.dataclass(frozen=True)
class ReachDemoConfig:
    """Everything a reach-demo run needs: the task, its expert and the recorder."""

    name: str = "reach"
    task: ReachTaskConfig = ReachTaskConfig()
    expert: ReachExpertConfig = ReachExpertConfig()
    recording: DemoRecordingConfig = DemoRecordingConfig()

    def validate(self) -> None:
        self.task.validate("task")
        self.expert.validate("expert")
        self.recording.validate("recording")
        check(self.task.success_hold_steps <= self.recording.episode_steps,
              "recording.episode_steps",
              f"must be at least task.success_hold_steps={self.task.success_hold_steps}")


TASK_CONFIGS: Registry[ReachDemoConfig] = Registry("task")


@TASK_CONFIGS.register("reach")
def _reach() -> ReachDemoConfig:
    return ReachDemoConfig()


@TASK_CONFIGS.register("debug")
def _debug() -> ReachDemoConfig:
    # CPU-test scale: 150 Hz physics (5 substeps, System-0 every 3; 4 solver iterations keep
    # the standing robot stable at this step, 2 do not), a few short episodes.
    return ReachDemoConfig(
        name="debug",
        task=ReachTaskConfig(
            robot=G1RobotConfig(ctrl_dt=1.0 / 30.0, n_substeps=5, iterations=4, ls_iterations=8),
            episode_length=60,
        ),
        recording=DemoRecordingConfig(num_episodes=8, episode_steps=60),
    )


def get_task_config(name: str) -> ReachDemoConfig:
    config = TASK_CONFIGS.get(name)
    config.validate()
    return config
