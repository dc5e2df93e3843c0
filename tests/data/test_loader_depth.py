"""The loader's depth (data.depth): each window's head camera z-depth beside its frame, resized
by nearest pixel to the frames' size, and a dataset recorded without depth refused by name."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from psi0_jax.configs.base import ConfigError
from psi0_jax.configs.system1 import DataConfig
from psi0_jax.data.lerobot import write_lerobot_dataset
from psi0_jax.data.loader import DEPTH_KEY, IMAGES_KEY, ChunkDataset
from tests.data.test_lerobot_depth import depth_episodes
from tests.data.test_lerobot_video import H, W, camera_episodes

LENGTHS = (9, 12)


def _config(root, **overrides) -> DataConfig:
    return DataConfig(source="lerobot", path=str(root), action_layout="g1_36", chunk_len=4,
                      batch_size=3, images=True, depth=True, image_height=H, image_width=W,
                      **overrides)


@pytest.fixture(scope="module")
def episodes():
    return depth_episodes(LENGTHS)


@pytest.fixture(scope="module")
def root(tmp_path_factory, episodes):
    return write_lerobot_dataset(tmp_path_factory.mktemp("depth") / "data", episodes, "v3.0")


def test_depth_is_the_camera_depth_of_each_proprio_state(root, episodes):
    dataset = ChunkDataset.from_config(_config(root), root, feature_source=None)
    batch = dataset.batch_at(0, 3, seed=0)
    assert batch[DEPTH_KEY].dtype == np.float32 and batch[DEPTH_KEY].shape == (3, H, W)
    assert batch[IMAGES_KEY].shape == (3, H, W, 3)
    # Stored as whole millimetres up to 65.535 m: back within half of one.
    recorded = np.minimum(np.concatenate([e.depth for e in episodes]), 65.535)
    starts = dataset.window_starts[dataset.window_indices(0, 3, seed=0)]
    np.testing.assert_allclose(batch[DEPTH_KEY], recorded[starts], atol=5.1e-4)
    assert (batch[DEPTH_KEY][:, :4] == 0).all()  # the sky band: nothing hit stays 0


def test_depth_is_resized_by_nearest_pixel_with_the_frames(root, episodes):
    config = dataclasses.replace(_config(root), image_height=H // 2, image_width=W // 4)
    dataset = ChunkDataset.from_config(config, root, feature_source=None)
    batch = dataset.batch_at(1, 3, seed=0)
    assert batch[DEPTH_KEY].shape == (3, H // 2, W // 4)
    assert batch[IMAGES_KEY].shape == (3, H // 2, W // 4, 3)
    recorded = np.minimum(np.concatenate([e.depth for e in episodes]), 65.535)
    starts = dataset.window_starts[dataset.window_indices(1, 3, seed=0)]
    # Nearest pixel: every value is one of the recorded ones (no depth between two surfaces).
    np.testing.assert_allclose(batch[DEPTH_KEY], recorded[starts][:, 1::2, 2::4], atol=5.1e-4)


def test_a_dataset_without_depth_is_refused_naming_file_and_column(tmp_path):
    plain = write_lerobot_dataset(tmp_path / "plain", camera_episodes(LENGTHS), "v3.0")
    with pytest.raises(ConfigError, match=r"'data\.depth'.*plain.*info\.json.*"
                                          r"observation\.images\.head_depth.*points3d.*"
                                          r"make demos ARGS=\"--camera --depth\""):
        ChunkDataset.from_config(_config(plain, feature_source="points3d"), plain,
                                 feature_source=None)


def test_depth_config_needs_images_and_lerobot(root):
    with pytest.raises(ConfigError, match=r"data\.depth.*data\.images=True"):
        dataclasses.replace(_config(root), images=False).validate()
    with pytest.raises(ConfigError, match=r"data\.depth.*LeRobot"):
        DataConfig(source="egodex", path="x", images=True, depth=True).validate()
