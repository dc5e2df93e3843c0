"""`make features`: System-2 features of every frame of a dataset, computed once and stored
beside it (`psi0_jax.data.feature_cache` describes the layout), so that System-1 trains on them
(`--data.feature-cache require`) without running the VLM every batch or decoding the video.

    python -m psi0_jax.system2.feature_cache --data.path DATASET [--system2.* flags]

Pass the same `--system2.*` flags as the training run: they decide the fingerprint, and a
training run refuses a cache of another one, naming the field. The frames are read by the
loader's own reader at System-2's image size, each is encoded with its episode's instruction by
the source's `encode` in fixed-size batches (the last one padded, so it compiles once), and
the result is cast exactly as the training path casts it (float32), then stored in `dtype`.

Storage dtype: float16 by default. The VLM runs in bf16, so its hidden states carry 8 bits of
mantissa before the float32 projection to System-1's width; float16 keeps 11, a relative
rounding of at most 2^-11 (~4.9e-4) on each stored value, at half float32's disk and read
traffic. `--dtype float32` stores the training path's values as they are: bit-identical to
a live encode at the same batch size. At another batch size the live path itself differs by
up to ~3e-4 relative (XLA's bf16 kernels round differently; measured on CPU with the tiny
preset), the same order as float16's rounding, which is why float16 is the default.

Re-running is cheap: a complete cache of the same fingerprint whose dataset check passes is
left alone ("up to date"); a half-written one (a killed build), a damaged one or one of an
older version of the dataset is rebuilt; `--overwrite` rebuilds regardless.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import time
from collections.abc import Iterator, Sequence
from typing import Any

import jax
import numpy as np
import tyro

from psi0_jax.configs.base import check, check_choice, to_dict
from psi0_jax.configs.system1 import IMAGE_SOURCES, DataConfig
from psi0_jax.configs.system2_source import System2Config
from psi0_jax.data import feature_cache as store
from psi0_jax.data.loader import read_recordings
from psi0_jax.runs.cli import run_main, use_compilation_cache
from psi0_jax.system2.features import Params, System2Features, params_fingerprint
from psi0_jax.system2.sources import make_system2


@dataclasses.dataclass(frozen=True)
class FeatureCacheConfig:
    """What `make features` encodes, with which System-2, and how it stores the result."""

    # The dataset (data.path, data.source, data.action_layout); frames are read at System-2's
    # image size whatever data.image_height/width say, since that is what the VLM takes.
    data: DataConfig = DataConfig(source="lerobot", action_layout="g1_36",
                                  feature_source="qwen3_vl", images=True)
    # The frozen System-2: the same flags as the training run's, or its cache is refused there.
    system2: System2Config = System2Config(source="qwen3_vl")
    batch_size: int = 16  # frames per System-2 call
    dtype: str = "float16"  # stored token dtype: "float16" (half the bytes) or "float32"
    overwrite: bool = False  # rebuild even a complete, matching cache

    def validate(self) -> None:
        self.data.validate("data")
        self.system2.validate("system2")
        check(bool(self.data.path), "data.path", "must name the dataset to cache features of")
        check(self.data.source in IMAGE_SOURCES, "data.source",
              f"needs a dataset with camera frames (one of {IMAGE_SOURCES}), got "
              f"{self.data.source!r}")
        check(self.system2.source == "qwen3_vl", "system2.source",
              f"only the VLM's features are cached (the text stand-in costs nothing), got "
              f"{self.system2.source!r}")
        check(self.batch_size > 0, "batch_size", f"must be positive, got {self.batch_size}")
        check_choice(self.dtype, store.CACHE_DTYPES, "dtype")


def system2_fingerprint(source: System2Features, config: System2Config,
                        weights_fingerprint: str) -> dict[str, Any]:
    """Everything that decides a frame's features besides the frame and its instruction. Keys
    name the config field a user changes (weights: preset, seed or model_dir)."""
    digest = lambda text: hashlib.blake2b(text.encode(), digest_size=16).hexdigest()  # noqa: E731
    return {
        "system2.weights": weights_fingerprint,  # includes the width projection
        "system2.layer": config.layer,
        "system2.image_height": config.image_height,
        "system2.image_width": config.image_width,
        "system2.text_buckets": list(config.text_buckets),
        "system2.feature_dim": source.feature_dim,
        "prompt_template": digest(getattr(source, "chat_template", "")),
        "tokenizer": digest(source.tokenizer.to_str()) if hasattr(source, "tokenizer") else "",
        "image_processor": repr(getattr(source, "image_config", None)),
    }


def dataset_config(config: FeatureCacheConfig) -> DataConfig:
    """The reader's config: frames at System-2's size."""
    return dataclasses.replace(config.data, images=True, image_height=config.system2.image_height,
                               image_width=config.system2.image_width)


def encode_frames(source: System2Features, params: Params, images: np.ndarray,
                  token_ids: np.ndarray, batch_size: int
                  ) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """(first row, float32 tokens [R, N, D], mask [R, N]) of frames [F, H, W, 3] with their
    prompt ids [F, L], batch by batch (the last padded by repeating its final row, so the
    encoder compiles once)."""
    encode = jax.jit(lambda p, x, t: tuple(source.encode(p, x, t)))
    count = images.shape[0]
    for begin in range(0, count, batch_size):
        rows = np.minimum(np.arange(begin, begin + batch_size), count - 1)
        tokens, mask = jax.device_get(encode(params, images[rows], token_ids[rows]))
        end = min(begin + batch_size, count)
        # The training path casts to float32 the same way (vision_context.encode_batch).
        yield begin, np.asarray(tokens, np.float32)[: end - begin], np.asarray(mask)[: end - begin]


@dataclasses.dataclass(frozen=True)
class BuildResult:
    folder: str  # the cache folder
    key: str
    num_frames: int
    built: bool  # False: an up-to-date cache was already there


def build_feature_cache(config: FeatureCacheConfig, log=print) -> BuildResult:
    config.validate()
    root = config.data.path
    source = make_system2(config.system2)
    params = source.init_params()
    fingerprint = system2_fingerprint(source, config.system2, params_fingerprint(params))
    key = store.cache_key(fingerprint)
    rebuild = store.rebuild_command(root, config.system2, config.data.source,
                                    config.data.action_layout)
    data = dataset_config(config)
    # Lengths and instructions first (no video decoded), to tell whether a cache is up to date.
    summary = _summary(root, read_recordings(dataclasses.replace(data, images=False), root))
    if not config.overwrite and os.path.isdir(store.cache_path(root, key)):
        try:
            cached = store.find_cache(root, fingerprint, rebuild)
            cached.frame_context(summary)
            if cached.manifest.get("dtype") == config.dtype:
                log(f"[psi0_jax] feature cache up to date: {cached.folder}")
                return BuildResult(cached.folder, key, sum(summary.frame_counts), False)
        except store.FeatureCacheError as error:
            log(f"[psi0_jax] rebuilding the feature cache: {error}")
    if os.path.isdir(store.staging_path(root, key)):
        log(f"[psi0_jax] deleting a half-written feature cache: {store.staging_path(root, key)}")
    staging = store.begin_staging(root, key)

    episodes = read_recordings(data, root)
    table = tuple(dict.fromkeys(e.instruction for e in episodes))
    prompt_ids = np.asarray(source.tokenize(table), np.int32)
    images = np.concatenate([e.images for e in episodes])
    rows = np.concatenate([np.full(e.num_frames, table.index(e.instruction)) for e in episodes])
    start = time.perf_counter()
    offsets = np.cumsum([0] + [e.num_frames for e in episodes])
    writers = [store.EpisodeWriter(staging, index, episode.num_frames,
                                   (source.num_tokens, source.feature_dim), config.dtype)
               for index, episode in enumerate(episodes)]
    for begin, tokens, mask in encode_frames(source, params, images, prompt_ids[rows],
                                             config.batch_size):
        # A batch may straddle episodes: each writer takes its own rows.
        for index in range(np.searchsorted(offsets, begin, "right") - 1, len(episodes)):
            lo, hi = max(begin, offsets[index]), min(begin + len(tokens), offsets[index + 1])
            if lo >= hi:
                break
            writers[index].write(int(lo - offsets[index]), tokens[lo - begin : hi - begin],
                                 mask[lo - begin : hi - begin])
    files = [writer.close() for writer in writers]
    offset = int(offsets[-1])
    manifest = {
        "format": store.FORMAT_VERSION,
        "key": key,
        "fingerprint": fingerprint,
        "system2": to_dict(config.system2),  # how to rebuild the same weights
        "source": source.name,
        "dtype": config.dtype,
        "token_shape": [source.num_tokens, source.feature_dim],
        "dataset": summary.to_json_dict(),
        "files": files,
    }
    folder = store.commit_staging(staging, manifest)
    seconds = time.perf_counter() - start
    log(f"[psi0_jax] feature cache written: {folder} ({offset} frames of {len(episodes)} "
        f"episodes, {seconds:.1f} s, {offset / max(seconds, 1e-9):.1f} frames/s)")
    return BuildResult(folder, key, offset, True)


def _summary(root: str, episodes: Sequence[Any]) -> store.DatasetSummary:
    return store.summarize_dataset(root, [e.path for e in episodes],
                                   [e.num_frames for e in episodes],
                                   [e.instruction for e in episodes])


def main(argv: list[str] | None = None) -> BuildResult:
    config = tyro.cli(FeatureCacheConfig, args=argv, prog="python -m psi0_jax.system2.feature_cache",
                      description=__doc__.split("\n\n")[0])
    use_compilation_cache()
    return build_feature_cache(config)


if __name__ == "__main__":
    run_main(main)
