"""`make features`: the System-2 feature cache of a tiny LeRobot dataset with a camera column
(the tiny preset, random weights): its manifest, training batches read from it equal to the
live-encoded ones, the refusals naming the field, and the rebuild after a killed build."""

from __future__ import annotations

import dataclasses
import gc
import json
import math
import os
import re
import shutil
import weakref

import jax
import numpy as np
import pytest

from psi0_jax.configs.base import ConfigError
from psi0_jax.data import feature_cache as store
from psi0_jax.system1 import trainer, vision_context
from psi0_jax.system1.vision_context import build_frozen_system2, encode_batch, load_system2
from psi0_jax.system2 import feature_cache
from tests.system1.test_vision_context import LENGTHS, SIZE, vlm_config, write_dataset


def cli_args(config, *extra: str) -> list[str]:
    """The make features flags of a training config's System-2."""
    system2 = config.system2
    return ["--data.path", config.data.path, "--system2.image-height", str(system2.image_height),
            "--system2.image-width", str(system2.image_width), "--system2.text-buckets",
            *map(str, system2.text_buckets), "--system2.feature-dim", str(system2.feature_dim),
            "--system2.seed", str(system2.seed), "--batch-size", "4", *extra]


def cached(config, mode: str = "require"):
    return dataclasses.replace(config, data=dataclasses.replace(config.data, feature_cache=mode))


def cached_unrounded(config, tmp_path, build_args):
    """`config` on a copy of its dataset (without its caches) cached with --dtype float32 by
    `make features` with `build_args(config, *extra)`."""
    path = shutil.copytree(config.data.path, tmp_path / "data",
                           ignore=shutil.ignore_patterns(store.FEATURES_DIR))
    config = dataclasses.replace(config, data=dataclasses.replace(config.data, path=str(path)))
    feature_cache.main(build_args(config, "--dtype", "float32"))
    return config


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fcache")
    config = vlm_config(write_dataset(tmp / "data", images=True), str(tmp / "run"))
    result = feature_cache.main(cli_args(config))  # the CLI, as make features runs it
    return config, result


def test_cli_writes_the_manifest_and_episode_arrays(built):
    config, result = built
    assert result.built and result.num_frames == sum(LENGTHS)
    assert result.folder == store.cache_path(config.data.path, result.key)
    assert not os.path.exists(store.staging_path(config.data.path, result.key))
    manifest = json.loads(open(os.path.join(result.folder, store.MANIFEST_NAME)).read())
    frozen = load_system2(config.system2)
    fingerprint = manifest["fingerprint"]
    assert fingerprint["system2.weights"] == frozen.fingerprint
    assert fingerprint["system2.layer"] == -1
    assert (fingerprint["system2.image_height"], fingerprint["system2.image_width"]) == (SIZE, SIZE)
    assert fingerprint["system2.text_buckets"] == [96]
    assert fingerprint["system2.feature_dim"] == config.model.context_dim
    assert {"prompt_template", "tokenizer", "image_processor"} <= set(fingerprint)
    assert manifest["key"] == result.key == store.cache_key(fingerprint)
    assert manifest["system2"]["preset"] == "tiny" and manifest["system2"]["model_dir"] == ""
    assert manifest["dtype"] == "float16" and manifest["token_shape"] == [96, config.model.context_dim]
    assert manifest["dataset"]["num_episodes"] == 2
    assert manifest["dataset"]["frame_counts"] == list(LENGTHS)
    for entry, frames in zip(manifest["files"], LENGTHS, strict=True):
        tokens = np.load(os.path.join(result.folder, entry["tokens"]))
        mask = np.load(os.path.join(result.folder, entry["mask"]))
        assert tokens.shape == (frames, 96, config.model.context_dim) and tokens.dtype == np.float16
        assert mask.shape == (frames, 96) and mask.dtype == bool and mask.any(axis=1).all()


def test_a_second_run_is_up_to_date(built, capsys):
    config, result = built
    again = feature_cache.main(cli_args(config))
    assert not again.built and again.key == result.key
    assert "up to date" in capsys.readouterr().out


def live_and_cached_batches(config, run_dir):
    live = trainer.build_dataset(config, run_dir)
    batch = live.batch_at(0, 4, seed=0)
    frozen = build_frozen_system2(config.system2, live.instruction_table)
    encode = jax.jit(lambda p, t, b: encode_batch(frozen.source, p, t, b))
    encoded = encode(frozen.params, frozen.token_ids, batch)
    from_cache = trainer.build_dataset(cached(config), run_dir, system2=load_system2(config.system2))
    assert from_cache.frame_context is not None and from_cache.image_frames is None
    # Every frame, too (the build's batches straddle episodes), live in batches of the same size
    # 4: XLA's bf16 kernels round differently at other batch sizes (up to ~3e-4 relative on
    # CPU), live or cached alike.
    count = sum(LENGTHS)
    frame_instruction = live.episode_instruction[np.repeat(np.arange(len(LENGTHS)), LENGTHS)]
    every = []
    for begin in range(0, count, 4):
        rows = np.minimum(np.arange(begin, begin + 4), count - 1)
        every.append(jax.device_get(encode(frozen.params, frozen.token_ids, {
            "images": live.image_frames[rows], "instruction_ids": frame_instruction[rows]})))
    every_live = {key: np.concatenate([e[key] for e in every])[:count]
                  for key in ("context_tokens", "context_mask")}
    stored = from_cache.frame_context.gather(np.arange(count))
    assert stored.positions is None  # the VLM's tokens have none
    return (jax.device_get(encoded), from_cache.batch_at(0, 4, seed=0),
            (every_live, {"context_tokens": stored.tokens, "context_mask": stored.mask}))


@pytest.mark.parametrize("dtype", ["float16", "float32"])
def test_cached_context_equals_the_live_encoders(built, tmp_path, dtype):
    config, _ = built
    if dtype == "float32":
        config = cached_unrounded(config, tmp_path, cli_args)
    live, from_cache, (every_live, every_cached) = live_and_cached_batches(
        config, str(tmp_path / "run"))
    assert set(from_cache) == set(live)
    for key in ("proprio", "actions", "action_mask"):
        np.testing.assert_array_equal(from_cache[key], live[key])
    assert from_cache["context_tokens"].dtype == np.float32
    # float16 rounds each value by at most 2^-11 relative; float32 differs at most in the last
    # bits a batch of another size may change in XLA's kernels (none on this CPU).
    rtol = 2.0**-11 if dtype == "float16" else 1e-6
    for cached_batch, live_batch in ((from_cache, live), (every_cached, every_live)):
        np.testing.assert_array_equal(cached_batch["context_mask"], live_batch["context_mask"])
        np.testing.assert_allclose(cached_batch["context_tokens"], live_batch["context_tokens"],
                                   rtol=rtol, atol=1e-6)


def test_training_reads_the_cache_without_running_system2(built, tmp_path, monkeypatch):
    config, _ = built
    def refuse(*args, **kwargs):
        raise AssertionError("System-2 ran although the cache was required")
    monkeypatch.setattr(trainer, "make_batch_encoder", refuse)
    result = trainer.train(dataclasses.replace(cached(config), run_dir=str(tmp_path / "run")))
    assert math.isfinite(result.final_loss)
    from psi0_jax.runs import checkpoints  # noqa: PLC0415
    assets = checkpoints.Checkpointer(result.checkpoint_dir, read_only=True).restore_assets()
    assert assets["feature_source"]["fingerprint"] == load_system2(config.system2).fingerprint


@pytest.mark.parametrize(("field", "value", "named"), [
    ("layer", 0, "system2.layer"), ("seed", 4, "system2.weights"),
    ("image_height", 64, "system2.image_height")])
def test_another_system2s_cache_is_refused_naming_the_field(built, tmp_path, field, value, named):
    config, _ = built
    system2 = dataclasses.replace(config.system2, **{field: value})
    frozen = load_system2(system2)
    data = cached(config).data
    pattern = rf"data\.feature_cache.*{re.escape(named)}.*make features DATA={config.data.path}"
    with pytest.raises(store.FeatureCacheError, match=pattern):
        vision_context.open_feature_cache(data, config.data.path, frozen)
    # auto: the run encodes live instead, saying why
    messages = []
    auto = dataclasses.replace(data, feature_cache="auto")
    assert vision_context.open_feature_cache(auto, config.data.path, frozen, messages.append) is None
    assert named in messages[0]


def test_rebuild_command_builds_the_fingerprint_asked_for(built):
    config, _ = built
    command = store.rebuild_command(config.data.path, dataclasses.replace(config.system2, layer=0))
    assert command.startswith(f"make features DATA={config.data.path} ARGS=\"")
    args = command.split('ARGS="')[1].rstrip('"').split()
    assert ["--system2.layer", "0"] == args[args.index("--system2.layer"):][:2]
    assert args[args.index("--system2.text-buckets") + 1] == "96"


def test_a_killed_build_is_rebuilt(tmp_path):
    config = vlm_config(write_dataset(tmp_path / "data", images=True), str(tmp_path / "run"))
    frozen = load_system2(config.system2)
    fingerprint = feature_cache.system2_fingerprint(frozen.source, frozen.config,
                                                    frozen.fingerprint)
    key = store.cache_key(fingerprint)
    # A build killed while writing its first episode: the staging folder with a truncated file.
    staging = store.begin_staging(config.data.path, key)
    tokens_name, _ = store.episode_files(0)
    with open(os.path.join(staging, tokens_name), "wb") as f:
        np.save(f, np.zeros((LENGTHS[0], 96, 64), np.float16))
    with open(os.path.join(staging, tokens_name), "r+b") as f:
        f.truncate(1000)
    with pytest.raises(store.FeatureCacheError, match=r"killed half-way.*make features"):
        vision_context.open_feature_cache(cached(config).data, config.data.path, frozen)

    result = feature_cache.main(cli_args(config))
    assert result.built and not os.path.exists(staging)
    dataset = trainer.build_dataset(cached(config), str(tmp_path / "run"), system2=frozen)
    assert dataset.frame_context.num_frames == sum(LENGTHS)

    # A damaged complete cache (a file cut short afterwards): training names the file, and
    # the next build replaces it without --overwrite.
    damaged = os.path.join(result.folder, tokens_name)
    with open(damaged, "r+b") as f:
        f.truncate(1000)
    with pytest.raises(store.FeatureCacheError, match=rf"{tokens_name}: unreadable or truncated"):
        trainer.build_dataset(cached(config), str(tmp_path / "run"), system2=frozen)
    again = feature_cache.main(cli_args(config))
    assert again.built
    trainer.build_dataset(cached(config), str(tmp_path / "run"), system2=frozen)


def test_a_changed_dataset_is_refused(built, tmp_path):
    config, result = built
    path = shutil.copytree(config.data.path, tmp_path / "data")
    manifest_path = os.path.join(path, store.FEATURES_DIR, result.key, store.MANIFEST_NAME)
    manifest = json.loads(open(manifest_path).read())
    manifest["dataset"]["frame_counts"][1] += 1
    with open(manifest_path, "w") as f:
        json.dump(manifest, f)
    moved = dataclasses.replace(config, data=dataclasses.replace(cached(config).data,
                                                                 path=str(path)))
    with pytest.raises(store.FeatureCacheError, match=r"another version of the dataset.*frame_counts"):
        trainer.build_dataset(moved, str(tmp_path / "run"), system2=load_system2(config.system2))


def test_config_checks_name_the_field(tmp_path):
    config = vlm_config("data/x", str(tmp_path / "run"))
    for mode, source in (("sometimes", "qwen3_vl"), ("require", "text_projection")):
        data = dataclasses.replace(config.data, feature_cache=mode, feature_source=source,
                                   images=source == "qwen3_vl")
        with pytest.raises(ConfigError, match=r"data\.feature_cache"):
            data.validate()
    bad = {"batch_size": {"batch_size": 0}, "dtype": {"dtype": "int8"},
           "data.path": {"data": dataclasses.replace(feature_cache.FeatureCacheConfig().data)},
           "system2.source": {"data": dataclasses.replace(config.data, path="x"),
                              "system2": dataclasses.replace(config.system2,
                                                             source="text_projection")}}
    for field, changes in bad.items():
        base = feature_cache.FeatureCacheConfig(data=dataclasses.replace(config.data, path="x"))
        with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
            dataclasses.replace(base, **changes).validate()


def test_a_build_interrupted_in_its_second_episode_leaves_only_staging(tmp_path, monkeypatch):
    config = vlm_config(write_dataset(tmp_path / "data", images=True), str(tmp_path / "run"))
    write = store.EpisodeWriter.write

    def killed_in_episode_1(writer, *args):
        if writer.index == 1:
            raise KeyboardInterrupt  # what a Ctrl-C while the second episode encodes raises
        return write(writer, *args)

    monkeypatch.setattr(store.EpisodeWriter, "write", killed_in_episode_1)
    with pytest.raises(KeyboardInterrupt):
        feature_cache.main(cli_args(config))
    monkeypatch.setattr(store.EpisodeWriter, "write", write)
    leftovers = os.listdir(os.path.join(config.data.path, store.FEATURES_DIR))
    assert len(leftovers) == 1 and leftovers[0].endswith(store.STAGING_SUFFIX)
    frozen = load_system2(config.system2)
    with pytest.raises(store.FeatureCacheError, match="killed half-way"):
        trainer.build_dataset(cached(config), str(tmp_path / "run"), system2=frozen)
    result = feature_cache.main(cli_args(config))
    assert os.listdir(os.path.join(config.data.path, store.FEATURES_DIR)) == [result.key]
    assert trainer.build_dataset(cached(config), str(tmp_path / "run"),
                                 system2=frozen).frame_context.num_frames == sum(LENGTHS)


def test_a_build_holds_one_episode_of_frames(tmp_path, monkeypatch):
    # Each episode's frames must be gone before the reader decodes the next one: a build that
    # gathered the dataset's frames first (or kept a list of episodes) fails here.
    config = vlm_config(write_dataset(tmp_path / "data", images=True), str(tmp_path / "run"))
    read = feature_cache.iter_recordings
    frames: list[weakref.ref] = []
    alive_when_asked: list[int] = []

    def watched(data, root):
        episodes = read(data, root)
        while True:  # counted when the build asks, before the reader decodes the next
            gc.collect()
            alive_when_asked.append(sum(ref() is not None for ref in frames))
            recording = next(episodes, None)
            if recording is None:
                return
            frames.append(weakref.ref(recording.images))
            yield recording
            del recording

    monkeypatch.setattr(feature_cache, "iter_recordings", watched)
    result = feature_cache.main(cli_args(config))
    assert result.built and result.num_frames == sum(LENGTHS)
    assert alive_when_asked == [0] * (len(LENGTHS) + 1)
