"""System-2 `points3d`: depth unprojects onto the surfaces that made it, density-biased
farthest-point sampling spreads its picks and never picks a missing point, and the source's
tokens have the interface's shapes, masks and determinism."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from psi0_jax.configs.base import ConfigError
from psi0_jax.configs.camera import CameraConfig
from psi0_jax.configs.system2 import System2Config
from psi0_jax.envs import camera as cam
from psi0_jax.envs.g1 import constants as c
from psi0_jax.envs.g1.model import head_camera_quat
from psi0_jax.system2 import points3d as p3
from psi0_jax.system2.features import System2Features
from psi0_jax.system2.sources import make_system2

IDENTITY = p3.CameraPose(jnp.eye(3), jnp.zeros(3))


def rotation(axis, angle):
    matrix = np.zeros(9)
    quat = np.zeros(4)
    axis = np.asarray(axis, float)
    mujoco.mju_axisAngle2Quat(quat, axis / np.linalg.norm(axis), angle)
    mujoco.mju_quat2Mat(matrix, quat)
    return matrix.reshape(3, 3)


def test_unprojection_puts_a_tilted_plane_back_on_its_plane():
    height, width, fovy = 12, 16, 60.0
    # The plane n . x = offset in the camera frame, seen from the front.
    normal = np.array([0.2, -0.3, 1.0]) / np.linalg.norm([0.2, -0.3, 1.0])
    offset = -1.5
    dirs = np.asarray(cam.pixel_directions(width, height, jnp.float32(fovy))).reshape(-1, 3)
    along_ray = offset / (dirs @ normal)
    depth = (along_ray * -dirs[:, 2]).reshape(height, width)
    depth[0, 0] = 0.0  # no hit
    depth[1, 1] = 9.0  # beyond max_depth
    rot, pos = rotation([0, 1, 0.5], 0.7), np.array([0.1, -0.2, 0.4])
    pose = p3.CameraPose(jnp.asarray(rot, jnp.float32), jnp.asarray(pos, jnp.float32))
    points, valid = p3.unproject_depth(jnp.asarray(depth, jnp.float32), fovy, pose, 5.0)
    points, valid = np.asarray(points), np.asarray(valid)
    assert points.shape == (height * width, 3)
    assert not valid[0] and not valid[width + 1] and valid.sum() == height * width - 2
    assert not points[~valid].any()
    # In the pose's frame the plane is (R n) . x = offset + (R n) . pos.
    frame_normal = rot @ normal
    np.testing.assert_allclose(points[valid] @ frame_normal, offset + frame_normal @ pos,
                               atol=1e-5)
    # And each point lies on its pixel's ray through the optical centre.
    camera_points = (points[valid] - pos) @ rot
    unit = camera_points / np.linalg.norm(camera_points, axis=1, keepdims=True)
    np.testing.assert_allclose(unit, dirs[valid], atol=1e-5)


SPHERE_SCENE = """
<mujoco>
  <asset><material name="grey" rgba="0.5 0.5 0.5 1"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 1" material="grey"/>
    <geom name="ball" type="sphere" size="0.2" pos="1.0 0.1 0.3" rgba="1 0 0 1"/>
    <camera name="eye" pos="0 0 0.8" xyaxes="0 -1 0 0.4 0 1" fovy="60"/>
  </worldbody>
</mujoco>
"""


def test_unprojected_render_lies_on_the_geoms_it_hit():
    model = mujoco.MjModel.from_xml_string(SPHERE_SCENE)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    config = CameraConfig(width=24, height=16, rows_per_block=8)
    scene = cam.scene_from_model(model, config)
    camera = cam.model_camera(model, data, "eye", config)
    _, depth, seg = cam.render(scene, data, camera)
    pose = p3.CameraPose(camera.mat, camera.pos)
    points, valid = p3.unproject_depth(depth, camera.fovy, pose, 10.0)
    points, valid, seg = np.asarray(points), np.asarray(valid), np.asarray(seg).reshape(-1)
    ball = seg == mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "ball")
    floor = seg == mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    assert ball.sum() > 5 and floor.sum() > 5
    near = np.asarray(depth).reshape(-1) <= 10.0
    assert (~near & (seg >= 0)).any()  # the floor toward the horizon lies beyond max_depth
    np.testing.assert_array_equal(valid, (seg >= 0) & near)
    ball, floor = ball & valid, floor & valid
    np.testing.assert_allclose(np.linalg.norm(points[ball] - [1.0, 0.1, 0.3], axis=1), 0.2,
                               atol=1e-4)
    np.testing.assert_allclose(points[floor, 2], 0.0, atol=1e-4)


def test_head_mount_is_the_models_camera():
    from psi0_jax.configs.envs import G1RobotConfig
    from psi0_jax.envs.g1.model import build_g1_spec

    spec, _ = build_g1_spec(G1RobotConfig())
    camera = next(cm for cm in spec.cameras if cm.name == c.HEAD_CAMERA)
    mount = p3.CameraMount.head()
    got = np.zeros(9)
    mujoco.mju_quat2Mat(got, head_camera_quat(0.75))
    np.testing.assert_allclose(np.asarray(mount.rotation).reshape(-1), got, atol=1e-12)
    np.testing.assert_allclose(mount.position, camera.pos)
    # The camera looks forward and down: its -z axis has +x and -z parts in the torso frame.
    view = -np.asarray(mount.rotation)[:, 2]
    assert view[0] > 0 and view[2] < 0
    other = p3.CameraMount(mount.rotation, (0.0, 0.0, 0.5), mount.fovy)
    assert "position" in mount.differs_from(other) and mount.differs_from(mount) is None


def test_plain_fps_spreads_and_never_picks_invalid_points():
    x = np.linspace(0.0, 1.0, 11)
    points = jnp.asarray(np.stack([x, 0 * x, 0 * x], 1), jnp.float32)
    valid = jnp.ones(11, bool)
    spacing = p3.local_spacing(points, valid, 2)
    np.testing.assert_allclose(np.asarray(spacing)[1:-1], 0.1, atol=1e-6)  # grid step
    indices, picked = p3.density_biased_fps(points, valid, spacing, 3, 0.0)
    # End points first (the weight ties break to the first index), then the middle.
    assert sorted(np.asarray(indices).tolist()) == [0, 5, 10] and bool(picked.all())
    # Far outliers that are invalid are never chosen, though they are farthest.
    far = jnp.concatenate([points, jnp.full((3, 3), 50.0)])
    far_valid = jnp.concatenate([valid, jnp.zeros(3, bool)])
    spacing = p3.local_spacing(far, far_valid, 2)
    assert not np.asarray(spacing)[11:].any()
    indices, picked = p3.density_biased_fps(far, far_valid, spacing, 5, 0.0)
    assert (np.asarray(indices) < 11).all() and bool(picked.all())
    assert len(set(np.asarray(indices).tolist())) == 5


def test_fps_with_fewer_valid_points_than_samples_masks_the_rest():
    rng = np.random.default_rng(0)
    points = jnp.asarray(rng.uniform(size=(20, 3)), jnp.float32)
    valid = jnp.asarray(np.arange(20) % 5 == 0)  # 4 valid
    spacing = p3.local_spacing(points, valid, 3)
    indices, picked = jax.jit(p3.density_biased_fps, static_argnums=(3, 4))(
        points, valid, spacing, 6, 1.0)
    picked, indices = np.asarray(picked), np.asarray(indices)
    np.testing.assert_array_equal(picked, [True] * 4 + [False] * 2)
    assert sorted(indices[:4].tolist()) == [0, 5, 10, 15]
    _, none = p3.density_biased_fps(points, jnp.zeros(20, bool), spacing, 3, 1.0)
    assert not np.asarray(none).any()


def test_density_bias_moves_picks_toward_the_sparse_region():
    # Two patches of the same extent, one sampled 5x more finely than the other.
    fine = np.stack(np.meshgrid(np.linspace(0, 1, 21), np.linspace(0, 1, 21)), -1).reshape(-1, 2)
    coarse = np.stack(np.meshgrid(np.linspace(2, 3, 5), np.linspace(0, 1, 5)), -1).reshape(-1, 2)
    xy = np.concatenate([fine, coarse])
    points = jnp.asarray(np.concatenate([xy, np.zeros((len(xy), 1))], 1), jnp.float32)
    valid = jnp.ones(len(xy), bool)
    spacing = p3.local_spacing(points, valid, 4)
    assert float(spacing[-1]) > 4 * float(spacing[0])

    def in_coarse(weight):
        indices, _ = p3.density_biased_fps(points, valid, spacing, 16, weight)
        return int((np.asarray(indices) >= len(fine)).sum())

    assert in_coarse(2.0) > in_coarse(0.0)


@pytest.fixture(scope="module")
def source():
    config = System2Config(source="points3d", image_height=12, image_width=16, feature_dim=32,
                           num_tokens=4, num_points=10, num_candidates=192)
    return make_system2(config)


def plane_depth(batch, hw=(12, 16), value=1.2):
    return jnp.full((batch, *hw), value, jnp.float32)


def test_points3d_tokens_shapes_masks_and_determinism(source):
    assert isinstance(source, System2Features) and source.needs_images and source.needs_depth
    assert source.num_tokens == 14 and source.feature_dim == 32
    params = source.init_params()
    ids = jnp.asarray(source.tokenize(["reach with the left hand", ""]))
    rng = np.random.default_rng(0)
    images = jnp.asarray(rng.integers(0, 256, (2, 12, 16, 3), dtype=np.uint8))
    depth = plane_depth(2).at[1, :6].set(0.0)  # the second frame sees nothing in its top half
    encode = jax.jit(source.encode_points)
    out = encode(params, images, ids, None, depth)
    assert out.tokens.shape == (2, 14, 32) and out.positions.shape == (2, 14, 3)
    np.testing.assert_array_equal(np.asarray(out.mask[:, :4]),
                                  [[True] * 4, [True, False, False, False]])
    assert bool(out.mask[:, 4:].all())  # 192 candidates, at least 10 valid in each frame
    tokens = np.asarray(out.tokens)
    np.testing.assert_allclose(np.sqrt(np.mean(tokens[np.asarray(out.mask)] ** 2, -1)), 1.0,
                               rtol=1e-4)
    assert not tokens[~np.asarray(out.mask)].any()
    # The points are where the depth says, in the torso frame: on the plane z_cam = -1.2.
    mount = source.mount.pose()
    camera_points = (np.asarray(out.positions[0, 4:]) - np.asarray(mount.position)) @ np.asarray(
        mount.rotation)
    np.testing.assert_allclose(camera_points[:, 2], -1.2, atol=1e-5)
    # The second frame's points all come from its bottom half: below the first's highest.
    assert np.asarray(out.positions[1, 4:, 2]).max() < np.asarray(out.positions[0, 4:, 2]).max()
    again = encode(source.init_params(), images, ids, None, depth)
    np.testing.assert_array_equal(np.asarray(again.tokens), tokens)
    # Context through the interface's encode is the same; colour and depth both matter.
    context = jax.jit(source.encode)(params, images, ids, depth=depth)
    np.testing.assert_array_equal(np.asarray(context.tokens), tokens)
    recoloured = encode(params, 255 - images, ids, None, depth)
    assert not np.allclose(np.asarray(recoloured.tokens[:, 4:]), tokens[:, 4:])
    nearer = encode(params, images, ids, None, depth * 0.5)
    assert not np.allclose(np.asarray(nearer.tokens[:, 4:]), tokens[:, 4:])


def test_points3d_words_do_not_depend_on_the_instruction_set(source):
    one = source.tokenize(["reach with the left hand"])
    other = make_system2(System2Config(source="points3d", image_height=12, image_width=16,
                                       feature_dim=32, num_tokens=4, num_points=10,
                                       num_candidates=192), ["push the box"])
    np.testing.assert_array_equal(other.tokenize(["reach with the left hand"]), one)
    assert len(set(one[0].tolist())) == 4  # four distinct words, four distinct rows


def test_points3d_refuses_missing_or_misshapen_depth(source):
    params = source.init_params()
    ids = jnp.asarray(source.tokenize(["go"]))
    images = jnp.zeros((1, 12, 16, 3), jnp.uint8)
    with pytest.raises(ValueError, match="needs depth"):
        source.encode(params, images, ids)
    with pytest.raises(ValueError, match=r"depth must be \[B, 12, 16\]"):
        source.encode(params, images, ids, depth=plane_depth(1, (6, 8)))


def test_points3d_config_errors_name_the_field():
    base = dict(source="points3d", image_height=12, image_width=16, feature_dim=32)
    for field, value in (("num_points", 0), ("max_depth", 0.0), ("density_weight", -1.0),
                         ("fourier_bands", -1), ("fourier_scale", 0.0),
                         ("density_neighbours", 0)):
        with pytest.raises(ConfigError, match=f"system2.{field}"):
            System2Config(**base, **{field: value}).validate()
    with pytest.raises(ConfigError, match="system2.num_candidates"):
        System2Config(**base, num_points=64, num_candidates=32).validate()
    with pytest.raises(ValueError, match="system2.num_candidates"):
        make_system2(System2Config(**base, num_points=100, num_candidates=150))
    assert System2Config(**base, num_tokens=0, num_points=5).context_tokens == 5
