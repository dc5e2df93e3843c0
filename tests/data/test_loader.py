from __future__ import annotations

import dataclasses
import os

import h5py
import jax
import numpy as np
import pytest

from psi0_jax.configs.base import ConfigError
from psi0_jax.configs.system1 import DataConfig
from psi0_jax.data.egodex import read_episode
from psi0_jax.data.layouts import EGODEX48, MAX_ACTION_DIM
from psi0_jax.data.loader import (
    BATCH_KEYS,
    IMAGES_KEY,
    ChunkDataset,
    compute_stats,
    prefetch_to_device,
    resolve_data_root,
)
from psi0_jax.data.normalize import QUANTILE_CLIP, NormStats, normalize
from psi0_jax.system2.text_features import TextProjectionFeatures
from tests.data.conftest import EPISODE_LEN, NUM_EPISODES

CHUNK = 8
TOKENS, FEATURES = 6, 16


def _config(root, **overrides) -> DataConfig:
    fields = dict(source="egodex", path=str(root), chunk_len=CHUNK, num_context_tokens=TOKENS)
    fields.update(overrides)
    return DataConfig(**fields)


@pytest.fixture(scope="module")
def dataset(dataset_root):
    root, _ = dataset_root
    return ChunkDataset.from_config(_config(root), root, TextProjectionFeatures(TOKENS, FEATURES))


def _assert_batches_equal(a, b):
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(np.asarray(a[key]), np.asarray(b[key]), err_msg=key)


def test_batch_keys_shapes_dtypes_and_masks(dataset):
    # Padded at the episode end: every state with at least one next state starts a window.
    assert len(dataset) == NUM_EPISODES * (EPISODE_LEN - 1)
    batch = dataset.batch_at(0, batch_size=5, seed=0)
    assert tuple(batch) == BATCH_KEYS
    expected = {
        "context_tokens": ((5, TOKENS, FEATURES), np.float32),
        "context_mask": ((5, TOKENS), np.bool_),
        "proprio": ((5, MAX_ACTION_DIM), np.float32),
        "actions": ((5, CHUNK, MAX_ACTION_DIM), np.float32),
        "action_mask": ((5, MAX_ACTION_DIM), np.bool_),
    }
    for key, (shape, dtype) in expected.items():
        assert batch[key].shape == shape and batch[key].dtype == dtype, key
    dim = EGODEX48.dim
    assert batch["action_mask"][:, :dim].all() and not batch["action_mask"][:, dim:].any()
    assert not batch["proprio"][:, dim:].any() and not batch["actions"][..., dim:].any()
    assert batch["context_mask"].any(axis=1).all()


def test_images_are_the_camera_frame_of_each_proprio_state(dataset, dataset_root):
    root, _ = dataset_root
    with_images = ChunkDataset.from_config(
        _config(root, images=True, image_height=24, image_width=32), root,
        TextProjectionFeatures(TOKENS, FEATURES))
    batch = with_images.batch_at(2, batch_size=5, seed=4)
    assert tuple(batch) == (*BATCH_KEYS, IMAGES_KEY)
    assert batch[IMAGES_KEY].shape == (5, 24, 32, 3) and batch[IMAGES_KEY].dtype == np.uint8
    _assert_batches_equal({k: batch[k] for k in BATCH_KEYS}, dataset.batch_at(2, 5, seed=4))
    starts = with_images.window_starts[with_images.window_indices(2, 5, seed=4)]
    episodes = [read_episode(p, images=True, image_size=(24, 32)) for p in dataset.episode_paths]
    np.testing.assert_array_equal(batch[IMAGES_KEY],
                                  np.concatenate([e.images for e in episodes])[starts])
    assert dataset.image_frames is None and IMAGES_KEY not in dataset.batch_at(0, 2, seed=0)
    with pytest.raises(ConfigError, match="data.images"):
        _config(root, source="synthetic_g1", action_layout="g1_36", images=True).validate()


def test_unpadded_windows_keep_whole_chunks_inside_the_episode(dataset_root):
    root, _ = dataset_root
    unpadded = ChunkDataset.from_config(_config(root, pad_episode_end=False), root,
                                        TextProjectionFeatures(TOKENS, FEATURES))
    assert len(unpadded) == NUM_EPISODES * (EPISODE_LEN - CHUNK)
    assert unpadded.window_last_rows is None


def test_padded_windows_repeat_the_last_frame(dataset):
    dim = EGODEX48.dim
    last_episode_rows = dataset.frames.shape[0] - 1
    # The very last window starts at the episode's second-to-last frame: its whole chunk is
    # the last frame repeated.
    window = int(np.argmax(dataset.window_starts))
    assert dataset.window_starts[window] == last_episode_rows - 1
    order = dataset.window_indices(0, len(dataset), seed=0)
    step_row = int(np.flatnonzero(order == window)[0])
    batch = dataset.batch_at(0, len(dataset), seed=0)
    np.testing.assert_allclose(batch["actions"][step_row, :, :dim],
                               np.broadcast_to(dataset.frames[last_episode_rows], (CHUNK, dim)),
                               atol=1e-6)


def test_windows_are_state_then_next_states(dataset):
    windows = dataset.window_indices(3, 4, seed=7)
    batch = dataset.batch_at(3, 4, seed=7)
    dim = EGODEX48.dim
    for row, window in enumerate(windows):
        episode_index = int(dataset.window_episode[window])
        episode = read_episode(dataset.episode_paths[episode_index])
        first = int(dataset.window_starts[window]) - sum(
            read_episode(p).num_frames for p in dataset.episode_paths[:episode_index])
        states = normalize(episode.states, dataset.stats, "zscore")
        np.testing.assert_allclose(batch["proprio"][row, :dim], states[first], atol=1e-6)
        # Rows past the episode's end repeat its last state.
        rows = np.minimum(np.arange(first + 1, first + 1 + CHUNK), len(states) - 1)
        np.testing.assert_allclose(batch["actions"][row, :, :dim], states[rows], atol=1e-6)
        features = TextProjectionFeatures(TOKENS, FEATURES)(episode.instruction)
        np.testing.assert_array_equal(batch["context_tokens"][row], features.tokens)


def test_stats_cover_all_frames(dataset, dataset_root):
    _, paths = dataset_root
    states = np.concatenate([read_episode(p).states for p in paths])
    assert dataset.stats.layout == "egodex48"
    np.testing.assert_allclose(dataset.stats.mean, states.mean(axis=0), atol=1e-5)
    np.testing.assert_allclose(dataset.stats.std, states.std(axis=0), atol=1e-5)
    expected = compute_stats(states, EGODEX48)
    np.testing.assert_allclose(dataset.stats.q99, expected.q99, atol=1e-6)


def test_given_stats_are_used_and_checked(dataset, dataset_root):
    root, _ = dataset_root
    source = TextProjectionFeatures(TOKENS, FEATURES)
    shifted = dataclasses.replace(dataset.stats, mean=dataset.stats.mean + 1.0)
    other = ChunkDataset.from_config(_config(root), root, source, stats=shifted)
    assert other.stats is shifted
    np.testing.assert_allclose(other.frames, dataset.frames - 1.0 / (dataset.stats.std + 1e-6),
                               rtol=1e-4, atol=1e-4)
    s = dataset.stats
    wrong = NormStats(s.mean[:36], s.std[:36], s.q01[:36], s.q99[:36])  # unbound, 36 dims
    with pytest.raises(ValueError, match="36 dims but layout 'egodex48' has 48"):
        ChunkDataset.from_config(_config(root), root, source, stats=wrong)


def test_chunk_too_long_names_chunk_len_and_file(dataset_root):
    root, paths = dataset_root
    with pytest.raises(ConfigError, match="chunk_len") as info:
        ChunkDataset.from_config(_config(root, chunk_len=EPISODE_LEN, pad_episode_end=False),
                                 root, TextProjectionFeatures(TOKENS, FEATURES))
    assert any(path in str(info.value) for path in paths)


def test_token_count_mismatch_is_a_config_error(dataset_root):
    root, _ = dataset_root
    with pytest.raises(ConfigError, match="num_context_tokens"):
        ChunkDataset.from_config(_config(root), root, TextProjectionFeatures(TOKENS + 1, 8))


def test_min_confidence_and_max_samples(dataset_root):
    root, _ = dataset_root
    source = TextProjectionFeatures(TOKENS, FEATURES)
    strict = ChunkDataset.from_config(_config(root, min_confidence=0.85, pad_episode_end=False),
                                      root, source)
    full = len(strict)
    confidences = np.concatenate([read_episode(p).confidences for p in strict.episode_paths])
    assert full < NUM_EPISODES * (EPISODE_LEN - CHUNK)  # the generator drops tracking sometimes
    for start in strict.window_starts:
        assert (confidences[start:start + CHUNK + 1] >= 0.85).all()
    capped = ChunkDataset.from_config(_config(root, max_samples=5), root, source)
    assert len(capped) == 5
    np.testing.assert_array_equal(capped.window_starts, np.arange(5))


def test_quantile_mode_is_clipped(dataset_root):
    root, _ = dataset_root
    ds = ChunkDataset.from_config(_config(root, normalization="quantile"), root,
                                  TextProjectionFeatures(TOKENS, FEATURES))
    assert np.abs(ds.frames).max() <= QUANTILE_CLIP
    assert np.mean(np.abs(ds.frames) <= 1.0) > 0.95


def test_epochs_are_permutations_and_resume_is_exact(dataset):
    n = len(dataset)
    batch_size = 7  # does not divide n: batches straddle epochs
    fresh = dataset.batches(batch_size, seed=3)
    batches = [next(fresh) for _ in range(12)]
    for k in (0, 5, 11):
        resumed = dataset.batches(batch_size, seed=3, start_step=k)
        for expected in batches[k:k + 2]:
            _assert_batches_equal(next(resumed), expected)
    seen = np.concatenate([dataset.window_indices(s, batch_size, 3) for s in range(n // 7 + 2)])
    assert sorted(seen[:n]) == list(range(n))  # every window exactly once per epoch
    assert not np.array_equal(dataset.window_indices(0, 8, 3), dataset.window_indices(0, 8, 4))


def test_prefetch_matches_plain_iterator(dataset):
    plain = dataset.batches(4, seed=1)
    expected = [next(plain) for _ in range(5)]
    for size in (0, 2):
        with prefetch_to_device(dataset.batches(4, seed=1), size) as prefetched:
            for want in expected:
                got = next(prefetched)
                assert isinstance(got["actions"], jax.Array)
                _assert_batches_equal(got, want)
        if size:
            assert not prefetched.thread.is_alive()


def test_prefetch_surfaces_errors_and_ends():
    def broken():
        yield {"x": np.zeros(2)}
        raise RuntimeError("bad shard")

    for size in (0, 1):
        iterator = prefetch_to_device(broken(), size)
        assert next(iterator)["x"].shape == (2,)
        with pytest.raises(RuntimeError, match="bad shard"):
            next(iterator)
    finite = prefetch_to_device(({"x": np.full(1, i)} for i in range(3)), 2)
    assert [int(b["x"][0]) for b in finite] == [0, 1, 2]
    assert not finite.thread.is_alive()


def test_prefetch_thread_stops_when_consumer_drops_it(dataset):
    iterator = prefetch_to_device(dataset.batches(2, seed=0), 2)
    next(iterator)
    thread = iterator.thread
    assert thread.daemon
    del iterator
    thread.join(timeout=2.0)
    assert not thread.is_alive()


def test_resolve_data_root_synthetic(tmp_path):
    config = DataConfig(num_synthetic_episodes=2, synthetic_episode_len=20, chunk_len=4)
    root = resolve_data_root(config, str(tmp_path / "run"), seed=0)
    assert root == os.path.join(str(tmp_path / "run"), "data")
    files = sorted(os.path.join(d, f) for d, _, fs in os.walk(root) for f in fs
                   if f.endswith(".hdf5"))
    assert len(files) == 2
    stamp = os.path.getmtime(files[0])
    assert resolve_data_root(config, str(tmp_path / "run"), seed=0) == root  # reused
    assert os.path.getmtime(files[0]) == stamp
    with pytest.raises(ConfigError, match="data.path"):
        resolve_data_root(dataclasses.replace(config, num_synthetic_episodes=3),
                          str(tmp_path / "run"), seed=0)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    with h5py.File(foreign / "x.hdf5", "w"):
        pass
    with pytest.raises(ConfigError, match="did not write"):
        resolve_data_root(dataclasses.replace(config, path=str(foreign)), "unused", seed=0)


# ------------------------------------------------------------------------------ scene token
def _joint_dataset(root, scene: bool):
    from psi0_jax.data.episodes import JointEpisode
    from psi0_jax.data.lerobot import write_lerobot_dataset

    rng = np.random.default_rng(5)
    episodes = []
    for i, n in enumerate((20, 25, 18)):
        target = rng.normal(size=3)
        # A scene that moves: target fixed per episode, "box" drifting frame by frame.
        box = np.cumsum(rng.normal(scale=0.1, size=(n, 3)), axis=0)
        episodes.append(JointEpisode(
            f"e{i}", rng.normal(size=(n, 36)), rng.normal(size=(n, 36)), f"task {i % 2}",
            "g1_36", 30.0,
            environment_state=np.concatenate([np.broadcast_to(target, (n, 3)), box], 1)
            if scene else None))
    return write_lerobot_dataset(root, episodes, "v3.0"), episodes


def test_scene_token_follows_the_window_frame(tmp_path):
    root, episodes = _joint_dataset(tmp_path / "scene", scene=True)
    config = DataConfig(source="lerobot", path=root, action_layout="g1_36", chunk_len=CHUNK,
                        num_context_tokens=TOKENS, scene_token=True)
    assert config.model_context_tokens == TOKENS + 1
    data = ChunkDataset.from_config(config, root, TextProjectionFeatures(TOKENS, FEATURES),
                                    scene_seed=3)
    raw = np.concatenate([e.environment_state for e in episodes])
    np.testing.assert_allclose(data.scene_stats.mean, raw.mean(0), rtol=1e-5, atol=1e-6)
    batch = data.batch_at(0, batch_size=7, seed=0)
    assert batch["context_tokens"].shape == (7, TOKENS + 1, FEATURES)
    assert batch["context_mask"][:, -1].all()
    starts = data.window_starts[data.window_indices(0, 7, 0)]
    want = data.scene_projection(normalize(raw[starts], data.scene_stats, "zscore"))
    np.testing.assert_allclose(batch["context_tokens"][:, -1], want, rtol=1e-5, atol=1e-5)
    # The text tokens are untouched, and windows of different frames see different scenes.
    plain = ChunkDataset.from_config(dataclasses.replace(config, scene_token=False), root,
                                     TextProjectionFeatures(TOKENS, FEATURES))
    np.testing.assert_array_equal(batch["context_tokens"][:, :TOKENS],
                                  plain.batch_at(0, 7, 0)["context_tokens"])
    assert len({tuple(np.round(t, 4)) for t in batch["context_tokens"][:, -1]}) > 1
    # The projection is a pure function of (width, seed): the same in every process.
    assert np.array_equal(data.scene_projection.matrix,
                          type(data.scene_projection)(6, FEATURES, 3).matrix)
    assert not np.array_equal(data.scene_projection.matrix,
                              type(data.scene_projection)(6, FEATURES, 4).matrix)


def test_scene_token_without_recorded_scene_names_the_field(tmp_path):
    root, _ = _joint_dataset(tmp_path / "plain", scene=False)
    config = DataConfig(source="lerobot", path=root, action_layout="g1_36", chunk_len=CHUNK,
                        num_context_tokens=TOKENS, scene_token=True)
    with pytest.raises(ConfigError, match="data.scene_token.*environment_state"):
        ChunkDataset.from_config(config, root, TextProjectionFeatures(TOKENS, FEATURES))
    with pytest.raises(ConfigError, match="scene_token"):
        DataConfig(source="synthetic", scene_token=True).validate()
