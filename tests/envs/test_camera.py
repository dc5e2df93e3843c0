"""The ray-cast camera against MuJoCo's own ray casts (`mjx.ray`, C `mj_ray`) and renderer, on a
small scene of every primitive type and on the G1 seen from its head camera."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from psi0_jax.configs.base import ConfigError
from psi0_jax.configs.camera import CameraConfig, HeadCameraConfig
from psi0_jax.configs.envs import G1RobotConfig
from psi0_jax.envs import camera as cam
from psi0_jax.envs.g1 import constants as c
from psi0_jax.envs.g1.model import build_g1_model, default_qpos
from psi0_jax.envs.render import RenderError, make_renderer
from tests.xla_flags import exact_jit

# Every primitive type, posed off-axis; a cylinder in group 4 (mjx.ray has no cylinders, so
# the mjx comparison hides that group), a transparent sphere around the middle and a visual
# sphere and mesh in group 2 that the camera must not see.
SMALL_XML = """
<mujoco>
  <default><geom contype="0" conaffinity="0"/></default>
  <asset>
    <material name="red" rgba="0.9 0.1 0.1 1"/>
    <mesh name="tet" vertex="0 0 0 1 0 0 0 1 0 0 0 1"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.05" rgba="0.4 0.4 0.4 1"/>
    <geom name="tile" type="plane" size="0.3 0.2 0.05" pos="0.9 -0.6 0.01" rgba="0.1 0.8 0.1 1"/>
    <body name="ball" pos="0.6 0.3 0.3"><freejoint/>
      <geom name="sphere" type="sphere" size="0.15" material="red"/></body>
    <body name="pill" pos="0.3 -0.3 0.25" euler="30 40 10"><freejoint/>
      <geom name="capsule" type="capsule" size="0.07 0.15" rgba="0.2 0.3 0.9 1"/></body>
    <body name="egg" pos="-0.2 0.4 0.2" euler="10 -20 60"><freejoint/>
      <geom name="ellipsoid" type="ellipsoid" size="0.2 0.1 0.08" rgba="0.9 0.9 0.2 1"/></body>
    <body name="crate" pos="0.0 0.0 0.15" euler="0 0 35"><freejoint/>
      <geom name="box" type="box" size="0.12 0.08 0.15" rgba="0.6 0.3 0.1 1"/></body>
    <body name="can" pos="-0.1 -0.35 0.2" euler="70 10 0"><freejoint/>
      <geom name="cylinder" type="cylinder" size="0.06 0.12" group="4" rgba="0.8 0.5 0.9 1"/>
    </body>
    <geom name="ghost" type="sphere" size="0.3" pos="0.2 0 0.3" rgba="1 1 1 0"/>
    <geom name="visual" type="sphere" size="0.1" pos="0.2 0.2 0.2" group="2"/>
    <geom name="mesh" type="mesh" mesh="tet" group="2" pos="0.4 0 0"/>
    <camera name="eye" pos="1.6 0.0 1.1" xyaxes="0 1 0 -0.55 0 0.83" fovy="60"/>
  </worldbody>
</mujoco>"""

W, H = 32, 24  # small scene resolution
# One tiny frame size for the synthetic-camera tests, so they share one compiled render.
TINY = {"width": 8, "height": 6, "rows_per_block": 3}
render_jit = jax.jit(cam.render)
batch_render = jax.jit(jax.vmap(cam.render, in_axes=(None, 0, 0)))


def _geom(mj_model, name):
    return mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, name)


def _forward(mj_model, qpos=None):
    data = mujoco.MjData(mj_model)
    if qpos is not None:
        data.qpos[:] = qpos
    mujoco.mj_forward(mj_model, data)
    return data


def _world_dirs(camera):
    dirs = cam.pixel_directions(camera.width, camera.height, camera.fovy).reshape(-1, 3)
    return np.asarray(dirs), np.asarray(dirs @ camera.mat.T)


def _mjx_ray_reference(mx, data, camera, geomgroup):
    """Distance along the ray and geom id per pixel by `mjx.ray`, one ray per pixel."""
    _, world = _world_dirs(camera)
    ray = jax.jit(jax.vmap(lambda v: mjx.ray(mx, data, camera.pos, v, geomgroup=geomgroup)))
    dist, geom = ray(jnp.asarray(world))
    return np.asarray(dist).reshape(camera.height, camera.width), \
        np.asarray(geom).reshape(camera.height, camera.width)


def _ray_distance(depth, camera):
    """Back from z-depth to the distance along each pixel's unit ray (-1 where nothing is hit)."""
    dirs, _ = _world_dirs(camera)
    dist = np.asarray(depth) / -dirs[:, 2].reshape(camera.height, camera.width)
    return np.where(np.asarray(depth) > 0, dist, -1.0)


def _assert_same_hits(depth, seg, camera, ref_dist, ref_geom):
    """Same distance on every pixel and the same geom wherever the nearest hit is not a tie
    (touching geoms, e.g. finger capsules meeting at a joint, are equally near in float32)."""
    dist = _ray_distance(depth, camera)
    np.testing.assert_allclose(dist, ref_dist, rtol=1e-4, atol=1e-5)
    differ = np.asarray(seg) != ref_geom
    assert differ.mean() <= 0.005 and (ref_geom[differ] >= 0).all(), np.argwhere(differ)


@pytest.fixture(scope="module")
def small():
    mj_model = mujoco.MjModel.from_xml_string(SMALL_XML)
    mj_data = _forward(mj_model)
    return mj_model, mjx.put_model(mj_model), mj_data, mjx.put_data(mj_model, mj_data)


@pytest.fixture(scope="module")
def small_frame(small):
    """The small scene drawn with every group but 2, and what the camera is."""
    mj_model, _, _, data = small
    config = CameraConfig(width=W, height=H, rows_per_block=4)
    camera = cam.model_camera(mj_model, data, "eye", config)
    return camera, render_jit(cam.scene_from_model(mj_model, config), data, camera)


def test_small_scene_agrees_with_mjx_ray_per_pixel(small):
    mj_model, mx, _, data = small
    config = CameraConfig(width=W, height=H, rows_per_block=4, hidden_groups=(2, 4))
    camera = cam.model_camera(mj_model, data, "eye", config)
    _, depth, seg = render_jit(cam.scene_from_model(mj_model, config), data, camera)
    ref_dist, ref_geom = _mjx_ray_reference(mx, data, camera, geomgroup=(1, 1, 0, 1, 0, 1))
    seg = np.asarray(seg)
    _assert_same_hits(depth, seg, camera, ref_dist, ref_geom)
    seen = set(seg.ravel().tolist())
    assert {_geom(mj_model, n) for n in ("floor", "tile", "sphere", "capsule", "ellipsoid",
                                         "box")} <= seen


def test_every_primitive_agrees_with_mujoco_mj_ray(small, small_frame):
    """C `mj_ray` draws cylinders too: the whole scene, group 2 hidden, pixel by pixel."""
    mj_model, _, mj_data, _ = small
    camera, (_, depth, seg) = small_frame
    _, world = _world_dirs(camera)
    geomgroup = np.array([1, 1, 0, 1, 1, 1], dtype=np.uint8)
    geomid = np.zeros(1, dtype=np.int32)
    ref_dist, ref_geom = [], []
    for vec in world.astype(np.float64):
        ref_dist.append(mujoco.mj_ray(mj_model, mj_data, np.asarray(camera.pos, np.float64), vec,
                                      geomgroup, 1, -1, geomid))
        ref_geom.append(int(geomid[0]))
    ref_geom = np.array(ref_geom).reshape(H, W)
    _assert_same_hits(depth, seg, camera, np.array(ref_dist).reshape(H, W), ref_geom)
    assert _geom(mj_model, "cylinder") in ref_geom


def test_depth_is_z_depth_along_the_camera_axis(small):
    """Looking straight down at the floor from height h, every pixel's z-depth is h, though the
    rays toward the corners are longer."""
    mj_model, _, _, data = small
    height = 1.5
    camera = cam.Camera(pos=jnp.array([50.0, 0.0, height]), mat=jnp.eye(3), fovy=jnp.float32(60),
                        width=TINY["width"], height=TINY["height"])
    _, depth, seg = render_jit(cam.scene_from_model(mj_model, CameraConfig(**TINY)), data, camera)
    np.testing.assert_allclose(np.asarray(depth), height, rtol=1e-5)
    assert (np.asarray(seg) == _geom(mj_model, "floor")).all()
    # The distance along each ray is what the plane's ray cast gives: h / cos(angle off axis).
    dirs, world = _world_dirs(camera)
    ray_dist = np.asarray(depth).ravel() / -dirs[:, 2]
    np.testing.assert_allclose(ray_dist, height / -world[:, 2], rtol=1e-5)
    assert ray_dist.max() > 1.2 * height


def test_segmentation_reports_geom_ids_and_minus_one_for_sky(small, small_frame):
    mj_model, _, _, data = small
    _, (rgb, depth, seg) = small_frame
    seg = np.asarray(seg)
    assert seg.dtype == np.int32 and seg.shape == (H, W)
    assert rgb.dtype == jnp.uint8 and rgb.shape == (H, W, 3) and depth.shape == (H, W)
    for hidden in ("ghost", "visual", "mesh"):
        assert _geom(mj_model, hidden) not in seg
    # Looking up: nothing but sky, which reads -1, depth 0 and the background colour.
    config = CameraConfig(**TINY, background=(0.2, 0.4, 0.6))
    up = cam.Camera(pos=jnp.array([0.0, 0.0, 2.0]), mat=jnp.diag(jnp.array([1.0, -1.0, -1.0])),
                    fovy=jnp.float32(60), width=TINY["width"], height=TINY["height"])
    sky_rgb, sky_depth, sky_seg = render_jit(cam.scene_from_model(mj_model, config), data, up)
    assert (np.asarray(sky_seg) == -1).all() and (np.asarray(sky_depth) == 0).all()
    assert (np.asarray(sky_rgb) == np.round(np.array([0.2, 0.4, 0.6]) * 255)).all()


def test_shading_uses_geom_and_material_colours(small, small_frame):
    mj_model, _, _, data = small
    _, (rgb, _, seg) = small_frame
    rgb, seg = np.asarray(rgb).astype(int), np.asarray(seg)
    red = rgb[seg == _geom(mj_model, "sphere")]  # its colour comes from a material
    assert len(red) and (red[:, 0] > 3 * red[:, 1]).all()
    # Floor facing a light shining straight down: full ambient + diffuse on the geom's rgba.
    config = CameraConfig(**TINY, light_dir=(0, 0, -1), ambient=0.3, diffuse=0.5)
    down = cam.Camera(pos=jnp.array([50.0, 0.0, 1.0]), mat=jnp.eye(3), fovy=jnp.float32(40),
                      width=TINY["width"], height=TINY["height"])
    floor_rgb, *_ = render_jit(cam.scene_from_model(mj_model, config), data, down)
    np.testing.assert_allclose(np.asarray(floor_rgb), 0.4 * 0.8 * 255, atol=0.6)


def test_row_blocks_do_not_change_the_image(small, small_frame):
    mj_model, _, _, data = small
    camera, _ = small_frame
    render = exact_jit(cam.render)
    frame, whole = (render(cam.scene_from_model(
        mj_model, CameraConfig(width=W, height=H, rows_per_block=rows)), data, camera)
        for rows in (4, H))
    for a, b in zip(frame, whole, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_vmapped_batch_of_worlds_matches_each_world(small):
    mj_model, _, mj_data, _ = small
    config = CameraConfig(width=W, height=H, rows_per_block=4)
    scene = cam.scene_from_model(mj_model, config)
    ball = mj_model.jnt_qposadr[mj_model.body("ball").jntadr[0]]
    worlds = []
    for shift in ([0.0, 0.0], [-0.3, 0.1], [0.2, -0.4]):
        qpos = mj_data.qpos.copy()
        qpos[ball:ball + 2] += shift
        worlds.append(mjx.put_data(mj_model, _forward(mj_model, qpos)))
    batch = jax.tree.map(lambda *x: jnp.stack(x), *worlds)
    cameras = jax.vmap(lambda d: cam.model_camera(mj_model, d, "eye", config))(batch)
    rgb, depth, seg = batch_render(scene, batch, cameras)
    assert rgb.shape == (3, H, W, 3) and depth.shape == (3, H, W) and seg.shape == (3, H, W)
    for world in range(3):
        one = jax.tree.map(lambda x, i=world: x[i], batch)
        single = render_jit(scene, one, cam.model_camera(mj_model, one, "eye", config))
        for a, b in zip((rgb, depth, seg), single, strict=True):
            np.testing.assert_allclose(np.asarray(a[world]), np.asarray(b), atol=1e-5)
    assert (np.asarray(seg[0]) != np.asarray(seg[1])).any()


def test_visible_meshes_are_refused_with_the_geoms_named():
    xml = SMALL_XML.replace('group="2" pos="0.4 0 0"', 'group="0" pos="0.4 0 0"')
    with pytest.raises(ValueError, match="'mesh'.*hidden_groups"):
        cam.scene_from_model(mujoco.MjModel.from_xml_string(xml), CameraConfig())


def test_config_rejects_rows_per_block_that_do_not_tile_the_image():
    with pytest.raises(ConfigError, match="rows_per_block"):
        CameraConfig(height=240, rows_per_block=7).validate()
    with pytest.raises(ConfigError, match="fovy"):
        HeadCameraConfig(fovy=0.0).validate()


# ----------------------------------------------------------------------------------------------
# The G1's head camera
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def g1(g1_model):
    """The G1 standing, arms raised forward so the hand colliders are in view."""
    robot = G1RobotConfig()
    qpos = default_qpos(g1_model, robot)
    qpos[c.joint_indices(g1_model, [f"{s}_shoulder_pitch_joint" for s in c.SIDES])] = -0.9
    qpos[c.joint_indices(g1_model, [f"{s}_elbow_joint" for s in c.SIDES])] = 0.4
    mj_data = _forward(g1_model, qpos)
    return g1_model, mj_data, mjx.put_data(g1_model, mj_data)


def test_head_camera_rides_the_torso_looking_forward_down(g1):
    mj_model, mj_data, _ = g1
    cam_id = cam.camera_id(mj_model, c.HEAD_CAMERA)
    assert mj_model.cam_bodyid[cam_id] == c.body_ids(mj_model, [c.TORSO_BODY])[0]
    assert mj_model.cam_fovy[cam_id] == pytest.approx(HeadCameraConfig().fovy)
    axes = mj_data.cam_xmat[cam_id].reshape(3, 3)
    look, up = -axes[:, 2], axes[:, 1]
    pitch = HeadCameraConfig().pitch_down
    np.testing.assert_allclose(look, [np.cos(pitch), 0, -np.sin(pitch)], atol=0.05)
    assert up[2] > 0 and mj_data.cam_xpos[cam_id, 2] > 1.0
    wide = build_g1_model(G1RobotConfig(), HeadCameraConfig(fovy=75.0))
    assert wide.cam_fovy[cam.camera_id(wide, c.HEAD_CAMERA)] == pytest.approx(75.0)


def test_g1_head_camera_agrees_with_mjx_ray_per_pixel(g1):
    mj_model, _, data = g1
    config = CameraConfig(width=16, height=12, rows_per_block=4)
    camera = cam.model_camera(mj_model, data, c.HEAD_CAMERA, config)
    _, depth, seg = render_jit(cam.scene_from_model(mj_model, config), data, camera)
    ref_dist, ref_geom = _mjx_ray_reference(mjx.put_model(mj_model), data, camera,
                                            geomgroup=(1, 1, 0, 1, 1, 1))
    seg = np.asarray(seg)
    _assert_same_hits(depth, seg, camera, ref_dist, ref_geom)
    hand = seg[(seg >= 0) & (seg != _geom(mj_model, c.FLOOR_GEOM))]
    assert hand.size > 0, "the raised hands should be in the head camera's view"


def _mujoco_frames(mj_model, mj_data, camera_name, width, height, hidden_groups):
    """Depth and geom segmentation from MuJoCo's OpenGL renderer; skips where no GL exists."""
    try:
        renderer, _ = make_renderer(mj_model, width, height)
    except RenderError as error:
        pytest.skip(f"no OpenGL backend for mujoco.Renderer on this machine: {error}")
    try:
        option = mujoco.MjvOption()
        option.geomgroup[:] = [g not in hidden_groups for g in range(len(option.geomgroup))]
        renderer.update_scene(mj_data, camera=camera_name, scene_option=option)
        renderer.enable_depth_rendering()
        depth = renderer.render().copy()
        renderer.disable_depth_rendering()
        renderer.enable_segmentation_rendering()
        ids = renderer.render().copy()
    finally:
        renderer.close()
    seg = np.where(ids[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), ids[..., 0], -1)
    return depth, seg


def test_every_primitive_matches_mujoco_renderer(small):
    """The small scene through MuJoCo's rasteriser at 64x48: finite planes, ellipsoids and
    cylinders included, the same thresholds as the G1's."""
    mj_model, _, mj_data, data = small
    config = CameraConfig(width=64, height=48, rows_per_block=8)
    camera = cam.model_camera(mj_model, data, "eye", config)
    _, depth, seg = render_jit(cam.scene_from_model(mj_model, config), data, camera)
    ref_depth, ref_seg = _mujoco_frames(mj_model, mj_data, "eye", 64, 48, config.hidden_groups)
    seg, depth = np.asarray(seg), np.asarray(depth)
    same = seg == ref_seg
    assert same.mean() >= 0.99, f"same geom on {same.mean():.2%} of pixels"
    assert np.abs(depth - ref_depth)[same & (seg >= 0)].max() < 0.01
    assert len(set(seg[same].tolist())) == 7  # floor, tile, and the five bodies' geoms


def test_g1_head_camera_matches_mujoco_renderer(g1):
    """64x48 through MuJoCo's rasteriser, colliders shown and visual meshes hidden: the same
    geom on 99% of pixels (edges differ by tessellation), z-depth within 1 cm where they agree."""
    mj_model, mj_data, data = g1
    config = CameraConfig(width=64, height=48, rows_per_block=8)
    camera = cam.model_camera(mj_model, data, c.HEAD_CAMERA, config)
    _, depth, seg = render_jit(cam.scene_from_model(mj_model, config), data, camera)
    ref_depth, ref_seg = _mujoco_frames(mj_model, mj_data, c.HEAD_CAMERA, 64, 48,
                                        config.hidden_groups)
    seg, depth = np.asarray(seg), np.asarray(depth)
    same = seg == ref_seg
    assert same.mean() >= 0.99, f"same geom on {same.mean():.2%} of pixels"
    hit = same & (seg >= 0)
    assert np.abs(depth - ref_depth)[hit].max() < 0.01
    assert (seg[hit] != _geom(mj_model, c.FLOOR_GEOM)).any()


def test_working_memory_follows_the_row_block_not_the_image(small):
    """`lax.map` over row blocks: an image 8x taller needs about the same scratch memory."""
    mj_model, _, _, data = small
    temp = {}
    for height in (8, 64):
        config = CameraConfig(width=16, height=height, rows_per_block=2)
        camera = cam.model_camera(mj_model, data, "eye", config)
        compiled = render_jit.lower(cam.scene_from_model(mj_model, config), data, camera).compile()
        analysis = compiled.memory_analysis()
        if analysis is None:
            pytest.skip("this backend reports no memory analysis")
        temp[height] = analysis.temp_size_in_bytes
    assert temp[64] < 2 * temp[8], temp
