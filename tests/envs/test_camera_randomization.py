"""Visual domain randomisation of the ray-cast camera, on a small hand-built scene: off is the
plain renderer bit for bit; on, episodes differ but replay exactly from their keys, a camera
offset moves the image as the geometry says, and the sensor noise keeps frames in range."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from scipy.spatial.transform import Rotation

from psi0_jax.configs.base import ConfigError
from psi0_jax.configs.camera import (
    VISUAL_RANDOMIZATIONS,
    CameraConfig,
    VisualRandomizationConfig,
    visual_randomization_record,
)
from psi0_jax.envs import camera as cam

# A floor, a box and a ball in the scene's group 0, a "robot" capsule in group 3, and two
# cameras: one oblique over the objects, one straight down over bare floor.
XML = """
<mujoco>
  <default><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.05" rgba="0.5 0.5 0.5 1"/>
    <geom name="box" type="box" size="0.15 0.1 0.1" pos="0.1 0 0.1" euler="0 0 30"
          rgba="0.7 0.3 0.1 1"/>
    <geom name="ball" type="sphere" size="0.12" pos="-0.2 0.3 0.12" rgba="0.1 0.6 0.2 1"/>
    <geom name="arm" type="capsule" size="0.05 0.2" pos="0.3 -0.3 0.3" euler="60 0 0"
          group="3" rgba="0.3 0.3 0.8 1"/>
    <camera name="eye" pos="1.2 0 1.0" xyaxes="0 1 0 -0.6 0 0.8" fovy="60"/>
    <camera name="down" pos="20 0 1.5" xyaxes="1 0 0 0 1 0" fovy="50"/>
  </worldbody>
</mujoco>"""

VIEW = CameraConfig(width=32, height=24, rows_per_block=8)
EPISODE = VisualRandomizationConfig(color_scale=(0.7, 1.3), brightness=(0.7, 1.3),
                                    color_shift=0.05, light_angle=0.6,
                                    ambient_scale=(0.6, 1.4), diffuse_scale=(0.6, 1.4),
                                    camera_pos=0.02, camera_rot=0.04)
SENSOR = VisualRandomizationConfig(depth_noise=0.05, depth_dropout=0.3, pixel_noise=0.05)

render_plain = jax.jit(cam.render)
render_random = jax.jit(cam.render_randomized, static_argnames=("config",))
draw = jax.jit(jax.vmap(cam.draw_visual_params, in_axes=(0, None, None)),
               static_argnames=("config",))


def _geom(mj_model, name):
    return mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, name)


@pytest.fixture(scope="module")
def scene():
    mj_model = mujoco.MjModel.from_xml_string(XML)
    mj_data = mujoco.MjData(mj_model)
    mujoco.mj_forward(mj_model, mj_data)
    data = mjx.put_data(mj_model, mj_data)
    return mj_model, data, cam.scene_from_model(mj_model, VIEW)


def _camera(mj_model, data, name):
    return cam.model_camera(mj_model, data, name, VIEW)


def _episodes(scene_, config, count=3, seed=0):
    return draw(jax.random.split(jax.random.PRNGKey(seed), count), config, scene_)


def _one(visual, index):
    return jax.tree.map(lambda x: x[index], visual)


def test_off_is_the_plain_renderer_bit_for_bit(scene):
    """The renderer with randomisation off against the program it replaced (the scene closed
    over, the camera read from the data inside the jit), and the randomised render with every
    part off against `render` given the same arguments: equal to the bit."""
    mj_model, data, scene_ = scene
    before = jax.jit(lambda d: cam.render(scene_, d, _camera(mj_model, d, "eye")))(data)
    renderer = cam.make_camera_renderer(mj_model, VIEW, "eye")
    assert not renderer.randomized
    visual = _one(_episodes(scene_, EPISODE), 0)  # ignored with randomisation off
    camera = _camera(mj_model, data, "eye")
    pairs = [(jax.jit(renderer)(data), before),
             (jax.jit(renderer)(data, visual, jax.random.PRNGKey(5)), before),
             (render_random(scene_, data, camera, VisualRandomizationConfig(), visual, None),
              render_plain(scene_, data, camera))]
    for frame, want_frame in pairs:
        for got, want in zip(frame, want_frame, strict=True):
            assert got.dtype == want.dtype
            np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_episodes_differ_and_replay_exactly_from_their_keys(scene):
    mj_model, data, scene_ = scene
    camera = _camera(mj_model, data, "eye")
    frames = [np.asarray(render_random(scene_, data, camera, EPISODE, _one(visual, i), None)[0])
              for visual in (_episodes(scene_, EPISODE),) for i in range(3)]
    again = np.asarray(render_random(scene_, data, camera, EPISODE,
                                     _one(_episodes(scene_, EPISODE), 1), None)[0])
    np.testing.assert_array_equal(again, frames[1])
    plain = np.asarray(render_plain(scene_, data, camera)[0])
    for i in range(3):
        assert not np.array_equal(frames[i], plain)
        for j in range(i):
            assert np.abs(frames[i].astype(int) - frames[j]).mean() > 1.0, (i, j)
    visual = _episodes(scene_, EPISODE, count=16)
    for rgb in visual.geom_rgb.values():
        assert float(rgb.min()) >= 0.0 and float(rgb.max()) <= 1.0
    norms = np.linalg.norm(np.asarray(visual.light_dir), axis=-1)
    np.testing.assert_allclose(norms, 1.0, rtol=1e-5)
    tilt = np.arccos(np.clip(np.asarray(visual.light_dir) @ np.asarray(scene_.light_dir), -1, 1))
    assert tilt.max() <= EPISODE.light_angle + 1e-4 and tilt.max() > 0.1
    assert np.abs(np.asarray(visual.camera_pos)).max() <= EPISODE.camera_pos


def test_params_of_an_episode_give_the_same_frame_every_time_without_frame_noise(scene):
    """Per-episode draws alone: any frame key, the same state gives the same frame."""
    mj_model, data, scene_ = scene
    renderer = cam.make_camera_renderer(mj_model, dataclasses.replace(VIEW, randomization=EPISODE),
                                        "eye")
    visual = renderer.draw(jax.random.PRNGKey(3))
    first = jax.jit(renderer)(data, visual, jax.random.PRNGKey(0))
    later = jax.jit(renderer)(data, visual, jax.random.PRNGKey(99))
    for a, b in zip(first, later, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="VisualParams"):
        renderer(data)


def test_camera_offset_moves_the_floor_as_the_geometry_says(scene):
    """Straight down over bare floor at height h: an offset along the camera's own z (world up
    for this camera) reads as z-depth h + dz on every pixel; a rotation gives exactly the frame
    of a camera turned by that rotation (scipy's, not ours)."""
    mj_model, data, scene_ = scene
    camera = _camera(mj_model, data, "down")
    assert (np.asarray(render_plain(scene_, data, camera)[1]) == pytest.approx(1.5, rel=1e-5))
    pose = VisualRandomizationConfig(camera_pos=0.08, camera_rot=0.3)
    visual = _one(_episodes(scene_, pose, seed=4), 0)
    shifted = visual.replace(camera_rot=jnp.zeros(3))
    _, depth, _ = render_random(scene_, data, camera, pose, shifted, None)
    dz = float(visual.camera_pos[2])
    assert abs(dz) > 0.005
    np.testing.assert_allclose(np.asarray(depth), 1.5 + dz, rtol=1e-5)
    _, depth, seg = render_random(scene_, data, camera, pose, visual, None)
    turned = camera.replace(
        pos=camera.pos + camera.mat @ visual.camera_pos,
        mat=camera.mat @ jnp.asarray(Rotation.from_rotvec(np.asarray(visual.camera_rot,
                                                                     np.float64)).as_matrix(),
                                     jnp.float32))
    _, want_depth, want_seg = render_plain(scene_, data, turned)
    np.testing.assert_allclose(np.asarray(depth), np.asarray(want_depth), rtol=1e-4)
    np.testing.assert_array_equal(np.asarray(seg), np.asarray(want_seg))
    # A tilted camera sees the flat floor at depths that vary across the image.
    assert np.ptp(np.asarray(depth)) > 0.05


def test_sensor_noise_keeps_frames_in_range_and_dropout_reads_zero(scene):
    mj_model, data, scene_ = scene
    camera = _camera(mj_model, data, "eye")
    visual = _one(_episodes(scene_, SENSOR), 0)
    plain_rgb, plain_depth, plain_seg = (np.asarray(x) for x in render_plain(scene_, data, camera))
    rgb, depth, seg = (np.asarray(x) for x in render_random(scene_, data, camera, SENSOR, visual,
                                                           jax.random.PRNGKey(1)))
    assert rgb.dtype == np.uint8 and rgb.shape == plain_rgb.shape
    assert depth.dtype == np.float32 and (depth >= 0).all()
    np.testing.assert_array_equal(seg, plain_seg)  # the geometry is not noise
    hit = plain_depth > 0
    assert hit.all()  # the oblique view sees floor everywhere
    dropped = depth == 0
    assert 0.2 < dropped.mean() < 0.4, dropped.mean()
    kept = ~dropped
    relative = depth[kept] / plain_depth[kept] - 1
    assert 0.02 < relative.std() < 0.08 and np.abs(relative).max() > 0
    assert np.abs(rgb.astype(int) - plain_rgb).mean() > 3
    # Another frame of the same episode draws other noise; the same frame key replays it.
    other = render_random(scene_, data, camera, SENSOR, visual, jax.random.PRNGKey(2))
    assert not np.array_equal(np.asarray(other[1]), depth)
    same = render_random(scene_, data, camera, SENSOR, visual, jax.random.PRNGKey(1))
    np.testing.assert_array_equal(np.asarray(same[1]), depth)
    np.testing.assert_array_equal(np.asarray(same[0]), rgb)


def test_colour_groups_pick_which_geoms_change(scene):
    """Only the robot's group: the floor, box and ball keep their colours."""
    mj_model, data, scene_ = scene
    config = VisualRandomizationConfig(brightness=(0.3, 0.5), color_groups=(3,))
    visual = _one(_episodes(scene_, config), 0)
    assert set(visual.geom_rgb) == set(scene_.sets)
    for name, geoms in scene_.sets.items():
        rgb = visual.geom_rgb[name]
        robot = np.asarray(geoms.group) == 3
        np.testing.assert_array_equal(np.asarray(rgb)[~robot], np.asarray(geoms.rgb)[~robot])
        assert (np.asarray(rgb)[robot] < np.asarray(geoms.rgb)[robot]).all()
    assert any((np.asarray(g.group) == 3).any() for g in scene_.sets.values())
    assert _geom(mj_model, "arm") in np.concatenate([np.asarray(g.geom_id)
                                                     for g in scene_.sets.values()])


@pytest.mark.parametrize(("config", "field", "expected"), [
    (VisualRandomizationConfig(depth_dropout=1.0), "depth_dropout", r"\[0, 1.0\)"),
    (VisualRandomizationConfig(color_scale=(1.2, 0.8)), "color_scale", "exceeds high"),
    (VisualRandomizationConfig(brightness=(0.5, 3.0)), "brightness", r"within \[0.0, 2.0\]"),
    (VisualRandomizationConfig(camera_rot=-0.1), "camera_rot", r"\[0, 0.35\] rad"),
    (VisualRandomizationConfig(light_angle=2.0), "light_angle", r"\[0, 1.57\] rad"),
    (VisualRandomizationConfig(color_groups=(7,)), "color_groups", r"\[0, 6\)"),
])
def test_config_errors_name_the_field_and_its_range(config, field, expected):
    with pytest.raises(ConfigError, match=rf"'camera\.randomization\.{field}'.*{expected}"):
        CameraConfig(randomization=config).validate()


def test_presets_validate_and_are_recorded_by_name():
    assert not VISUAL_RANDOMIZATIONS.get("off").enabled
    for name in VISUAL_RANDOMIZATIONS.names():
        preset = VISUAL_RANDOMIZATIONS.get(name)
        preset.validate()
        assert visual_randomization_record(preset)["preset"] == name
    custom = visual_randomization_record(VisualRandomizationConfig(pixel_noise=0.02))
    assert custom["preset"] == "custom" and custom["enabled"] and custom["pixel_noise"] == 0.02
    with pytest.raises(KeyError, match="mild"):
        VISUAL_RANDOMIZATIONS.get("midl")
