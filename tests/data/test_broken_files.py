"""Many files, some broken: skip and report, or raise (data.on_error); NaN confidences weigh 0."""

from __future__ import annotations

import dataclasses
import os
import shutil
import warnings

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psi0_jax.configs.base import ConfigError
from psi0_jax.configs.registry import TRAIN_CONFIGS, get_train_config
from psi0_jax.configs.system1 import DataConfig, FlowConfig
from psi0_jax.data.broken_files import (
    SKIPPED_FILES_NAME,
    AllFilesBrokenError,
    SkippedFile,
    iter_files,
    read_files,
    read_skipped_files,
    resolve_on_error,
)
from psi0_jax.data.egodex import EgoDexFormatError, read_episode, video_path
from psi0_jax.data.episodes import EpisodeFormatError
from psi0_jax.data.loader import ChunkDataset
from psi0_jax.data.synthetic_egodex import write_synthetic_dataset
from psi0_jax.data.video import VideoFormatError
from psi0_jax.runs.cli import config_from_cli
from psi0_jax.system1 import flow
from psi0_jax.system1.action_expert import ACTION_WEIGHT_KEY, ActionExpert
from psi0_jax.system1.trainer import feature_source_for
from psi0_jax.system2.text_features import TextProjectionFeatures
from tests.xla_flags import exact_jit

NUM_FILES, EPISODE_LEN, CHUNK, TOKENS = 6, 20, 4, 4


def _config(root, **overrides) -> DataConfig:
    fields = dict(source="egodex", path=str(root), chunk_len=CHUNK, num_context_tokens=TOKENS,
                  images=True)
    fields.update(overrides)
    return DataConfig(**fields)


def _load(root, skipped_files_path=None, **overrides) -> ChunkDataset:
    return ChunkDataset.from_config(_config(root, **overrides), root,
                                    TextProjectionFeatures(TOKENS, 8), num_workers=2,
                                    skipped_files_path=skipped_files_path)


def _truncate(path):
    with open(path, "rb") as f:
        data = f.read()
    with open(path, "wb") as f:
        f.write(data[: len(data) // 2])


def _drop_field(path, field="transforms/leftThumbTip"):
    with h5py.File(path, "a") as f:
        del f[field]


def _garble_video(path):
    with open(video_path(path), "wb") as f:
        f.write(b"not an mp4 at all" * 64)


@pytest.fixture(scope="module")
def clean_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("egodex_clean")
    return str(root), write_synthetic_dataset(root, NUM_FILES, EPISODE_LEN, seed=3)


def _copy_of(clean_root, root) -> tuple[str, list[str]]:
    """A copy of the clean set at `root`, and its HDF5 files in reading order."""
    shutil.copytree(clean_root[0], str(root))
    paths = sorted(os.path.join(d, n) for d, _, ns in os.walk(root) for n in ns
                   if n.endswith(".hdf5"))
    return str(root), paths


@pytest.fixture
def broken_root(clean_root, tmp_path):
    """The clean set with its first three files (in reading order) broken three ways."""
    root, paths = _copy_of(clean_root, tmp_path / "egodex")
    _truncate(paths[0])
    _drop_field(paths[1])
    _garble_video(paths[2])
    return root, paths


def test_skip_loads_the_rest_and_reports_file_field_reason(broken_root, tmp_path):
    root, paths = broken_root
    report = str(tmp_path / "run" / SKIPPED_FILES_NAME)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        dataset = _load(root, skipped_files_path=report)  # on_error="auto": many files skip
    assert dataset.num_episodes == NUM_FILES - 3
    assert set(dataset.episode_paths) == set(paths[3:])
    skipped = dataset.skipped_files
    # The file named is the broken one: the MP4 itself when the video is what failed.
    assert [s.path for s in skipped] == [paths[0], paths[1], video_path(paths[2])]
    assert [s.field for s in skipped] == ["/", "transforms/leftThumbTip", skipped[2].field]
    assert "truncated or corrupt" in skipped[0].reason
    assert "missing" in skipped[1].reason
    assert skipped[2].reason  # the video reader's own words
    assert all(isinstance(s, SkippedFile) for s in skipped)
    # One line per file, then one summary naming the count and where the full list is.
    messages = [str(w.message) for w in caught]
    per_file = [m for m in messages if m.startswith("skipping broken file")]
    assert len(per_file) == 3 and all("\n" not in m for m in per_file)
    assert all(any(s.path in m for m in per_file) for s in skipped)
    summary = [m for m in messages if m.startswith("skipped 3 of 6")]
    assert len(summary) == 1 and report in summary[0] and paths[0] in summary[0]
    assert read_skipped_files(report) == list(skipped)


def test_raise_mode_stops_at_the_first_broken_file(broken_root):
    root, paths = broken_root
    with pytest.raises(EgoDexFormatError) as info:
        _load(root, on_error="raise")
    assert info.value.path == paths[0] and info.value.field == "/"


def test_broken_video_is_a_video_error_naming_the_mp4(broken_root):
    _, paths = broken_root
    with pytest.raises(VideoFormatError) as info:
        read_episode(paths[2], images=True, image_size=(64, 64))
    assert video_path(paths[2]) in str(info.value)


def test_a_single_file_raises_even_in_auto(clean_root, tmp_path):
    _, paths = clean_root
    root = tmp_path / "one"
    os.makedirs(root / "task")
    only = str(root / "task" / "0.hdf5")
    shutil.copy(paths[0], only)
    shutil.copy(video_path(paths[0]), video_path(only))
    _drop_field(only)
    with pytest.raises(EgoDexFormatError) as info:
        _load(root)
    assert not isinstance(info.value, AllFilesBrokenError)
    assert info.value.path == only and info.value.field == "transforms/leftThumbTip"


def test_all_broken_raises_naming_count_and_first_reason(clean_root, tmp_path):
    root, paths = _copy_of(clean_root, tmp_path / "all")
    for path in paths:
        _truncate(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(AllFilesBrokenError, match=f"all {NUM_FILES} file") as info:
            _load(root, on_error="skip")
    assert info.value.path == paths[0] and "truncated or corrupt" in str(info.value)
    assert len(info.value.skipped) == NUM_FILES


def test_only_format_errors_are_skipped():
    def read(path):
        if path == "b":
            raise EpisodeFormatError(path, "x", "something")
        if path == "c":
            raise RuntimeError("a bug, not a broken file")
        return path

    with pytest.warns(UserWarning, match="skipping broken file b"):
        assert read_files(read, ["a", "b"], "skip") == (["a"], [SkippedFile("b", "x", "something")])
    with pytest.raises(RuntimeError, match="a bug"):
        read_files(read, ["a", "b", "c"], "skip")
    assert resolve_on_error("auto", 1) == "raise" and resolve_on_error("auto", 2) == "skip"
    assert resolve_on_error("raise", 5) == "raise" and resolve_on_error("skip", 1) == "skip"


def test_iter_files_skips_as_read_files_does_one_file_at_a_time():
    asked = []

    def read(path):
        asked.append(path)
        if path in ("b", "d"):
            raise EpisodeFormatError(path, "x", "something")
        return path

    files = iter_files(read, ["a", "b", "c", "d"], "skip")
    assert next(files) == "a" and asked == ["a"]  # nothing is read ahead
    with pytest.warns(UserWarning, match="skipping broken file b"):
        assert next(files) == "c"
    with pytest.warns(UserWarning, match="skipping broken file d"):
        assert list(files) == []
    with pytest.raises(EpisodeFormatError, match="something"):
        list(iter_files(read, ["a", "b"], "raise"))
    with pytest.warns(UserWarning), pytest.raises(AllFilesBrokenError, match="all 2 file"):
        list(iter_files(read, ["b", "d"], "auto"))


def test_on_error_config_and_flag():
    with pytest.raises(ConfigError, match=r"data\.on_error.*did you mean 'skip'"):
        DataConfig(on_error="skp").validate()
    DataConfig(on_error="raise").validate()
    config = config_from_cli(TRAIN_CONFIGS, "debug", ["--data.on-error", "raise"])
    assert config.data.on_error == "raise"
    assert config_from_cli(TRAIN_CONFIGS, "debug", []).data.on_error == "auto"


# --------------------------------------------------------------------------------------------
# Confidence: a NaN lowers that frame's weight instead of refusing the file
# --------------------------------------------------------------------------------------------


def test_nan_confidence_weighs_the_frame_zero(clean_root, tmp_path):
    root, paths = _copy_of(clean_root, tmp_path / "nan")
    with h5py.File(paths[0], "a") as f:
        values = f["confidences/leftHand"][()]
        values[3:6] = np.nan
        f["confidences/leftHand"][...] = values
    episode = read_episode(paths[0])
    expected = np.ones(EPISODE_LEN, np.float32)
    expected[3:6] = 0.0
    np.testing.assert_array_equal(episode.frame_weights, expected)
    assert (episode.confidences[3:6] == 0.0).all()
    # A clean file weighs every frame 1.
    np.testing.assert_array_equal(read_episode(paths[1]).frame_weights,
                                  np.ones(EPISODE_LEN, np.float32))

    dataset = _load(root, images=False, pad_episode_end=False)
    first = dataset.episode_paths.index(paths[0])
    row0 = sum(EPISODE_LEN for _ in range(first))
    np.testing.assert_array_equal(dataset.frame_weights[row0:row0 + EPISODE_LEN], expected)
    batch = dataset.batch_at(0, len(dataset), seed=0)
    assert batch["action_weight"].shape == (len(dataset), CHUNK)
    assert batch["action_weight"].dtype == np.float32
    # Window t's actions are frames t+1 .. t+H: each one that is frame 3, 4 or 5 of that
    # episode weighs 0, and nothing else does.
    zeros = sum(1 for t in range(EPISODE_LEN - CHUNK) for k in range(CHUNK) if 3 <= t + 1 + k <= 5)
    assert int((batch["action_weight"] == 0.0).sum()) == zeros
    assert set(np.unique(batch["action_weight"])) <= {0.0, 1.0}


def _loss_inputs():
    key = jax.random.key(0)
    actions = jax.random.normal(jax.random.fold_in(key, 1), (4, 6, 10))
    mask = jnp.arange(10)[None, :] < jnp.array([[10], [7], [10], [3]])
    weights = jnp.asarray(np.random.default_rng(0).uniform(0.0, 1.0, (4, 6)), jnp.float32)

    def velocity_fn(x, t):
        del t
        return 0.7 * x + 0.1

    return velocity_fn, actions, mask, weights, jax.random.fold_in(key, 2)


@pytest.mark.parametrize("config", [
    FlowConfig(), FlowConfig(training_rtc=True, rtc_max_delay=2),
    FlowConfig(training_rtc=True, rtc_max_delay=2, rtc_prefix_loss_weight=0.3),
    FlowConfig(training_rtc=True, rtc_max_delay=2, rtc_hide_prefix_prob=0.5,
               rtc_error_weighting=True, rtc_error_weight_steps=3),
], ids=["plain", "rtc", "rtc_prefix_weight", "rtc_hidden_error_weighted"])
def test_all_ones_weight_gives_exactly_the_unweighted_loss(config):
    velocity_fn, actions, mask, _, key = _loss_inputs()
    ones = jnp.ones(actions.shape[:2], jnp.float32)
    # Everything as arguments, as in the train step (closed-over constants would let XLA
    # fold one program and not the other).
    plain = jax.jit(lambda a, m, k: flow.flow_matching_loss(velocity_fn, a, m, k, config))
    weighted = jax.jit(lambda a, m, k, w: flow.flow_matching_loss(velocity_fn, a, m, k, config,
                                                                   frame_weight=w))
    loss, metrics = plain(actions, mask, key)
    loss_w, metrics_w = weighted(actions, mask, key, ones)
    assert np.asarray(loss).tobytes() == np.asarray(loss_w).tobytes()
    for name in metrics:
        np.testing.assert_array_equal(np.asarray(metrics[name]), np.asarray(metrics_w[name]))


def test_zero_weight_removes_a_frame_like_a_mask():
    velocity_fn, actions, mask, weights, key = _loss_inputs()
    config = FlowConfig()
    keep = jnp.ones(actions.shape[:2]).at[:, 2].set(0.0)
    loss_w, _ = flow.flow_matching_loss(velocity_fn, actions, mask, key, config, frame_weight=keep)
    # The same loss by hand: squared error over real elements of the kept tokens only.
    noise, flow_time = flow.draw_flow_inputs(key, actions, config)
    x_tau = flow.interpolate(noise, actions, flow_time)
    error = velocity_fn(x_tau, flow_time) - flow.target_velocity(noise, actions)
    real = np.broadcast_to(np.asarray(mask)[:, None, :], actions.shape).copy()
    real[:, 2, :] = False
    expected = np.sum(np.square(np.asarray(error))[real]) / real.sum()
    np.testing.assert_allclose(float(loss_w), expected, rtol=1e-5)
    # Fractional weights: the weighted mean, not clamped at a denominator of 1.
    loss_f, _ = flow.flow_matching_loss(velocity_fn, actions, mask, key, config,
                                        frame_weight=weights)
    w = np.where(np.asarray(mask)[:, None, :], np.asarray(weights)[:, :, None], 0.0)
    expected_f = np.sum(w * np.square(np.asarray(error))) / w.sum()
    np.testing.assert_allclose(float(loss_f), expected_f, rtol=1e-5)
    with pytest.raises(ValueError, match="frame_weight"):
        flow.flow_matching_loss(velocity_fn, actions, mask, key, config,
                                frame_weight=jnp.ones((4, 5)))


def test_model_loss_of_a_loader_batch_is_unchanged_by_its_all_ones_weight(clean_root):
    """A clean dataset's batch carries action_weight all 1: System-1's loss (the debug model)
    is bit for bit the loss of the same batch without the key."""
    root, _ = clean_root
    config = get_train_config("debug")
    data = dataclasses.replace(config.data, source="egodex", path=root)
    dataset = ChunkDataset.from_config(data, root, feature_source_for(config))
    batch = {k: jnp.asarray(v) for k, v in dataset.batch_at(0, 4, seed=0).items()}
    assert (np.asarray(batch["action_weight"]) == 1.0).all()
    expert = ActionExpert(config.model, config.flow)
    params = expert.init(jax.random.key(0), data.chunk_len, data.num_context_tokens)
    loss = exact_jit(expert.loss)
    without = {k: v for k, v in batch.items() if k != ACTION_WEIGHT_KEY}
    key = jax.random.key(1)
    assert np.asarray(loss(params, batch, key)[0]).tobytes() == np.asarray(
        loss(params, without, key)[0]).tobytes()
