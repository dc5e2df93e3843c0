"""Typed, frozen configs for the loco-manipulation tasks (reach, push), their scripted experts
and the demo recorder.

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
from psi0_jax.configs.camera import CameraConfig
from psi0_jax.configs.envs import G1RobotConfig
from psi0_jax.data.layouts import HANDS as SIDES
from psi0_jax.envs.g1 import constants as g1


def hand_parts() -> tuple[str, ...]:
    """The Dex3-1 joint parts ("thumb_0", ..., "index_1"), read off the G1 constants module
    (imported here, not at the top, so configs stay importable without MuJoCo)."""
    return tuple(name.removeprefix("left_hand_").removesuffix("_joint")
                 for name in g1.LEFT_HAND_JOINTS)


def _check_range(value: tuple[float, float], field: str, lo: float, hi: float) -> None:
    check(len(value) == 2, field, f"expected (low, high), got {value!r}")
    check(value[0] <= value[1], field, f"low {value[0]} exceeds high {value[1]}")
    check(lo <= value[0] and value[1] <= hi, field, f"{value} must lie within [{lo}, {hi}]")


def _rate_is_integer(rate: float) -> bool:
    return abs(rate - round(rate)) < 1e-6 * max(1.0, rate)


def check_hand_pose(curl: tuple[tuple[str, float], ...], field: str) -> None:
    """A hand pose as (joint part, curl fraction) pairs: every Dex3-1 part once, in [0, 1]."""
    parts, known = [part for part, _ in curl], hand_parts()
    check(sorted(parts) == sorted(known), field,
          f"must name each hand joint part {known} once, got {tuple(parts)}")
    for part, fraction in curl:
        check(0.0 <= fraction <= 1.0, f"{field}.{part}", f"must lie in [0, 1], got {fraction}")


def check_nominal_height(height: float | None, field: str) -> None:
    if height is not None:
        check(0.3 <= height <= 1.0, field, "must lie in [0.3, 1.0] m")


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
class G1TaskConfig:
    """What every loco-manipulation task on the G1 shares: rates, the lower-body controller and
    its interface, the robot's start and the fall test. Each task's config extends it."""

    # 30 Hz control (the demo rate) with 10 physics steps each: 300 Hz physics, and System-0
    # every 6 physics steps (50 Hz), close to the 200 Hz physics it is trained at.
    robot: G1RobotConfig = G1RobotConfig(ctrl_dt=1.0 / 30.0, n_substeps=10)
    # A plugged System-0 brings its observation history and action mapping in its checkpoint.
    system0_hz: int = 50  # lower-body controller rate (DESIGN: System-0 runs at 50 Hz)
    stance: StanceConfig = StanceConfig()  # the default lower-body controller
    hands: tuple[str, ...] = SIDES  # hands an episode may ask for, drawn uniformly
    init_arm_noise: float = 0.05  # rad, uniform, on the arm joints at reset (demo diversity)
    init_yaw: bool = False  # random initial heading (the task's objects turn with the robot)
    fall_height: float = 0.5  # m; a pelvis lower than this is a fall
    fall_tilt: float = 0.6  # rad; a pelvis tilted further is a fall
    max_joint_velocity: float = 100.0  # rad/s; faster means the physics diverged: reset in place
    episode_length: int = 90  # control steps per episode, for brax's EpisodeWrapper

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
        check(not self.robot.lock_fingers, f"{prefix}.robot.lock_fingers",
              "the tasks drive the fingers, so they need the full model (welded fingers are a "
              "System-0 training option)")
        check(_rate_is_integer(self.control_hz), f"{prefix}.robot.ctrl_dt",
              f"1/ctrl_dt must be a whole number of Hz, got {self.control_hz:.4f}")
        check(self.system0_hz > 0, f"{prefix}.system0_hz", "must be positive")
        check(_rate_is_integer(self.physics_hz / self.system0_hz), f"{prefix}.robot.n_substeps",
              f"physics rate {self.physics_hz:.1f} Hz (control_hz * n_substeps) must be a "
              f"multiple of system0_hz={self.system0_hz}, e.g. n_substeps=5 or 10 at 30 Hz")
        check(self.physics_hz >= self.system0_hz, f"{prefix}.system0_hz",
              "cannot exceed the physics rate")
        self.stance.validate(f"{prefix}.stance")
        check(len(self.hands) >= 1, f"{prefix}.hands", "must name at least one hand")
        for hand in self.hands:
            check(hand in SIDES, f"{prefix}.hands", f"{hand!r} is not one of {SIDES}")
        check(len(set(self.hands)) == len(self.hands), f"{prefix}.hands", "repeats a hand")
        check(self.init_arm_noise >= 0, f"{prefix}.init_arm_noise", "must be >= 0")
        check(0 < self.fall_height < 0.75, f"{prefix}.fall_height", "must lie in (0, 0.75) m")
        check(0 < self.fall_tilt < math.pi, f"{prefix}.fall_tilt", "must lie in (0, pi)")
        check(self.max_joint_velocity > 0, f"{prefix}.max_joint_velocity", "must be positive")
        check(self.episode_length >= 1, f"{prefix}.episode_length", "must be >= 1")


@dataclasses.dataclass(frozen=True)
class ReachTaskConfig(G1TaskConfig):
    """Reach and touch a target point with the left or right index fingertip while standing."""

    # Target box in the pelvis heading frame at reset (x forward, outward = +y for the left hand
    # and -y for the right, z above the pelvis). Every point is within the index fingertip's
    # reach of the chosen arm (shoulder ~0.29 m above the pelvis, 0.10 m off the midline).
    target_forward: tuple[float, float] = (0.25, 0.40)  # m ahead of the pelvis
    target_outward: tuple[float, float] = (0.05, 0.30)  # m from the midline toward the hand
    target_height: tuple[float, float] = (0.05, 0.35)  # m above the pelvis
    target_radius: float = 0.02  # m, the drawn marker only (it has no collider)
    success_radius: float = 0.04  # m, fingertip-to-target distance that counts as touching
    success_hold_steps: int = 5  # consecutive control steps of touching that make a success
    reward_distance: float = -1.0  # per metre of fingertip-to-target distance, every step
    reward_success: float = 1.0  # every step the success predicate holds
    episode_length: int = 90  # control steps per episode (3 s), for brax's EpisodeWrapper

    def validate(self, prefix: str = "task") -> None:
        super().validate(prefix)
        _check_range(self.target_forward, f"{prefix}.target_forward", 0.0, 0.8)
        _check_range(self.target_outward, f"{prefix}.target_outward", -0.3, 0.6)
        _check_range(self.target_height, f"{prefix}.target_height", -0.5, 0.8)
        check(self.target_radius > 0, f"{prefix}.target_radius", "must be positive")
        check(0 < self.success_radius <= 0.2, f"{prefix}.success_radius",
              f"must lie in (0, 0.2] m, got {self.success_radius}")
        check(self.success_hold_steps >= 1, f"{prefix}.success_hold_steps", "must be >= 1")
        check(self.success_hold_steps <= self.episode_length, f"{prefix}.success_hold_steps",
              f"must not exceed episode_length={self.episode_length}")
        check(self.reward_distance <= 0, f"{prefix}.reward_distance", "a penalty must be <= 0")
        check(self.reward_success >= 0, f"{prefix}.reward_success", "must be >= 0")


TARGET_PATHS = ("circle", "oscillate")


@dataclasses.dataclass(frozen=True)
class MovingReachTaskConfig(ReachTaskConfig):
    """Reach and touch a target that moves along a smooth seeded path, so that acting on an
    observation a few control steps old misses it by the distance it travelled meanwhile.

    The path's centre is drawn from the reach box shrunk by `path_radius` along every axis
    the path moves on, so the whole path stays inside the box the static task draws from
    (every point within the fingertip's reach). Success is the static task's predicate,
    checked against where the target is at that step. System-1 is shown the current
    position only, never the velocity: the policy can chase the target but cannot know
    where it is heading, which is what staleness then costs.
    """

    # "circle": a circle in the robot's frontal plane (outward and height axes of the heading
    # frame) at `path_period_s` per turn, turning either way (seeded). "oscillate": a sinusoid
    # of amplitude `path_radius` and period `path_period_s` along a seeded 3-D direction.
    target_path: str = "circle"
    path_radius: float = 0.05  # m, the circle's radius or the oscillation's amplitude
    path_period_s: float = 4.0  # s per turn or per oscillation (peak speed 2*pi*r/T m/s)

    @property
    def path_angular_rate(self) -> float:
        """rad/s of the path's phase."""
        return 2.0 * math.pi / self.path_period_s

    @property
    def path_peak_speed(self) -> float:
        """m/s: the circle's speed, the oscillation's peak."""
        return self.path_radius * self.path_angular_rate

    def validate(self, prefix: str = "task") -> None:
        super().validate(prefix)
        check(self.target_path in TARGET_PATHS, f"{prefix}.target_path",
              f"{self.target_path!r} is not one of {TARGET_PATHS}")
        check(self.path_radius >= 0, f"{prefix}.path_radius", "must be >= 0")
        check(self.path_period_s > 0, f"{prefix}.path_period_s", "must be positive")
        moving = (("target_outward", "target_height") if self.target_path == "circle"
                  else ("target_forward", "target_outward", "target_height"))
        for name in moving:
            low, high = getattr(self, name)
            check(2 * self.path_radius <= high - low, f"{prefix}.path_radius",
                  f"a {self.target_path} of radius {self.path_radius} m leaves the {name} "
                  f"range {(low, high)} (needs 2 * path_radius <= {high - low:.3f} m)")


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
        check_hand_pose(self.pointing_curl, f"{prefix}.pointing_curl")
        check_nominal_height(self.nominal_height, f"{prefix}.nominal_height")


@dataclasses.dataclass(frozen=True)
class DemoRecordingConfig:
    """How many expert episodes one jitted rollout records, and how they become episodes."""

    num_episodes: int = 4096  # episodes per rollout (vmapped)
    episode_steps: int = 75  # control steps recorded per episode (2.5 s at 30 Hz)
    trim_after_success: bool = True  # cut each episode `hold_after_success` steps after success
    hold_after_success: int = 10  # control steps kept after the success step (a brief hold)
    only_successful: bool = True  # drop episodes that fail the task predicate
    # Render the head camera at every recorded frame, inside the rollout, and write it as the
    # LeRobot video column observation.images.head. Off: no camera is compiled or stored.
    camera: bool = False
    # Also render z-depth and write it as observation.images.head_depth (16-bit millimetres,
    # lossless FFV1 video).
    camera_depth: bool = False
    # How the camera draws: 128x96 by default, its visual `randomization` off. The writer
    # streams each rollout's episodes to disk, so host memory holds one rollout's frames
    # (camera_max_worlds episodes), whatever the number of episodes; the frame size scales
    # that and the casting time.
    camera_view: CameraConfig = CameraConfig(width=128, height=96)
    # Worlds per rollout while rendering: the frames a rollout stacks on the device and the
    # caster's working set both grow with the worlds rendered at once.
    camera_max_worlds: int = 256

    def validate(self, prefix: str = "recording") -> None:
        check(self.num_episodes >= 1, f"{prefix}.num_episodes", "must be >= 1")
        check(self.episode_steps >= 1, f"{prefix}.episode_steps", "must be >= 1")
        check(self.hold_after_success >= 0, f"{prefix}.hold_after_success", "must be >= 0")
        check(not self.camera_depth or self.camera, f"{prefix}.camera_depth",
              "renders with the camera: set recording.camera too")
        check(not self.camera_view.randomization.enabled or self.camera,
              f"{prefix}.camera_view.randomization",
              "randomises the camera's frames: set recording.camera too")
        check(self.camera_max_worlds >= 1, f"{prefix}.camera_max_worlds", "must be >= 1")
        self.camera_view.validate(f"{prefix}.camera_view")
        # H.264 in yuv420p halves chroma both ways: the video needs an even frame size.
        check(self.camera_view.width % 2 == 0 and self.camera_view.height % 2 == 0,
              f"{prefix}.camera_view.width/height",
              f"must be even for H.264 video, got {self.camera_view.width}x"
              f"{self.camera_view.height}")


@dataclasses.dataclass(frozen=True)
class ReachDemoConfig:
    """Everything a reach-demo run needs: the task, its expert and the recorder."""

    name: str = "reach"
    task: ReachTaskConfig = ReachTaskConfig()  # or a MovingReachTaskConfig
    expert: ReachExpertConfig = ReachExpertConfig()
    recording: DemoRecordingConfig = DemoRecordingConfig()

    def validate(self) -> None:
        self.task.validate("task")
        self.expert.validate("expert")
        self.recording.validate("recording")
        check(self.task.success_hold_steps <= self.recording.episode_steps,
              "recording.episode_steps",
              f"must be at least task.success_hold_steps={self.task.success_hold_steps}")


PALM_PART = "palm"  # the palm's collider, beside the finger links of `hand_parts()`


@dataclasses.dataclass(frozen=True)
class PushTaskConfig(G1TaskConfig):
    """Walk to a table and push a box along it, with the left or right hand, onto a marked spot.

    Geometry, all in the frame of the table (x away from the robot, y along the table, so that
    +y is the robot's left when it faces the table): the box starts `box_setback` behind the
    table's near edge, `box_along` from its middle; the spot lies `spot_distance` from the box
    along the table, toward the side of the hand the episode names (the right hand pushes
    toward the robot's right, outward, so the arm never crosses the body while pushing). The
    stand-off pose (where the push is done from) faces the table with the midpoint of the
    box's path `standoff_forward` ahead of the pelvis and `standoff_outward` toward the hand.
    """

    # 6 solver iterations, not the reach task's 4: MJX solves the robot, its feet and the box in
    # one Newton system, and with 4 the light box's table contacts stay unconverged and bounce
    # it off the table (MuJoCo's C solver, solving the box as its own island, does not).
    robot: G1RobotConfig = G1RobotConfig(ctrl_dt=1.0 / 30.0, n_substeps=10, iterations=6)
    # The table, relative to the robot's start (pelvis, heading) unless start_at_standoff.
    table_distance: tuple[float, float] = (0.8, 1.4)  # m from the pelvis to the near edge
    table_lateral: tuple[float, float] = (-0.2, 0.2)  # m, table centre left of the heading line
    table_yaw: tuple[float, float] = (-0.3, 0.3)  # rad, the table's facing vs. the start heading
    # Table top at 0.82 m: the box's centre (0.86 m) lies between the pelvis (~0.78 m) and the
    # shoulders (~1.07 m), where the palm reaches ~0.4 m forward.
    table_height: float = 0.82  # m, top surface above the floor (the table is a solid block)
    table_depth: float = 0.6  # m, extent away from the robot
    table_length: float = 1.2  # m, extent along which the box is pushed
    box_half_size: float = 0.04  # m, half the edge of the cube pushed
    box_mass: float = 0.3  # kg
    box_friction: float = 0.4  # sliding friction box-table: 1.2 N to push, no tipping (< 1)
    hand_friction: float = 0.8  # sliding friction hand-box: the palm grips the face it pushes
    # Hand colliders that touch the box: the palm. The fingers (kp 2, ~1 N at the tip) cannot
    # push a box, and each pair adds contact rows to every physics step's solve.
    hand_box_parts: tuple[str, ...] = (PALM_PART,)
    box_setback: tuple[float, float] = (0.10, 0.14)  # m from the table's near edge to the box
    box_along: tuple[float, float] = (-0.25, 0.25)  # m along the table from its middle (+ left)
    box_yaw: tuple[float, float] = (0.0, 0.0)  # rad, the box's turn about the vertical at reset
    spot_distance: tuple[float, float] = (0.10, 0.25)  # m from the box to the spot
    standoff_forward: float = 0.30  # m, path midpoint ahead of the pelvis at the stand-off pose
    standoff_outward: float = 0.17  # m, path midpoint off the midline toward the pushing hand
    # True: the robot starts at the stand-off pose (no walking: what the scripted stance, which
    # cannot walk, needs); table_distance, table_lateral and table_yaw then only place the
    # scene in the world.
    start_at_standoff: bool = False
    success_radius: float = 0.04  # m, box centre to spot in the table plane
    success_hold_steps: int = 5  # consecutive control steps on the spot that make a success
    box_height_tolerance: float = 0.02  # m; box centre this far off its resting height is off the top
    box_drop_height: float = 0.05  # m below its resting height: the box has left the table (a failure)
    reward_distance: float = -1.0  # per metre of box-to-spot distance, every step
    reward_success: float = 1.0  # every step the success predicate holds
    episode_length: int = 300  # control steps per episode (10 s: walk, then push)

    def validate(self, prefix: str = "task") -> None:
        super().validate(prefix)
        check(self.robot.hand_colliders, f"{prefix}.robot.hand_colliders",
              "must be True: the hands push the box through their colliders")
        _check_range(self.table_distance, f"{prefix}.table_distance", 0.3, 5.0)
        _check_range(self.table_lateral, f"{prefix}.table_lateral", -2.0, 2.0)
        _check_range(self.table_yaw, f"{prefix}.table_yaw", -math.pi, math.pi)
        check(0.5 <= self.table_height <= 1.0, f"{prefix}.table_height",
              f"must lie in [0.5, 1.0] m (within the arms' reach), got {self.table_height}")
        check(self.table_depth > 0, f"{prefix}.table_depth", "must be positive")
        check(self.table_length > 0, f"{prefix}.table_length", "must be positive")
        check(0.01 <= self.box_half_size <= 0.1, f"{prefix}.box_half_size",
              f"must lie in [0.01, 0.1] m, got {self.box_half_size}")
        check(self.box_mass > 0, f"{prefix}.box_mass", "must be positive")
        check(self.box_friction > 0, f"{prefix}.box_friction", "must be positive")
        check(self.hand_friction > 0, f"{prefix}.hand_friction", "must be positive")
        parts = (PALM_PART,) + hand_parts()
        check(len(self.hand_box_parts) >= 1, f"{prefix}.hand_box_parts",
              "must name at least one collider")
        for part in self.hand_box_parts:
            check(part in parts, f"{prefix}.hand_box_parts", f"{part!r} is not one of {parts}")
        _check_range(self.box_setback, f"{prefix}.box_setback", self.box_half_size,
                     self.table_depth - self.box_half_size)
        _check_range(self.box_yaw, f"{prefix}.box_yaw", -math.pi / 4, math.pi / 4)
        _check_range(self.spot_distance, f"{prefix}.spot_distance", 0.0, self.table_length)
        # Box and spot both stay on the table top, whichever way the push goes.
        reach = max(abs(self.box_along[0]), abs(self.box_along[1])) + self.spot_distance[1]
        _check_range(self.box_along, f"{prefix}.box_along", -self.table_length / 2,
                     self.table_length / 2)
        check(reach + self.box_half_size <= self.table_length / 2, f"{prefix}.box_along",
              f"box ({self.box_along}) plus spot_distance {self.spot_distance[1]} and the box "
              f"half size must stay within half the table_length ({self.table_length / 2})")
        check(0.15 <= self.standoff_forward <= 0.5, f"{prefix}.standoff_forward",
              f"must lie in [0.15, 0.5] m (the palm's reach), got {self.standoff_forward}")
        check(-0.1 <= self.standoff_outward <= 0.4, f"{prefix}.standoff_outward",
              f"must lie in [-0.1, 0.4] m, got {self.standoff_outward}")
        # At the stand-off pose the near edge must clear the robot's toes (~0.12 m ahead).
        check(self.standoff_forward - self.box_setback[1] >= 0.12, f"{prefix}.box_setback",
              f"standoff_forward - box_setback high = "
              f"{self.standoff_forward - self.box_setback[1]:.3f} m leaves the table edge inside "
              "the robot's feet (needs >= 0.12 m)")
        check(0 < self.success_radius <= 0.2, f"{prefix}.success_radius",
              f"must lie in (0, 0.2] m, got {self.success_radius}")
        check(self.success_hold_steps >= 1, f"{prefix}.success_hold_steps", "must be >= 1")
        check(self.success_hold_steps <= self.episode_length, f"{prefix}.success_hold_steps",
              f"must not exceed episode_length={self.episode_length}")
        check(0 < self.box_height_tolerance < self.box_half_size, f"{prefix}.box_height_tolerance",
              f"must lie in (0, box_half_size={self.box_half_size})")
        check(self.box_drop_height > self.box_height_tolerance, f"{prefix}.box_drop_height",
              f"must exceed box_height_tolerance={self.box_height_tolerance}")
        check(self.reward_distance <= 0, f"{prefix}.reward_distance", "a penalty must be <= 0")
        check(self.reward_success >= 0, f"{prefix}.reward_success", "must be >= 0")


@dataclasses.dataclass(frozen=True)
class PushExpertConfig:
    """The scripted push expert: walk to the stand-off pose, then push with resolved-rate IK.

    The push geometry is measured from the box centre along the push direction (box to spot):
    the pushing hand's palm centre goes first to a corner point (behind the box and on the
    robot's side of it), then behind the box, then along the push direction; `hand_box_parts`
    of the task decide which colliders touch.
    """

    # Walk phase: a proportional controller on the stand-off pose, in the heading frame.
    walk_position_gain: float = 1.0  # m/s of velocity command per metre of position error
    walk_yaw_gain: float = 1.0  # rad/s of yaw-rate command per radian of heading error
    max_forward_speed: float = 0.4  # m/s (AMO's range is +-0.5)
    max_lateral_speed: float = 0.25  # m/s (AMO's range is +-0.4)
    max_yaw_rate: float = 0.6  # rad/s
    standoff_tolerance: float = 0.05  # m; closer to the stand-off pose stops the walk
    standoff_yaw_tolerance: float = 0.1  # rad; likewise for the heading
    # A palm reference this close to the box means the arm is working: keep pushing even if
    # the base drifts past the tolerances (System-0 sways while the arm pushes).
    engage_radius: float = 0.25  # m
    # Push phase: the arm IK (the same damped least squares as the reach expert).
    ik_gain: float = 0.2  # near a waypoint, the fraction of the gap the reference closes per step
    ik_damping: float = 0.05  # m; damped-least-squares lambda
    approach_step: float = 0.02  # m of reference palm travel per control step on the way in
    push_step: float = 0.006  # m per control step while pushing (0.18 m/s: the box stays put)
    gravity_compensation: bool = True  # add each arm joint's bias force / kp to its target
    approach_clearance: float = 0.03  # m between the palm collider and the box before the push
    corner_clearance: float = 0.03  # m further toward the robot at the corner point
    push_lead: float = 0.03  # m the palm reference runs ahead of contact (sets the push force)
    stop_tolerance: float = 0.008  # m short of the spot at which the push stops
    # The palm capsule's axis is turned across the push (secondary to the palm's position, in
    # the IK's null space), so it meets the face along its length and the push does not turn
    # the box; damping of that task in rad.
    palm_axis_damping: float = 0.1
    line_tolerance: float = 0.03  # m, lateral and vertical slack of "behind the box, in line"
    start_tolerance: float = 0.005  # m, lateral slack behind the box before the push starts
    # While pushing, the palm moves across the push onto the spot's line, by at most this far
    # from the box centre (below line_tolerance, so the push stays in line): lying flat along
    # the face its friction drags a box that drifted sideways back into line.
    max_line_correction: float = 0.02  # m
    # The pushing hand's pose: a loose fist (fraction of the way from 0 to the end of each
    # joint's range farthest from 0), so the palm, not the soft fingers, meets the box.
    fist_curl: tuple[tuple[str, float], ...] = (
        ("thumb_0", 0.0),
        ("thumb_1", 0.6),
        ("thumb_2", 0.6),
        ("middle_0", 0.8),
        ("middle_1", 0.8),
        ("index_0", 0.8),
        ("index_1", 0.8),
    )
    nominal_height: float | None = None  # base-height command, m; None: the default stance's

    def validate(self, prefix: str = "expert") -> None:
        for name in ("walk_position_gain", "walk_yaw_gain", "max_forward_speed",
                     "max_lateral_speed", "max_yaw_rate", "standoff_tolerance",
                     "standoff_yaw_tolerance", "engage_radius", "ik_damping",
                     "approach_clearance", "push_lead", "stop_tolerance", "line_tolerance",
                     "start_tolerance", "palm_axis_damping", "max_line_correction"):
            check(getattr(self, name) > 0, f"{prefix}.{name}", "must be positive")
        check(self.corner_clearance >= 0, f"{prefix}.corner_clearance", "must be >= 0")
        check(self.max_forward_speed <= 0.5, f"{prefix}.max_forward_speed",
              "must not exceed System-0's 0.5 m/s")
        check(self.max_lateral_speed <= 0.4, f"{prefix}.max_lateral_speed",
              "must not exceed System-0's 0.4 m/s")
        check(0 < self.ik_gain <= 1.0, f"{prefix}.ik_gain", f"must lie in (0, 1], got {self.ik_gain}")
        check(0 < self.approach_step <= 0.2, f"{prefix}.approach_step", "must lie in (0, 0.2] m")
        check(0 < self.push_step <= self.approach_step, f"{prefix}.push_step",
              f"must lie in (0, approach_step={self.approach_step}] m")
        check(self.max_line_correction < self.line_tolerance, f"{prefix}.max_line_correction",
              f"must be below line_tolerance={self.line_tolerance}")
        check(self.start_tolerance <= self.line_tolerance, f"{prefix}.start_tolerance",
              f"must not exceed line_tolerance={self.line_tolerance}")
        check(self.stop_tolerance < self.push_lead, f"{prefix}.stop_tolerance",
              f"must be below push_lead={self.push_lead}")
        check_hand_pose(self.fist_curl, f"{prefix}.fist_curl")
        check_nominal_height(self.nominal_height, f"{prefix}.nominal_height")


@dataclasses.dataclass(frozen=True)
class PushDemoConfig:
    """Everything a push-demo run needs: the task, its expert and the recorder."""

    name: str = "push"
    task: PushTaskConfig = PushTaskConfig()
    expert: PushExpertConfig = PushExpertConfig()
    recording: DemoRecordingConfig = DemoRecordingConfig(episode_steps=300)

    def validate(self) -> None:
        self.task.validate("task")
        self.expert.validate("expert")
        self.recording.validate("recording")
        check(self.task.success_hold_steps <= self.recording.episode_steps,
              "recording.episode_steps",
              f"must be at least task.success_hold_steps={self.task.success_hold_steps}")


DemoConfig = ReachDemoConfig | PushDemoConfig

TASK_CONFIGS: Registry[DemoConfig] = Registry("task")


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


@TASK_CONFIGS.register("reach_moving")
def _reach_moving() -> ReachDemoConfig:
    # A 5 cm circle at 4 s per turn: 7.9 cm/s, so a 160 ms stale observation is 1.3 cm and a
    # 300 ms one 2.4 cm behind, against the 4 cm success radius.
    return ReachDemoConfig(name="reach_moving", task=MovingReachTaskConfig())


@TASK_CONFIGS.register("reach_moving_debug")
def _reach_moving_debug() -> ReachDemoConfig:
    # The debug reach task's CPU-test physics and sizes with the moving target.
    debug = _debug()
    fields = {f.name: getattr(debug.task, f.name) for f in dataclasses.fields(debug.task)}
    return dataclasses.replace(debug, name="reach_moving_debug",
                               task=MovingReachTaskConfig(**fields))


@TASK_CONFIGS.register("push")
def _push() -> PushDemoConfig:
    return PushDemoConfig()


@TASK_CONFIGS.register("push_debug")
def _push_debug() -> PushDemoConfig:
    # CPU-test scale: 150 Hz physics (5 substeps, System-0 every 3) with the push config's 6
    # solver iterations; the robot starts at the stand-off pose facing the table (the scripted
    # stance cannot walk); a few short episodes.
    return PushDemoConfig(
        name="push_debug",
        task=PushTaskConfig(
            robot=G1RobotConfig(ctrl_dt=1.0 / 30.0, n_substeps=5, iterations=6, ls_iterations=8),
            table_yaw=(0.0, 0.0),
            start_at_standoff=True,
            episode_length=150,
        ),
        recording=DemoRecordingConfig(num_episodes=4, episode_steps=150),
    )


def get_task_config(name: str) -> DemoConfig:
    config = TASK_CONFIGS.get(name)
    config.validate()
    return config
