"""3D scene tokens from the head camera's depth (3D Flow Actor's recipe), System-2 `points3d`.

The frame's z-depth is unprojected through the camera's intrinsics into a point cloud, a fixed
number K of points is picked by density-biased farthest-point sampling, and each picked point
becomes one context token carrying what it is (its colour) and where it is (its coordinates,
directly and through Fourier features), with its 3D position kept beside the token for
attention that is relative in space.

Choices, and why:
- The frame of the points is the torso link's (origin at the torso link, x forward, z up along
  the torso), through the head camera's fixed mount on that link. It is the one frame that
  needs nothing per frame: the mount is a constant of the model, so training on recorded depth
  and the closed loop compute exactly the same points from the same depth image. The robot
  (pelvis heading) frame differs from it by the torso's roll, pitch and yaw against the heading
  (in the proprioception) and the few centimetres of the waist; `unproject_depth` takes any
  camera-to-frame pose, so moving to the heading frame is a change of the pose passed in.
- Sampling: farthest-point sampling spreads the K points over the scene, so a small object far
  away is not drowned by the many pixels of a near surface. A depth camera samples near surfaces
  densely, so plain FPS still starts from their clutter; as in density-biased sampling, the
  FPS distance is multiplied by a local sparsity term (the mean distance to the point's nearest
  neighbours, normalised by its mean over the cloud, to the power `density_weight`), which
  favours points in sparse regions: thin or distant structures and object boundaries. To keep
  the neighbour search and the sampling loop small whatever the resolution, they run over a
  fixed strided subset of the pixels (`num_candidates` at most).
- Features: System-2 is frozen everywhere in this framework (System-1 trains on its tokens and
  the closed loop checks its weights by fingerprint), so a learned point encoder would have to
  train with System-1, which is not how System-2 works here. The encoder is therefore a fixed,
  seeded random projection (as `SceneProjection` is) of per-point features: xyz, RGB in [0, 1],
  the log of the local point spacing, and sin/cos Fourier features of xyz at octave
  frequencies, so that a token's content says where it is and System-1's learned layers can
  read position from it. Each token is scaled to unit RMS, the scale of the word tokens.
- Instruction: `num_words` leading tokens are the instruction's words, each a seeded random
  vector chosen by a hash of the word into `word_buckets` rows, so the table (and so the
  fingerprint of the params) does not depend on which instructions a dataset or task has.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jaxtyping import Array, Bool, Float, Int, UInt8

from psi0_jax.configs.camera import HeadCameraConfig
from psi0_jax.envs.camera import pixel_directions
from psi0_jax.envs.g1.model import head_camera_quat
from psi0_jax.system2.features import ContextBatch, check_images, pad_to_bucket, width_projection
from psi0_jax.system2.text_features import EMPTY_TOKEN, tokenize

# Features per point before Fourier features: xyz, rgb, log spacing.
BASE_FEATURES = 7


class CameraPose(NamedTuple):
    """Where a camera sits in the frame the points are expressed in."""

    rotation: Float[Array, "3 3"]  # columns: the camera's x, y, z axes in that frame
    position: Float[Array, "3"]  # its optical centre in that frame


class PointCloud(NamedTuple):
    """K sampled scene points: what the tokens are made of, and their positions."""

    points: Float[Array, "K 3"]  # frame coordinates, zero where not valid
    rgb: Float[Array, "K 3"]  # colours in [0, 1]
    spacing: Float[Array, " K"]  # mean distance to the nearest candidates, metres
    valid: Bool[Array, " K"]


@dataclasses.dataclass(frozen=True)
class CameraMount:
    """A camera rigidly fixed on a link: its pose in the link's frame and its vertical field of
    view; the points3d source expresses its points in the link's frame."""

    rotation: tuple[tuple[float, float, float], ...]  # 3x3, columns the camera axes
    position: tuple[float, float, float]
    fovy: float  # degrees

    @classmethod
    def head(cls, config: HeadCameraConfig | None = None) -> CameraMount:
        """The G1's head camera on the torso link, as `envs.g1.model` mounts it."""
        config = config or HeadCameraConfig()
        matrix = np.zeros(9)
        mujoco.mju_quat2Mat(matrix, head_camera_quat(config.pitch_down))
        return cls(rotation=tuple(map(tuple, matrix.reshape(3, 3).tolist())),
                   position=tuple(float(v) for v in config.pos), fovy=float(config.fovy))

    @classmethod
    def from_model(cls, mj_model: mujoco.MjModel, camera_name: str) -> CameraMount:
        """A camera of a MuJoCo model, in the frame of the body that carries it."""
        cam = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, camera_name)
        if cam < 0:
            raise KeyError(f"model has no camera named {camera_name!r}")
        matrix = np.zeros(9)
        mujoco.mju_quat2Mat(matrix, mj_model.cam_quat[cam])
        return cls(rotation=tuple(map(tuple, matrix.reshape(3, 3).tolist())),
                   position=tuple(float(v) for v in mj_model.cam_pos[cam]),
                   fovy=float(mj_model.cam_fovy[cam]))

    def pose(self) -> CameraPose:
        return CameraPose(jnp.asarray(self.rotation, jnp.float32),
                          jnp.asarray(self.position, jnp.float32))

    def differs_from(self, other: CameraMount, tolerance: float = 1e-5) -> str | None:
        """What differs from `other` (None: the same mount)."""
        for name in ("rotation", "position", "fovy"):
            a, b = np.asarray(getattr(self, name)), np.asarray(getattr(other, name))
            if not np.allclose(a, b, atol=tolerance):
                return f"{name} {b.tolist()} instead of {a.tolist()}"
        return None


def unproject_depth(depth: Float[Array, "H W"], fovy: Float[Array, ""] | float,
                    pose: CameraPose, max_depth: float
                    ) -> tuple[Float[Array, "P 3"], Bool[Array, " P"]]:
    """A z-depth image -> its points [H*W, 3] in the pose's frame, row-major from the image
    top, and which of them are real: depth 0 is "nothing hit", and depths past `max_depth`
    are dropped (a far wall says little about the workspace). Uses the renderer's own pixel
    rays (`envs.camera.pixel_directions`), so a rendered depth maps back onto the surfaces."""
    height, width = depth.shape
    dirs = pixel_directions(width, height, jnp.asarray(fovy, jnp.float32)).reshape(-1, 3)
    z = depth.reshape(-1).astype(jnp.float32)
    valid = (z > 0) & (z <= max_depth) & jnp.isfinite(z)
    # z-depth is along the viewing axis (-z): scale each ray to reach that plane.
    camera_points = dirs * (jnp.where(valid, z, 0.0) / -dirs[:, 2])[:, None]
    points = camera_points @ pose.rotation.T + pose.position
    return jnp.where(valid[:, None], points, 0.0), valid


def candidate_pixels(height: int, width: int, num_candidates: int) -> np.ndarray:
    """Flat indices of a regular strided subset of the pixels, at most `num_candidates`
    (static: the stride is the smallest that fits)."""
    stride = max(1, math.ceil(math.sqrt(height * width / num_candidates)))
    while (-(-height // stride)) * (-(-width // stride)) > num_candidates:
        stride += 1
    rows, cols = np.meshgrid(np.arange(0, height, stride), np.arange(0, width, stride),
                             indexing="ij")
    return (rows * width + cols).reshape(-1).astype(np.int32)


def local_spacing(points: Float[Array, "P 3"], valid: Bool[Array, " P"], neighbours: int
                  ) -> Float[Array, " P"]:
    """Mean distance from each valid point to its `neighbours` nearest valid others (metres);
    0 for an invalid point, and for a point with fewer valid others, the mean over those."""
    squared = jnp.sum((points[:, None] - points[None]) ** 2, axis=-1)
    usable = valid[None] & valid[:, None] & ~jnp.eye(points.shape[0], dtype=bool)
    squared = jnp.where(usable, squared, jnp.inf)
    k = min(neighbours, points.shape[0] - 1)
    nearest = -jax.lax.top_k(-squared, k)[0]  # [P, k], ascending
    finite = jnp.isfinite(nearest)
    total = jnp.sum(jnp.where(finite, jnp.sqrt(jnp.where(finite, nearest, 0.0)), 0.0), -1)
    count = jnp.sum(finite, -1)
    return jnp.where(valid & (count > 0), total / jnp.maximum(count, 1), 0.0)


def density_biased_fps(points: Float[Array, "P 3"], valid: Bool[Array, " P"],
                       spacing: Float[Array, " P"], num_samples: int, density_weight: float
                       ) -> tuple[Int[Array, " K"], Bool[Array, " K"]]:
    """K indices by farthest-point sampling with each point's distance to the chosen set
    multiplied by (spacing / mean spacing) ** density_weight (0: plain FPS). Invalid points
    are never chosen; with fewer than K valid points the extra picks are marked False (their
    index is that of an arbitrary point). The first pick is the valid point of largest weight,
    so the result depends on the cloud alone."""
    mean_spacing = jnp.sum(spacing * valid) / jnp.maximum(jnp.sum(valid), 1)
    relative = jnp.where(valid, spacing / jnp.maximum(mean_spacing, 1e-9), 1.0)
    weight = jnp.where(valid, jnp.maximum(relative, 1e-6) ** density_weight, 0.0)

    def score(min_dist, chosen):
        return jnp.where(valid & ~chosen, min_dist * weight, -jnp.inf)

    def pick(step, carry):
        indices, picked, chosen, min_dist = carry
        scores = score(min_dist, chosen)
        index = jnp.argmax(scores)
        real = jnp.isfinite(scores[index])
        dist = jnp.sqrt(jnp.sum((points - points[index]) ** 2, axis=-1))
        return (indices.at[step].set(index), picked.at[step].set(real),
                chosen.at[index].set(chosen[index] | real),
                jnp.where(real, jnp.minimum(min_dist, dist), min_dist))

    # One huge start distance for all: the first pick is then the valid point of largest
    # weight (inf would make every score inf and the pick the first valid index).
    start = (jnp.zeros(num_samples, jnp.int32), jnp.zeros(num_samples, bool),
             jnp.zeros(points.shape[0], bool), jnp.full(points.shape[0], 1e30, jnp.float32))
    indices, picked, _, _ = jax.lax.fori_loop(0, num_samples, pick, start)
    return indices, picked


def sample_scene_points(depth: Float[Array, "H W"], image: UInt8[Array, "H W 3"],
                        fovy: float, pose: CameraPose, num_points: int, max_depth: float,
                        num_candidates: int, neighbours: int, density_weight: float
                        ) -> PointCloud:
    """One frame's K scene points: unprojected, thinned to the strided candidates, sampled."""
    height, width = depth.shape
    points, valid = unproject_depth(depth, fovy, pose, max_depth)
    candidates = jnp.asarray(candidate_pixels(height, width, num_candidates))
    points, valid = points[candidates], valid[candidates]
    rgb = image.reshape(-1, 3)[candidates].astype(jnp.float32) / 255.0
    spacing = local_spacing(points, valid, neighbours)
    indices, picked = density_biased_fps(points, valid, spacing, num_points, density_weight)
    keep = picked[:, None]
    return PointCloud(points=jnp.where(keep, points[indices], 0.0),
                      rgb=jnp.where(keep, rgb[indices], 0.0),
                      spacing=jnp.where(picked, spacing[indices], 0.0), valid=picked)


def fourier_features(points: Float[Array, "K 3"], bands: int, scale: float
                     ) -> Float[Array, "K F"]:
    """sin and cos of xyz at frequencies 2^b / scale cycles per metre, b = 0 .. bands-1:
    the coarsest period is `scale` metres, about the workspace's extent."""
    if bands == 0:
        return jnp.zeros((points.shape[0], 0), points.dtype)
    frequencies = 2.0 ** jnp.arange(bands, dtype=jnp.float32) * (2 * jnp.pi / scale)
    angles = (points[:, :, None] * frequencies).reshape(points.shape[0], -1)
    return jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)


def point_features(cloud: PointCloud, bands: int, scale: float) -> Float[Array, "K F"]:
    """The per-point feature vector the projection reads."""
    log_spacing = jnp.log(jnp.maximum(cloud.spacing, 1e-4))[:, None]
    return jnp.concatenate([cloud.points, cloud.rgb, log_spacing,
                            fourier_features(cloud.points, bands, scale)], axis=-1)


def unit_rms(tokens: Float[Array, "... D"]) -> Float[Array, "... D"]:
    return tokens / jnp.sqrt(jnp.mean(tokens ** 2, axis=-1, keepdims=True) + 1e-12)


class Points3DBatch(NamedTuple):
    """`Points3DFeatures.encode_points`: the context and the point tokens' positions."""

    tokens: Float[Array, "B N D"]
    mask: Bool[Array, "B N"]
    positions: Float[Array, "B N 3"]  # frame coordinates of point tokens; 0 on word tokens


class Points3DFeatures:
    """System-2 `points3d`: the instruction's words, then K scene tokens from the head
    camera's depth and colour (module doc). Reads `depth` [B, H, W] (metres, 0 = no hit) as
    well as `images`; the camera is the fixed `mount`, so no pose is passed per frame."""

    name = "points3d"
    pad_id = 0
    needs_images = True
    needs_depth = True
    EMPTY_ID = 1

    def __init__(self, image_hw: tuple[int, int], feature_dim: int, num_points: int,
                 num_words: int = 8, max_depth: float = 3.0, num_candidates: int = 1024,
                 neighbours: int = 8, density_weight: float = 1.0, fourier_bands: int = 4,
                 fourier_scale: float = 2.0, word_buckets: int = 4096, seed: int = 0,
                 mount: CameraMount | None = None):
        if feature_dim <= 0 or num_points <= 0 or num_words < 0 or word_buckets < 2:
            raise ValueError(f"points3d: feature_dim {feature_dim} and num_points {num_points} "
                             f"must be positive, num_words {num_words} >= 0, word_buckets "
                             f"{word_buckets} >= 2")
        self.image_hw = tuple(int(n) for n in image_hw)
        self.feature_dim = int(feature_dim)
        self.num_points = int(num_points)
        self.num_words = int(num_words)
        self.num_tokens = self.num_words + self.num_points
        self.text_buckets = (max(self.num_words, 1),)
        self.max_depth = float(max_depth)
        self.num_candidates = int(num_candidates)
        self.neighbours = int(neighbours)
        self.density_weight = float(density_weight)
        self.fourier_bands = int(fourier_bands)
        self.fourier_scale = float(fourier_scale)
        self.word_buckets = int(word_buckets)
        self.seed = int(seed)
        self.mount = mount or CameraMount.head()
        found = candidate_pixels(*self.image_hw, self.num_candidates).size
        if found < self.num_points:
            raise ValueError(f"config field 'system2.num_candidates': {self.num_candidates} "
                             f"gives {found} strided pixels of the {self.image_hw[0]}x"
                             f"{self.image_hw[1]} image, fewer than num_points="
                             f"{self.num_points}")

    @property
    def point_feature_dim(self) -> int:
        return BASE_FEATURES + 6 * self.fourier_bands

    def word_id(self, word: str) -> int:
        if word == EMPTY_TOKEN:
            return self.EMPTY_ID
        digest = hashlib.blake2b(f"{self.seed}\x00{word}".encode(), digest_size=8).digest()
        return 2 + int.from_bytes(digest, "little") % (self.word_buckets - 2)

    def tokenize(self, instructions: Sequence[str]) -> Int[np.ndarray, "B L"]:
        rows = [[self.word_id(w) for w in (tokenize(text)[: self.num_words] or [EMPTY_TOKEN])]
                if self.num_words else [] for text in instructions]
        return pad_to_bucket(rows, self.text_buckets, self.pad_id)

    def init_params(self) -> dict[str, Any]:
        words = width_projection(self.feature_dim, self.word_buckets, self.seed,
                                 "points3d_words").T
        words = words / np.sqrt(np.mean(words ** 2, axis=-1, keepdims=True))
        words[self.pad_id] = 0.0
        return {"word_vectors": jnp.asarray(words),
                "point_projection": jnp.asarray(width_projection(
                    self.point_feature_dim, self.feature_dim, self.seed, "points3d_points"))}

    def sample(self, depth: Float[Array, "H W"], image: UInt8[Array, "H W 3"]) -> PointCloud:
        """One frame's K scene points in the mount's frame."""
        return sample_scene_points(depth, image, self.mount.fovy, self.mount.pose(),
                                   self.num_points, self.max_depth, self.num_candidates,
                                   self.neighbours, self.density_weight)

    def encode_points(self, params: Any, images: UInt8[Array, "B H W 3"],
                      token_ids: Int[Array, "B L"], scene: Any = None,
                      depth: Float[Array, "B H W"] | None = None) -> Points3DBatch:
        del scene  # what the scene holds is what the camera sees of it
        check_images(images, self.image_hw, self.name)
        if depth is None:
            raise ValueError(f"{self.name}: needs depth [B, {self.image_hw[0]}, "
                             f"{self.image_hw[1]}] (z-depth in metres, 0 = no hit)")
        if tuple(depth.shape) != (images.shape[0], *self.image_hw):
            raise ValueError(f"{self.name}: depth must be [B, {self.image_hw[0]}, "
                             f"{self.image_hw[1]}] like the images {tuple(images.shape)}, "
                             f"got {tuple(depth.shape)}")
        clouds = jax.vmap(self.sample)(depth, images)
        features = jax.vmap(lambda c: point_features(c, self.fourier_bands,
                                                     self.fourier_scale))(clouds)
        point_tokens = unit_rms(features @ params["point_projection"])
        point_tokens = point_tokens * clouds.valid[..., None]
        batch = images.shape[0]
        ids = token_ids[:, : self.num_words]
        word_mask = ids != self.pad_id
        word_tokens = params["word_vectors"][ids] * word_mask[..., None]
        positions = jnp.concatenate([jnp.zeros((batch, self.num_words, 3)), clouds.points], 1)
        return Points3DBatch(jnp.concatenate([word_tokens, point_tokens], axis=1),
                             jnp.concatenate([word_mask, clouds.valid], axis=1), positions)

    def encode(self, params: Any, images: UInt8[Array, "B H W 3"], token_ids: Int[Array, "B L"],
               scene: Any = None, depth: Float[Array, "B H W"] | None = None) -> ContextBatch:
        tokens, mask, _ = self.encode_points(params, images, token_ids, scene, depth)
        return ContextBatch(tokens, mask)
