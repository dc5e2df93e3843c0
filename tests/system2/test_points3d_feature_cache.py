"""`make features` for System-2 points3d, over a tiny LeRobot dataset with RGB and depth
columns: the stored tokens, masks and 3D positions equal to a live encode of the same frames,
training batches read from the cache equal to the live path's (model.rope_3d on and off), and
a cache of another points3d setting refused naming the field."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import shlex
import shutil

import jax
import numpy as np
import pytest

from psi0_jax.configs.base import ConfigError
from psi0_jax.data import feature_cache as store
from psi0_jax.data.loader import CONTEXT_POSITIONS_KEY, HAND_POSITIONS_KEY
from psi0_jax.system1 import trainer, vision_context
from psi0_jax.system1.vision_context import build_frozen_system2, encode_batch, load_system2
from psi0_jax.system2 import feature_cache
from tests.system1.test_points3d_context import LENGTHS, points_config, write_dataset
from tests.system2.test_feature_cache import cached, cached_unrounded

NUM_TOKENS = 12  # points_config: 4 word tokens + 8 points
BATCH = 4  # the build's batch size, and the live encoder's below
# float16 keeps 11 bits of mantissa: a stored token is within half a step, 2^-11 relative, of
# the float32 one; below float16's smallest normal (2^-14) its steps are absolute, 2^-24, so
# half of one bounds the rounding there.
FLOAT16_RTOL, FLOAT16_ATOL = 2.0**-11, 2.0**-25


def build_flags(config, *extra: str) -> list[str]:
    """The flags of the `make features` command a training run prints for its System-2, so
    the build below is the one a user is told to run."""
    command = shlex.split(store.rebuild_command(config.data.path, config.system2))
    assert command[:2] == ["make", "features"] and command[2] == f"DATA={config.data.path}"
    return ["--data.path", config.data.path, *shlex.split(command[3].removeprefix("ARGS=")),
            "--batch-size", str(BATCH), *extra]


def with_rope_3d(config, rope_3d: bool = True):
    return dataclasses.replace(config, model=dataclasses.replace(config.model, rope_3d=rope_3d))


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("p3cache")
    config = points_config(write_dataset(tmp / "data", depth=True), str(tmp / "run"))
    return config, feature_cache.main(build_flags(config))


def test_the_build_stores_tokens_masks_and_positions(built):
    config, result = built
    assert result.built and result.num_frames == sum(LENGTHS)
    manifest = json.loads(open(os.path.join(result.folder, store.MANIFEST_NAME)).read())
    fingerprint = manifest["fingerprint"]
    assert fingerprint["system2.source"] == "points3d"
    assert fingerprint["system2.weights"] == load_system2(config.system2).fingerprint
    for name in feature_cache.POINTS3D_FIELDS:
        assert fingerprint[f"system2.{name}"] == getattr(config.system2, name), name
    assert manifest["source"] == "points3d" and manifest["token_shape"] == [
        NUM_TOKENS, config.model.context_dim]
    for entry, frames in zip(manifest["files"], LENGTHS, strict=True):
        tokens = np.load(os.path.join(result.folder, entry["tokens"]))
        mask = np.load(os.path.join(result.folder, entry["mask"]))
        positions = np.load(os.path.join(result.folder, entry["positions"]))
        assert tokens.shape == (frames, NUM_TOKENS, config.model.context_dim)
        assert tokens.dtype == np.float16 and mask.dtype == bool
        assert positions.shape == (frames, NUM_TOKENS, 3) and positions.dtype == np.float32
        assert mask[:, 4:].all() and np.abs(positions[:, 4:]).max() > 0.1


def every_frame_live(config, run_dir):
    """Every frame of the dataset through the training path's encoder (with positions), in
    batches of the build's size, and the dataset it read."""
    live = trainer.build_dataset(config, run_dir)
    frozen = build_frozen_system2(config.system2, live.instruction_table)
    encode = jax.jit(lambda p, t, b: encode_batch(frozen.source, p, t, b, positions=True))
    count = sum(LENGTHS)
    frame_instruction = live.episode_instruction[np.repeat(np.arange(len(LENGTHS)), LENGTHS)]
    parts = []
    for begin in range(0, count, BATCH):
        rows = np.minimum(np.arange(begin, begin + BATCH), count - 1)
        parts.append(jax.device_get(encode(frozen.params, frozen.token_ids, {
            "images": live.image_frames[rows], "depth": live.depth_frames[rows],
            "instruction_ids": frame_instruction[rows]})))
    return {key: np.concatenate([p[key] for p in parts])[:count]
            for key in ("context_tokens", "context_mask", CONTEXT_POSITIONS_KEY)}


@pytest.mark.parametrize("dtype", ["float16", "float32"])
def test_the_cache_equals_a_live_encode_of_the_same_frames(built, tmp_path, dtype):
    config, _ = built
    if dtype == "float32":
        config = cached_unrounded(config, tmp_path, build_flags)
    live = every_frame_live(config, str(tmp_path / "run"))
    from_cache = trainer.build_dataset(with_rope_3d(cached(config)), str(tmp_path / "run"),
                                       system2=load_system2(config.system2))
    assert from_cache.image_frames is None and from_cache.depth_frames is None
    stored = from_cache.frame_context.gather(np.arange(sum(LENGTHS)))
    np.testing.assert_array_equal(stored.mask, live["context_mask"])
    # Positions are stored float32 whatever the tokens' dtype: the live values exactly.
    np.testing.assert_array_equal(stored.positions, live[CONTEXT_POSITIONS_KEY])
    if dtype == "float16":
        np.testing.assert_allclose(stored.tokens, live["context_tokens"], rtol=FLOAT16_RTOL,
                                   atol=FLOAT16_ATOL)
        assert not np.array_equal(stored.tokens, live["context_tokens"])  # it did round
    else:  # points3d runs in float32: the same values
        np.testing.assert_array_equal(stored.tokens, live["context_tokens"])


@pytest.mark.parametrize("rope_3d", [True, False])
def test_a_training_batch_from_the_cache_equals_the_live_one(built, tmp_path, rope_3d):
    config, _ = built
    config = with_rope_3d(config, rope_3d)
    run_dir = str(tmp_path / "run")
    live_dataset = trainer.build_dataset(config, run_dir)
    frozen = build_frozen_system2(config.system2, live_dataset.instruction_table)
    live = jax.device_get(jax.jit(
        lambda p, t, b: encode_batch(frozen.source, p, t, b, positions=rope_3d))(
        frozen.params, frozen.token_ids, live_dataset.batch_at(0, BATCH, seed=0)))
    from_cache = trainer.build_dataset(cached(config), run_dir,
                                       system2=load_system2(config.system2)
                                       ).batch_at(0, BATCH, seed=0)
    assert set(from_cache) == set(live)
    assert (CONTEXT_POSITIONS_KEY in live) == (HAND_POSITIONS_KEY in live) == rope_3d
    for key, value in live.items():
        assert from_cache[key].shape == value.shape and from_cache[key].dtype == value.dtype, key
        if key == "context_tokens":
            np.testing.assert_allclose(from_cache[key], value, rtol=FLOAT16_RTOL,
                                       atol=FLOAT16_ATOL)
        else:
            np.testing.assert_array_equal(from_cache[key], value, err_msg=key)


@pytest.mark.parametrize(("field", "value", "named"), [
    ("num_points", 6, "system2.num_points"), ("max_depth", 2.0, "system2.max_depth"),
    ("density_weight", 0.0, "system2.density_weight"), ("seed", 5, "system2.weights")])
def test_another_points3d_settings_cache_is_refused_naming_the_field(built, field, value,
                                                                      named):
    config, _ = built
    other = load_system2(dataclasses.replace(config.system2, **{field: value}))
    data = cached(config).data
    pattern = rf"data\.feature_cache.*{re.escape(named)}.*make features DATA={config.data.path}"
    with pytest.raises(store.FeatureCacheError, match=pattern):
        vision_context.open_feature_cache(data, config.data.path, other, positions=True)
    messages = []
    auto = dataclasses.replace(data, feature_cache="auto")
    assert vision_context.open_feature_cache(auto, config.data.path, other,
                                             messages.append) is None
    assert named in messages[0]
    # The command it prints builds the fingerprint asked for.
    assert f"--system2.{field.replace('_', '-')} {value}" in messages[0]


def test_a_cache_without_positions_is_refused_for_rope_3d(built, tmp_path):
    config, result = built
    path = shutil.copytree(config.data.path, tmp_path / "data")
    manifest_path = os.path.join(path, store.FEATURES_DIR, result.key, store.MANIFEST_NAME)
    manifest = json.loads(open(manifest_path).read())
    for entry in manifest["files"]:
        del entry["positions"]
    with open(manifest_path, "w") as f:
        json.dump(manifest, f)
    frozen = load_system2(config.system2)
    data = dataclasses.replace(cached(config).data, path=str(path))
    with pytest.raises(store.FeatureCacheError,
                       match=rf"{re.escape(manifest_path)}.*no 3D positions.*model\.rope_3d"):
        vision_context.open_feature_cache(data, str(path), frozen, positions=True)
    assert vision_context.open_feature_cache(data, str(path), frozen) is not None


def test_rope_3d_trains_from_the_cache_without_running_system2(built, tmp_path, monkeypatch):
    config, _ = built
    def refuse(*args, **kwargs):
        raise AssertionError("System-2 ran although the cache was required")
    monkeypatch.setattr(trainer, "make_batch_encoder", refuse)
    result = trainer.train(dataclasses.replace(with_rope_3d(cached(config)),
                                               run_dir=str(tmp_path / "run")))
    assert math.isfinite(result.final_loss)


def test_config_checks_name_the_field(built):
    config, _ = built
    cached(config).validate()  # the cache is a points3d training option now
    with_rope_3d(cached(config)).validate()
    base = feature_cache.FeatureCacheConfig(data=dataclasses.replace(config.data, path="x"),
                                            system2=config.system2)
    base.validate()
    egodex = dataclasses.replace(base, data=dataclasses.replace(
        base.data, source="egodex", action_layout="egodex48", depth=False))
    with pytest.raises(ConfigError, match=r"data\.source.*points3d.*depth"):
        egodex.validate()
    # The reader is given depth whatever data.depth says: points3d reads it.
    without = dataclasses.replace(base, data=dataclasses.replace(base.data, depth=False))
    assert feature_cache.dataset_config(without).depth


def test_a_dataset_without_depth_is_refused_naming_the_column(tmp_path):
    path = write_dataset(tmp_path / "flat", depth=False)
    config = points_config(path, str(tmp_path / "run"))
    with pytest.raises(ConfigError, match=rf"{path}.*head_depth.*points3d.*"
                                          r"make demos ARGS=\"--camera --depth\""):
        feature_cache.main(build_flags(config))
    # Refused before anything is written: no staging folder for training to call a killed build.
    assert not os.path.exists(os.path.join(path, store.FEATURES_DIR))
