"""A pinhole camera in pure JAX: RGB, depth and segmentation by casting one ray per pixel
against a model's primitive geoms, jittable and vmappable over worlds inside an MJX rollout.

How it works, and why:
- `scene_from_model` reads the geoms once, on the host, into one `GeomSet` per primitive type
  (plane, sphere, capsule, ellipsoid, cylinder, box), so each type's intersection runs as one
  dense array expression over (geoms x pixels) with no per-geom branching; the dict of sets is
  the pytree's static structure. Hidden groups (menagerie's visual meshes sit in group 2) and
  fully transparent geoms are left out, as `mjx.ray` leaves them out.
- Per frame the camera, not the rays, is moved into every geom's frame: one origin and one
  rotation per geom, after which a pixel's ray in a geom's frame is that rotation times its
  fixed camera-frame direction. The camera-frame directions depend only on the intrinsics.
- Pixels go through `lax.map` in blocks of rows, so the working set is one block's
  (geoms x pixels) arrays, whatever the resolution; under `vmap` over worlds a block holds all
  worlds at once, and `CameraConfig.rows_per_block` trades memory against kernel size.
- Shading: the hit geom's colour (its material's where it has one) times ambient plus Lambert
  diffuse from one directional light, with normals turned toward the camera so a camera inside
  a geom still sees lit surfaces.
- Depth is z-depth along the camera's viewing axis (what a depth sensor and MuJoCo's renderer
  report), not the distance along the ray; pixels that hit nothing read depth 0 (a depth
  sensor's "no return") and segmentation -1.
- Intersections follow MuJoCo's `mj_rayGeom` conventions (the same as `mjx.ray`): a ray starting
  inside a closed geom hits its far side, a plane is seen from its front only, and a plane with a
  positive size is the finite rectangle it is drawn as.
- Visual domain randomisation (`CameraConfig.randomization`) keeps a policy from fitting one
  exact rendering. What varies per episode (geom colours, the light, the camera's mounting
  error) is drawn once as `VisualParams` and carried by the rollout, so every frame of an
  episode shares it; what varies per frame (shake, depth noise and dropout, pixel noise) comes
  from a key folded per frame. Each part is switched on while tracing, so with randomisation
  off the program, and every frame, is the plain renderer's.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from jaxtyping import Array, Float, Int, Key, UInt8

from psi0_jax.configs.camera import CameraConfig, VisualRandomizationConfig

# The primitive types the caster draws, by the names the scene's sets carry.
PRIMITIVES: dict[str, int] = {
    "plane": int(mujoco.mjtGeom.mjGEOM_PLANE),
    "sphere": int(mujoco.mjtGeom.mjGEOM_SPHERE),
    "capsule": int(mujoco.mjtGeom.mjGEOM_CAPSULE),
    "ellipsoid": int(mujoco.mjtGeom.mjGEOM_ELLIPSOID),
    "cylinder": int(mujoco.mjtGeom.mjGEOM_CYLINDER),
    "box": int(mujoco.mjtGeom.mjGEOM_BOX),
}
_MINVAL = mujoco.mjMINVAL  # MuJoCo's guard against division by zero, kept for agreement
# Folded into an episode's key for its visual randomisation, so a rollout's resets and policy
# noise stay those of an unrandomised one.
VISUAL_KEY_SALT = 0x715A


@struct.dataclass
class GeomSet:
    """The visible geoms of one primitive type."""

    geom_id: Int[Array, " n_geoms"]  # ids in the MuJoCo model (what segmentation reports)
    size: Float[Array, "n_geoms 3"]  # MuJoCo's geom_size
    rgb: Float[Array, "n_geoms 3"]  # base colour in [0, 1]
    group: Int[Array, " n_geoms"]  # MuJoCo geom group (colour randomisation may pick groups)


@struct.dataclass
class Scene:
    """Everything the caster needs from the model, plus the light (arrays, so a vmapped scene
    can randomise colours and light per world)."""

    sets: dict[str, GeomSet]  # keyed by PRIMITIVES name; only types present in the model
    light_dir: Float[Array, "3"]  # unit direction the light shines along, world frame
    ambient: Float[Array, ""]
    diffuse: Float[Array, ""]
    background: Float[Array, "3"]  # RGB in [0, 1] where no geom is hit
    rows_per_block: int = struct.field(pytree_node=False)


@struct.dataclass
class Camera:
    """A pinhole camera's pose and intrinsics, MuJoCo's convention: it looks along its -z
    axis, +x is image right and +y image up."""

    pos: Float[Array, "3"]  # optical centre, world frame
    mat: Float[Array, "3 3"]  # columns are the camera's x, y, z axes in the world frame
    fovy: Float[Array, ""]  # vertical field of view, degrees
    width: int = struct.field(pytree_node=False)
    height: int = struct.field(pytree_node=False)


def scene_from_model(mj_model: mujoco.MjModel, config: CameraConfig) -> Scene:
    """Group the model's visible primitive geoms by type (host side, once per model).

    Raises ValueError for a visible geom the caster cannot draw (a mesh, height field or SDF
    outside `config.hidden_groups`), rather than leave a hole in every frame.
    """
    config.validate()
    matid = mj_model.geom_matid
    # A model without materials has an empty table to gather from.
    mat_rgba = mj_model.mat_rgba if mj_model.nmat else np.zeros((1, 4), mj_model.geom_rgba.dtype)
    rgba = np.where((matid >= 0)[:, None], mat_rgba[np.maximum(matid, 0)], mj_model.geom_rgba)
    visible = ~np.isin(mj_model.geom_group, config.hidden_groups) & (rgba[:, 3] != 0)
    drawable = np.isin(mj_model.geom_type, list(PRIMITIVES.values()))
    undrawable = np.flatnonzero(visible & ~drawable)
    if undrawable.size:
        names = [mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_GEOM, int(g)) or f"#{g}"
                 for g in undrawable[:5]]
        raise ValueError(
            f"camera: geoms {names} (of {undrawable.size}) are visible but not primitives the ray "
            f"caster can draw (types {sorted(PRIMITIVES)}); put them in a hidden group "
            f"(camera.hidden_groups={config.hidden_groups}) or make them transparent")
    sets = {}
    for name, geom_type in PRIMITIVES.items():
        ids = np.flatnonzero(visible & (mj_model.geom_type == geom_type))
        if ids.size:
            sets[name] = GeomSet(geom_id=jnp.asarray(ids, dtype=jnp.int32),
                                 size=jnp.asarray(mj_model.geom_size[ids], dtype=jnp.float32),
                                 rgb=jnp.asarray(rgba[ids, :3], dtype=jnp.float32),
                                 group=jnp.asarray(mj_model.geom_group[ids], dtype=jnp.int32))
    light = np.asarray(config.light_dir, dtype=np.float64)
    return Scene(sets=sets, light_dir=jnp.asarray(light / np.linalg.norm(light), jnp.float32),
                 ambient=jnp.float32(config.ambient), diffuse=jnp.float32(config.diffuse),
                 background=jnp.asarray(config.background, jnp.float32),
                 rows_per_block=config.rows_per_block)


def camera_id(mj_model: mujoco.MjModel, name: str) -> int:
    idx = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, name)
    if idx < 0:
        names = [mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, i)
                 for i in range(mj_model.ncam)]
        raise KeyError(f"model has no camera named {name!r}; it has {names}")
    return idx


def model_camera(mj_model: mujoco.MjModel, data: Any, name: str,
                 config: CameraConfig) -> Camera:
    """One of the model's cameras where `data` (MJX or MuJoCo, after kinematics) puts it."""
    cam = camera_id(mj_model, name)
    return Camera(pos=jnp.asarray(data.cam_xpos[cam], jnp.float32),
                  mat=jnp.asarray(data.cam_xmat[cam], jnp.float32).reshape(3, 3),
                  fovy=jnp.float32(mj_model.cam_fovy[cam]),
                  width=config.width, height=config.height)


class CameraRenderer:
    """One of the model's cameras, ready to draw: the scene is read and the camera resolved once,
    at construction; calls are pure and jittable, and vmap over a batch of `mjx.Data` (with one
    `VisualParams` and frame key per world when randomised).

    Without randomisation (`config.randomization` at its defaults) `render(data)` is the plain
    frame. With it, `draw(key)` gives an episode's `VisualParams`, drawn once at reset and
    carried through the episode, and `render(data, visual, frame_key)` draws that episode's
    version of the frame, with the per-frame noise from `frame_key`.
    """

    def __init__(self, mj_model: mujoco.MjModel, config: CameraConfig, name: str):
        self.mj_model, self.config, self.name = mj_model, config, name
        self.scene = scene_from_model(mj_model, config)
        camera_id(mj_model, name)  # fail here, not inside a trace, on an unknown name

    @property
    def randomization(self) -> VisualRandomizationConfig:
        return self.config.randomization

    @property
    def randomized(self) -> bool:
        return self.randomization.enabled

    def draw(self, key: Key[Array, ""]) -> VisualParams:
        return draw_visual_params(key, self.randomization, self.scene)

    def camera(self, data: Any) -> Camera:
        return model_camera(self.mj_model, data, self.name, self.config)

    def __call__(self, data: Any, visual: VisualParams | None = None,
                 frame_key: Key[Array, ""] | None = None) -> tuple[Array, Array, Array]:
        if not self.randomized:
            return render(self.scene, data, self.camera(data))
        if visual is None:
            raise ValueError("camera.randomization is on: pass the episode's VisualParams "
                             "(`draw(key)` at reset)")
        if self.randomization.frame_noise and frame_key is None:
            raise ValueError("camera.randomization draws noise per frame: pass a frame key")
        return render_randomized(self.scene, data, self.camera(data), self.randomization,
                                 visual, frame_key)


def make_camera_renderer(mj_model: mujoco.MjModel, config: CameraConfig, name: str
                         ) -> CameraRenderer:
    """`render(data) -> (rgb, depth, seg)` for one of the model's cameras (`CameraRenderer`;
    with `config.randomization` on it also takes the episode's `VisualParams` and a frame key)."""
    return CameraRenderer(mj_model, config, name)


def pixel_directions(width: int, height: int, fovy: Float[Array, ""]) -> Float[Array, "h w 3"]:
    """Unit ray directions through pixel centres in the camera frame; row 0 is the image top.
    Square pixels, so the horizontal field of view follows from the aspect ratio, as in MuJoCo."""
    half = jnp.tan(jnp.deg2rad(fovy) / 2)
    x = (jnp.arange(width) + 0.5 - width / 2) / (height / 2) * half
    y = -(jnp.arange(height) + 0.5 - height / 2) / (height / 2) * half
    xx, yy = jnp.meshgrid(x, y)
    dirs = jnp.stack([xx, yy, -jnp.ones_like(xx)], axis=-1)
    return dirs / jnp.linalg.norm(dirs, axis=-1, keepdims=True)


# ----------------------------------------------------------------------------------------------
# Intersections in a geom's frame. Arguments broadcast: size [..., 3], pnt [..., 3] (the ray
# origin), vec [..., 3] (its direction, unit or not); each returns the ray parameter of the
# nearest hit in front of the origin, inf for a miss.
# ----------------------------------------------------------------------------------------------


def _safe_div(num: Array, den: Array) -> Array:
    return num / (den + _MINVAL * (den == 0))


def _first_root(a: Array, b: Array, c: Array) -> Array:
    """Smallest non-negative root of a x^2 + 2 b x + c = 0, else inf."""
    det = b * b - a * c
    root = jnp.sqrt(jnp.maximum(det, 0.0))
    x0, x1 = _safe_div(-b - root, a), _safe_div(-b + root, a)
    miss = det < _MINVAL
    x0 = jnp.where(miss | (x0 < 0), jnp.inf, x0)
    x1 = jnp.where(miss | (x1 < 0), jnp.inf, x1)
    return jnp.where(jnp.isinf(x0), x1, x0)


def _dot(a: Array, b: Array) -> Array:
    return jnp.sum(a * b, axis=-1)


def _ray_plane(size: Array, pnt: Array, vec: Array) -> Array:
    x = -_safe_div(pnt[..., 2], vec[..., 2])
    valid = (vec[..., 2] <= -_MINVAL) & (x >= 0)
    hit = pnt[..., :2] + x[..., None] * vec[..., :2]
    valid &= jnp.all((size[..., :2] <= 0) | (jnp.abs(hit) <= size[..., :2]), axis=-1)
    return jnp.where(valid, x, jnp.inf)


def _ray_sphere(size: Array, pnt: Array, vec: Array) -> Array:
    return _first_root(_dot(vec, vec), _dot(vec, pnt), _dot(pnt, pnt) - size[..., 0] ** 2)


def _ray_ellipsoid(size: Array, pnt: Array, vec: Array) -> Array:
    inv_sq = _safe_div(1.0, size * size)
    return _first_root(_dot(inv_sq * vec, vec), _dot(inv_sq * vec, pnt),
                       _dot(inv_sq * pnt, pnt) - 1.0)


def _ray_side(size: Array, pnt: Array, vec: Array) -> Array:
    """The round side of a cylinder of radius size[0] between z = +-size[1]."""
    x = _first_root(_dot(vec[..., :2], vec[..., :2]), _dot(vec[..., :2], pnt[..., :2]),
                    _dot(pnt[..., :2], pnt[..., :2]) - size[..., 0] ** 2)
    return jnp.where(jnp.abs(pnt[..., 2] + x * vec[..., 2]) <= size[..., 1], x, jnp.inf)


def _ray_capsule(size: Array, pnt: Array, vec: Array) -> Array:
    x = _ray_side(size, pnt, vec)
    radius, half = size[..., 0], size[..., 1]
    for sign in (1.0, -1.0):
        # Each cap is the outer half of a sphere centred at z = +-half; both roots are checked
        # because the near one may sit on the hidden inner half.
        dif = pnt - jnp.stack([jnp.zeros_like(half), jnp.zeros_like(half), sign * half], -1)
        a, b, c = _dot(vec, vec), _dot(vec, dif), _dot(dif, dif) - radius ** 2
        det = b * b - a * c
        root = jnp.sqrt(jnp.maximum(det, 0.0))
        for cand in (_safe_div(-b - root, a), _safe_div(-b + root, a)):
            cand = jnp.where((det < _MINVAL) | (cand < 0), jnp.inf, cand)
            on_cap = sign * (pnt[..., 2] + cand * vec[..., 2]) >= half
            x = jnp.where(on_cap & (cand < x), cand, x)
    return x


def _ray_cylinder(size: Array, pnt: Array, vec: Array) -> Array:
    x = _ray_side(size, pnt, vec)
    radius, half = size[..., 0], size[..., 1]
    for sign in (1.0, -1.0):
        cand = _safe_div(sign * half - pnt[..., 2], vec[..., 2])
        hit = pnt[..., :2] + cand[..., None] * vec[..., :2]
        valid = (cand >= 0) & (_dot(hit, hit) <= radius ** 2)
        x = jnp.where(valid & (cand < x), cand, x)
    return x


def _ray_box(size: Array, pnt: Array, vec: Array) -> Array:
    x = jnp.full(jnp.broadcast_shapes(size.shape, pnt.shape, vec.shape)[:-1], jnp.inf)
    for axis in range(3):
        others = [i for i in range(3) if i != axis]
        for sign in (1.0, -1.0):
            cand = _safe_div(sign * size[..., axis] - pnt[..., axis], vec[..., axis])
            valid = cand >= 0
            for i in others:
                valid &= jnp.abs(pnt[..., i] + cand * vec[..., i]) <= size[..., i]
            x = jnp.where(valid & (cand < x), cand, x)
    return x


# Outward normals at a hit point in the geom's frame (not normalised).
def _normal_plane(size: Array, hit: Array) -> Array:
    return jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0]), hit.shape)


def _normal_sphere(size: Array, hit: Array) -> Array:
    return hit


def _normal_ellipsoid(size: Array, hit: Array) -> Array:
    return _safe_div(hit, size * size)


def _normal_capsule(size: Array, hit: Array) -> Array:
    axis_z = jnp.clip(hit[..., 2], -size[..., 1], size[..., 1])
    return hit - jnp.stack([jnp.zeros_like(axis_z), jnp.zeros_like(axis_z), axis_z], -1)


def _normal_cylinder(size: Array, hit: Array) -> Array:
    radial = jnp.linalg.norm(hit[..., :2], axis=-1) / size[..., 0]
    on_cap = jnp.abs(hit[..., 2]) / jnp.maximum(size[..., 1], _MINVAL) >= radial
    cap = jnp.stack([jnp.zeros_like(radial), jnp.zeros_like(radial), jnp.sign(hit[..., 2])], -1)
    side = hit * jnp.array([1.0, 1.0, 0.0])
    return jnp.where(on_cap[..., None], cap, side)


def _normal_box(size: Array, hit: Array) -> Array:
    # The face hit is the axis where the point lies proportionally farthest out.
    face = jnp.argmax(jnp.abs(hit) / size, axis=-1)
    return jax.nn.one_hot(face, 3, dtype=hit.dtype) * jnp.sign(hit)


_INTERSECT: dict[str, Callable[[Array, Array, Array], Array]] = {
    "plane": _ray_plane, "sphere": _ray_sphere, "capsule": _ray_capsule,
    "ellipsoid": _ray_ellipsoid, "cylinder": _ray_cylinder, "box": _ray_box,
}
_NORMAL: dict[str, Callable[[Array, Array], Array]] = {
    "plane": _normal_plane, "sphere": _normal_sphere, "capsule": _normal_capsule,
    "ellipsoid": _normal_ellipsoid, "cylinder": _normal_cylinder, "box": _normal_box,
}


# ----------------------------------------------------------------------------------------------
# Casting
# ----------------------------------------------------------------------------------------------


@struct.dataclass
class CameraInGeoms:
    """The camera seen from each geom of one set: computed once per frame, then shared by every
    ray, since a ray's direction in a geom's frame is just `rot` times its camera-frame one."""

    pnt: Float[Array, "n_geoms 3"]  # camera origin in each geom's frame
    rot: Float[Array, "n_geoms 3 3"]  # camera frame -> geom frame


def camera_in_geoms(scene: Scene, geom_xpos: Float[Array, "ngeom 3"],
                    geom_xmat: Float[Array, "ngeom 3 3"], cam_pos: Float[Array, "3"],
                    cam_mat: Float[Array, "3 3"]) -> dict[str, CameraInGeoms]:
    local = {}
    for name, geoms in scene.sets.items():
        xmat = geom_xmat[geoms.geom_id]
        local[name] = CameraInGeoms(
            pnt=jnp.einsum("nji,nj->ni", xmat, cam_pos - geom_xpos[geoms.geom_id]),
            rot=jnp.einsum("nji,jk->nik", xmat, cam_mat))
    return local


def cast_rays(scene: Scene, local: dict[str, CameraInGeoms], dirs: Float[Array, "n_rays 3"]
              ) -> tuple[Float[Array, " n_rays"], Int[Array, " n_rays"], Float[Array, "n_rays 3"],
                         Float[Array, "n_rays 3"]]:
    """Nearest hit of rays from the camera along camera-frame directions `dirs`.

    Returns the distance along each ray (inf for a miss; along the ray's own length, so unit
    `dirs` give metres), the geom id hit (-1 for a miss), the hit surface's unit normal in the
    camera frame, turned toward the camera, and the hit geom's colour (0 for a miss).
    """
    num = dirs.shape[0]
    best_dist = jnp.full((num,), jnp.inf, dirs.dtype)
    best_geom = jnp.full((num,), -1, jnp.int32)
    best_normal = jnp.zeros((num, 3), dirs.dtype)
    best_rgb = jnp.zeros((num, 3), dirs.dtype)
    pixel = jnp.arange(num)
    for name, geoms in scene.sets.items():
        pnt, rot = local[name].pnt, local[name].rot
        vec = jnp.einsum("nik,pk->npi", rot, dirs)
        dist = _INTERSECT[name](geoms.size[:, None], pnt[:, None], vec)  # [n, p]
        nearest = jnp.argmin(dist, axis=0)
        dist = jnp.min(dist, axis=0)
        size = geoms.size[nearest]
        hit = pnt[nearest] + jnp.where(jnp.isinf(dist), 0.0, dist)[:, None] * vec[nearest, pixel]
        # Only the nearest geom of the set gets a normal, and it goes back to the camera frame.
        normal = jnp.einsum("pik,pi->pk", rot[nearest], _NORMAL[name](size, hit))
        closer = dist < best_dist
        best_dist = jnp.where(closer, dist, best_dist)
        best_geom = jnp.where(closer, geoms.geom_id[nearest], best_geom)
        best_normal = jnp.where(closer[:, None], normal, best_normal)
        best_rgb = jnp.where(closer[:, None], geoms.rgb[nearest], best_rgb)
    best_normal = best_normal / jnp.maximum(jnp.linalg.norm(best_normal, axis=-1,
                                                            keepdims=True), _MINVAL)
    facing = jnp.where(_dot(best_normal, dirs) > 0, -1.0, 1.0)
    return best_dist, best_geom, best_normal * facing[:, None], best_rgb


def render(scene: Scene, data: Any, camera: Camera
           ) -> tuple[UInt8[Array, "h w 3"], Float[Array, "h w"], Int[Array, "h w"]]:
    """One frame: RGB (uint8), z-depth in metres (0 where nothing is hit) and the geom id per
    pixel (-1 where nothing is hit).

    `data` needs `geom_xpos` and `geom_xmat` after kinematics (an `mjx.Data`, or a `mujoco.MjData`
    outside jit). Jittable; `jax.vmap(render, in_axes=(None, 0, 0))` renders a batch of worlds.
    """
    height, width = camera.height, camera.width
    block = scene.rows_per_block
    if height % block:
        raise ValueError(f"rows_per_block={block} must divide the image height {height}")
    geom_xpos = jnp.asarray(data.geom_xpos)
    geom_xmat = jnp.asarray(data.geom_xmat).reshape(-1, 3, 3)
    dirs = pixel_directions(width, height, camera.fovy).reshape(height // block, block * width, 3)
    light = camera.mat.T @ scene.light_dir  # into the camera frame, where the normals are
    local = camera_in_geoms(scene, geom_xpos, geom_xmat, camera.pos, camera.mat)

    def cast_block(block_dirs: Float[Array, "n_rays 3"]):
        dist, geom, normal, colour = cast_rays(scene, local, block_dirs)
        hit = geom >= 0
        lambert = jnp.maximum(-normal @ light, 0.0)
        shade = scene.ambient + scene.diffuse * lambert
        rgb = jnp.where(hit[:, None], colour * shade[:, None], scene.background)
        depth = jnp.where(hit, dist * -block_dirs[:, 2], 0.0)
        return jnp.round(jnp.clip(rgb, 0.0, 1.0) * 255).astype(jnp.uint8), depth, geom

    rgb, depth, seg = jax.lax.map(cast_block, dirs)
    return (rgb.reshape(height, width, 3), depth.reshape(height, width),
            seg.reshape(height, width))


# ----------------------------------------------------------------------------------------------
# Visual domain randomisation
# ----------------------------------------------------------------------------------------------


@struct.dataclass
class VisualParams:
    """One episode's draw of the per-episode randomisation (`draw_visual_params`); vmaps over
    episodes. Every field is filled whatever is switched on (neutral values for what is off), so
    its structure depends on the scene alone."""

    geom_rgb: dict[str, Float[Array, "n_geoms 3"]]  # per scene set, the episode's colours
    light_dir: Float[Array, "3"]  # unit, world frame
    ambient: Float[Array, ""]
    diffuse: Float[Array, ""]
    camera_pos: Float[Array, "3"]  # offset of the optical centre, camera frame, metres
    camera_rot: Float[Array, "3"]  # rotation vector in the camera frame, radians


def _uniform(key: Key[Array, ""], shape: tuple[int, ...], bounds: tuple[float, float]) -> Array:
    return jax.random.uniform(key, shape, jnp.float32, bounds[0], bounds[1])


def _symmetric(key: Key[Array, ""], shape: tuple[int, ...], half: float) -> Array:
    return _uniform(key, shape, (-half, half))


def draw_visual_params(key: Key[Array, ""], config: VisualRandomizationConfig, scene: Scene
                       ) -> VisualParams:
    """An episode's colours, light and camera mounting error: pure and jittable."""
    k_colors, k_light, k_axis, k_ambient, k_diffuse, k_pos, k_rot = jax.random.split(key, 7)
    geom_rgb = {}
    for name, geoms in scene.sets.items():
        # Keyed by the geom type, not the set's position: pytrees reorder dicts by key.
        k_scale, k_bright, k_shift = jax.random.split(
            jax.random.fold_in(k_colors, PRIMITIVES[name]), 3)
        count = geoms.rgb.shape[0]
        rgb = (geoms.rgb * _uniform(k_scale, (count, 3), config.color_scale)
               * _uniform(k_bright, (count, 1), config.brightness)
               + _symmetric(k_shift, (count, 3), config.color_shift))
        chosen = (jnp.ones((count,), bool) if not config.color_groups
                  else jnp.isin(geoms.group, jnp.asarray(config.color_groups)))
        geom_rgb[name] = jnp.where(chosen[:, None], jnp.clip(rgb, 0.0, 1.0), geoms.rgb)
    # A uniform axis perpendicular to the light, and a uniform tilt about it.
    light = scene.light_dir
    axis = jax.random.normal(k_axis, (3,))
    axis = axis - jnp.dot(axis, light) * light
    axis = axis / jnp.maximum(jnp.linalg.norm(axis), _MINVAL)
    tilt = _uniform(k_light, (), (0.0, config.light_angle))
    light = jnp.cos(tilt) * light + jnp.sin(tilt) * axis
    return VisualParams(
        geom_rgb=geom_rgb, light_dir=light / jnp.linalg.norm(light),
        ambient=scene.ambient * _uniform(k_ambient, (), config.ambient_scale),
        diffuse=scene.diffuse * _uniform(k_diffuse, (), config.diffuse_scale),
        camera_pos=_symmetric(k_pos, (3,), config.camera_pos),
        camera_rot=_symmetric(k_rot, (3,), config.camera_rot))


def rotation_from_vector(rotvec: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """Rodrigues' formula, with the series near zero so a null rotation has finite gradients."""
    theta_sq = jnp.dot(rotvec, rotvec)
    small = theta_sq < 1e-8
    theta = jnp.sqrt(jnp.where(small, 1.0, theta_sq))
    first = jnp.where(small, 1.0 - theta_sq / 6.0, jnp.sin(theta) / theta)
    second = jnp.where(small, 0.5 - theta_sq / 24.0, (1.0 - jnp.cos(theta)) / theta ** 2)
    x, y, z = rotvec
    skew = jnp.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return (jnp.eye(3) + first * skew
            + second * jnp.matmul(skew, skew, precision=jax.lax.Precision.HIGHEST))


def perturb_camera(camera: Camera, pos_offset: Float[Array, "3"],
                   rot_offset: Float[Array, "3"]) -> Camera:
    """`camera` moved by an offset and turned by a rotation vector, both in its own frame."""
    highest = jax.lax.Precision.HIGHEST
    return camera.replace(
        pos=camera.pos + jnp.matmul(camera.mat, pos_offset, precision=highest),
        mat=jnp.matmul(camera.mat, rotation_from_vector(rot_offset), precision=highest))


def render_randomized(scene: Scene, data: Any, camera: Camera, config: VisualRandomizationConfig,
                      visual: VisualParams, frame_key: Key[Array, ""] | None
                      ) -> tuple[UInt8[Array, "h w 3"], Float[Array, "h w"], Int[Array, "h w"]]:
    """`render` of the episode's `visual` draw, with the per-frame noise of `frame_key`.

    Which parts apply is decided from `config` while tracing, so what is off costs nothing and
    leaves its part of the frame exactly as `render` draws it.
    """
    if config.colors:
        scene = scene.replace(sets={name: geoms.replace(rgb=visual.geom_rgb[name])
                                    for name, geoms in scene.sets.items()})
    if config.lighting:
        scene = scene.replace(light_dir=visual.light_dir, ambient=visual.ambient,
                              diffuse=visual.diffuse)
    k_pos, k_rot, k_depth, k_dropout, k_pixel = (
        jax.random.split(frame_key, 5) if config.frame_noise else (None,) * 5)
    if config.pose:
        pos, rot = visual.camera_pos, visual.camera_rot
        if config.camera_pos_jitter > 0:
            pos = pos + config.camera_pos_jitter * jax.random.normal(k_pos, (3,))
        if config.camera_rot_jitter > 0:
            rot = rot + config.camera_rot_jitter * jax.random.normal(k_rot, (3,))
        camera = perturb_camera(camera, pos, rot)
    rgb, depth, seg = render(scene, data, camera)
    if config.depth_noise > 0:
        noisy = depth * (1.0 + config.depth_noise * jax.random.normal(k_depth, depth.shape))
        depth = jnp.where(depth > 0, jnp.maximum(noisy, 0.0), 0.0)
    if config.depth_dropout > 0:
        depth = jnp.where(jax.random.uniform(k_dropout, depth.shape) < config.depth_dropout,
                          0.0, depth)
    if config.pixel_noise > 0:
        noise = 255.0 * config.pixel_noise * jax.random.normal(k_pixel, rgb.shape)
        rgb = jnp.clip(jnp.round(rgb.astype(jnp.float32) + noise), 0, 255).astype(jnp.uint8)
    return rgb, depth, seg
