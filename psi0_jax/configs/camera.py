"""Typed, frozen configs of the G1's head camera: where it is mounted (baked into the model by
`envs.g1.model`) and how `envs.camera` renders its frames. Angles are radians unless a field
says degrees, lengths metres."""

from __future__ import annotations

import dataclasses
from typing import Any

from psi0_jax.configs.base import Registry, check


@dataclasses.dataclass(frozen=True)
class HeadCameraConfig:
    """The head camera's mount on the torso link (menagerie's G1 has no camera of its own)."""

    # In the torso link's frame, at the front of the head mesh, about where the G1's depth camera
    # sits; inside the mesh's hull is harmless, since rendering never sees visual meshes.
    pos: tuple[float, float, float] = (0.08, 0.0, 0.43)
    # Downward tilt from the torso's forward axis: forward-down, so the hands and a table in
    # front of the robot stay in view while it stands upright.
    pitch_down: float = 0.75
    fovy: float = 58.0  # vertical field of view in degrees (MuJoCo's `fovy` convention)

    def validate(self, prefix: str = "head_camera") -> None:
        check(len(self.pos) == 3, f"{prefix}.pos", f"expected (x, y, z), got {self.pos!r}")
        check(-1.57 <= self.pitch_down <= 1.57, f"{prefix}.pitch_down",
              f"must lie in [-pi/2, pi/2], got {self.pitch_down}")
        check(0.0 < self.fovy < 180.0, f"{prefix}.fovy", f"must lie in (0, 180) deg, got {self.fovy}")


def _check_range(value: tuple[float, float], field: str, lo: float, hi: float) -> None:
    check(len(value) == 2, field, f"expected (low, high), got {value!r}")
    check(value[0] <= value[1], field, f"low {value[0]} exceeds high {value[1]}")
    check(lo <= value[0] and value[1] <= hi, field,
          f"{tuple(value)} must lie within [{lo}, {hi}]")


def _check_bounded(value: float, field: str, hi: float, unit: str = "",
                   closed: bool = True) -> None:
    inside = 0.0 <= value <= hi if closed else 0.0 <= value < hi
    bracket = "]" if closed else ")"
    check(inside, field, f"must lie in [0, {hi}{bracket}{unit}, got {value}")


@dataclasses.dataclass(frozen=True)
class VisualRandomizationConfig:
    """Visual domain randomisation of the ray-cast camera, so a policy reading its frames does not
    overfit one exact rendering. Every default leaves rendering exactly as without it.

    Per episode (drawn once at reset, held for the whole episode): geom colours, the light, the
    camera's pose on its mount. Per frame (from a key of each frame): camera shake, depth-sensor
    noise and dropout, RGB sensor noise. Offsets of the camera are in its own frame (x right,
    y up, z backwards), as a mounting error would be.
    """

    # Per geom and channel, the base colour is multiplied by a factor drawn uniformly from this
    # range (shifts hue and saturation a little), then clipped to [0, 1].
    color_scale: tuple[float, float] = (1.0, 1.0)
    # Per geom, one factor for all three channels (lighter or darker paint, same hue).
    brightness: tuple[float, float] = (1.0, 1.0)
    # Per geom and channel, an offset drawn uniformly from [-color_shift, color_shift] (colour
    # units, 1 = full scale) added after the factors.
    color_shift: float = 0.0
    # MuJoCo geom groups whose colours are jittered; () jitters every visible geom. The G1's
    # scenes keep floor, table and objects in group 0 and the robot's colliders in group 3.
    color_groups: tuple[int, ...] = ()
    # The light's direction is tilted by an angle drawn uniformly from [0, light_angle] rad,
    # about a uniformly random axis perpendicular to it.
    light_angle: float = 0.0
    ambient_scale: tuple[float, float] = (1.0, 1.0)  # factor on CameraConfig.ambient
    diffuse_scale: tuple[float, float] = (1.0, 1.0)  # factor on CameraConfig.diffuse
    # Mounting error: the optical centre moves by an offset drawn uniformly from
    # [-camera_pos, camera_pos] m per camera axis, and the camera turns by a rotation vector
    # drawn uniformly from [-camera_rot, camera_rot] rad per axis.
    camera_pos: float = 0.0
    camera_rot: float = 0.0
    # Shake: a further Gaussian offset (std, m) and rotation vector (std per axis, rad) drawn
    # anew for every frame.
    camera_pos_jitter: float = 0.0
    camera_rot_jitter: float = 0.0
    # Depth sensors' error grows with range: each hit pixel's depth is multiplied by
    # (1 + depth_noise * N(0, 1)) (and kept >= 0).
    depth_noise: float = 0.0
    # Fraction of pixels, drawn per frame, that return no depth (read 0, as a miss does).
    depth_dropout: float = 0.0
    # Gaussian noise per pixel and channel, std in colour units (1 = full scale), added before
    # the frame is rounded to 8 bits.
    pixel_noise: float = 0.0

    @property
    def colors(self) -> bool:
        return (self.color_scale != (1.0, 1.0) or self.brightness != (1.0, 1.0)
                or self.color_shift > 0)

    @property
    def lighting(self) -> bool:
        return (self.light_angle > 0 or self.ambient_scale != (1.0, 1.0)
                or self.diffuse_scale != (1.0, 1.0))

    @property
    def pose(self) -> bool:
        """Whether the camera is moved at all, per episode or per frame."""
        return (self.camera_pos > 0 or self.camera_rot > 0 or self.camera_pos_jitter > 0
                or self.camera_rot_jitter > 0)

    @property
    def frame_noise(self) -> bool:
        """Whether anything is drawn per frame (so two frames of one state may differ)."""
        return (self.camera_pos_jitter > 0 or self.camera_rot_jitter > 0 or self.depth_noise > 0
                or self.depth_dropout > 0 or self.pixel_noise > 0)

    @property
    def enabled(self) -> bool:
        return self.colors or self.lighting or self.pose or self.frame_noise

    def validate(self, prefix: str = "camera.randomization") -> None:
        _check_range(self.color_scale, f"{prefix}.color_scale", 0.0, 2.0)
        _check_range(self.brightness, f"{prefix}.brightness", 0.0, 2.0)
        _check_bounded(self.color_shift, f"{prefix}.color_shift", 0.5)
        check(all(0 <= g < 6 for g in self.color_groups), f"{prefix}.color_groups",
              f"geom groups lie in [0, 6), got {self.color_groups}")
        _check_bounded(self.light_angle, f"{prefix}.light_angle", 1.57, " rad")
        _check_range(self.ambient_scale, f"{prefix}.ambient_scale", 0.0, 4.0)
        _check_range(self.diffuse_scale, f"{prefix}.diffuse_scale", 0.0, 4.0)
        # Beyond these a "small" pose error would look at another scene than the mount's.
        _check_bounded(self.camera_pos, f"{prefix}.camera_pos", 0.1, " m")
        _check_bounded(self.camera_rot, f"{prefix}.camera_rot", 0.35, " rad")
        _check_bounded(self.camera_pos_jitter, f"{prefix}.camera_pos_jitter", 0.02, " m")
        _check_bounded(self.camera_rot_jitter, f"{prefix}.camera_rot_jitter", 0.05, " rad")
        _check_bounded(self.depth_noise, f"{prefix}.depth_noise", 0.2)
        _check_bounded(self.depth_dropout, f"{prefix}.depth_dropout", 1.0, closed=False)
        _check_bounded(self.pixel_noise, f"{prefix}.pixel_noise", 0.2)


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """How the ray caster draws one camera's frames."""

    width: int = 320  # pixels; Psi-0's egocentric frames are 320x240
    height: int = 240  # pixels
    # Image rows cast together in one step of `lax.map`: the working set of a step grows with
    # rows x width x geoms x worlds, so fewer rows keep 1,024 worlds inside GPU memory, more rows
    # give the GPU bigger kernels. Must divide `height`.
    rows_per_block: int = 8
    # Geom groups the camera never sees: menagerie puts its visual meshes in group 2, and the
    # ray caster only intersects primitives, so the robot shows its primitive colliders.
    hidden_groups: tuple[int, ...] = (2,)
    # Direction the one directional light shines along, in the world frame (need not be unit):
    # from above and slightly in front, so faces toward the robot are lit.
    light_dir: tuple[float, float, float] = (-0.3, 0.2, -1.0)
    ambient: float = 0.3  # light every lit surface gets regardless of orientation
    diffuse: float = 0.7  # Lambert term's weight (ambient + diffuse = 1 keeps colours in range)
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)  # RGB in [0, 1] where no geom is hit
    # Visual domain randomisation of the frames; the default changes nothing.
    randomization: VisualRandomizationConfig = VisualRandomizationConfig()

    def validate(self, prefix: str = "camera") -> None:
        check(self.width >= 1 and self.height >= 1, f"{prefix}.width/height",
              f"must be positive, got {self.width}x{self.height}")
        check(self.rows_per_block >= 1 and self.height % self.rows_per_block == 0,
              f"{prefix}.rows_per_block",
              f"must be positive and divide height={self.height}, got {self.rows_per_block}")
        check(all(0 <= g < 6 for g in self.hidden_groups), f"{prefix}.hidden_groups",
              f"geom groups lie in [0, 6), got {self.hidden_groups}")
        check(len(self.light_dir) == 3 and any(v != 0 for v in self.light_dir),
              f"{prefix}.light_dir", f"must be a non-zero 3-vector, got {self.light_dir}")
        check(self.ambient >= 0 and self.diffuse >= 0, f"{prefix}.ambient/diffuse",
              "must be non-negative")
        check(len(self.background) == 3 and all(0 <= v <= 1 for v in self.background),
              f"{prefix}.background", f"must be RGB in [0, 1], got {self.background}")
        self.randomization.validate(f"{prefix}.randomization")


VISUAL_RANDOMIZATIONS: Registry[VisualRandomizationConfig] = Registry("visual randomization")


@VISUAL_RANDOMIZATIONS.register("off")
def _off() -> VisualRandomizationConfig:
    return VisualRandomizationConfig()


@VISUAL_RANDOMIZATIONS.register("mild")
def _mild() -> VisualRandomizationConfig:
    """Variation a policy should shrug off: paint, lighting and a mount a centimetre out."""
    return VisualRandomizationConfig(
        color_scale=(0.9, 1.1), brightness=(0.8, 1.2), color_shift=0.03, light_angle=0.35,
        ambient_scale=(0.8, 1.2), diffuse_scale=(0.8, 1.2), camera_pos=0.01, camera_rot=0.02,
        camera_pos_jitter=0.001, camera_rot_jitter=0.002, depth_noise=0.005,
        depth_dropout=0.01, pixel_noise=0.01)


@VISUAL_RANDOMIZATIONS.register("strong")
def _strong() -> VisualRandomizationConfig:
    """Wide variation for robustness training: other colours, harsh or dim light, a loose mount,
    a noisy depth sensor (a few percent of range, 5% dropout)."""
    return VisualRandomizationConfig(
        color_scale=(0.7, 1.3), brightness=(0.6, 1.4), color_shift=0.08, light_angle=0.7,
        ambient_scale=(0.6, 1.5), diffuse_scale=(0.5, 1.4), camera_pos=0.025, camera_rot=0.05,
        camera_pos_jitter=0.003, camera_rot_jitter=0.005, depth_noise=0.02,
        depth_dropout=0.05, pixel_noise=0.03)


def visual_randomization_record(config: VisualRandomizationConfig) -> dict[str, Any]:
    """What a dataset or an evaluation records of its randomisation: the preset it equals
    ("custom" if none) and every field."""
    preset = next((name for name in VISUAL_RANDOMIZATIONS.names()
                   if VISUAL_RANDOMIZATIONS.get(name) == config), "custom")
    return {"preset": preset, "enabled": config.enabled, **dataclasses.asdict(config)}
