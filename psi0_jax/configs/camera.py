"""Typed, frozen configs of the G1's head camera: where it is mounted (baked into the model by
`envs.g1.model`) and how `envs.camera` renders its frames. Angles are radians unless a field
says degrees, lengths metres."""

from __future__ import annotations

import dataclasses

from psi0_jax.configs.base import check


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
