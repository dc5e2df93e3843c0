"""`make features`: System-2 features of every frame of a dataset, computed once and stored
beside it (`psi0_jax.data.feature_cache` describes the layout), so that System-1 trains on them
(`--data.feature-cache require`) without running System-2 every batch or decoding the video.

    python -m psi0_jax.system2.feature_cache --data.path DATASET [--system2.* flags]

Two System-2 sources are cached: `qwen3_vl` (the default) and `points3d`
(`--system2.source points3d`, whose point sampling would otherwise decode depth video and run
farthest-point sampling every batch). Pass the same `--system2.*` flags as the training run:
they decide the fingerprint, and a training run refuses a cache of another one, naming the
field. The frames are read by the loader's own reader at System-2's image size, with their
depth for a source that reads it (points3d; the dataset must record the head camera's depth),
an episode at a time (`iter_recordings`: the build holds one episode's frames and one batch,
never the dataset's). Each is encoded with its episode's instruction by
`features.encode_context`, the function the training path encodes with, in fixed-size batches
that straddle episodes (the last one padded, so it compiles once), and the result is cast
exactly as the training path casts it (float32), then stored in `dtype`. points3d's tokens are
stored with each token's 3D position (float32 whatever `dtype`), which a System-1 with
`model.rope_3d` reads.

Storage dtype: float16 by default. The VLM runs in bf16, so its hidden states carry 8 bits of
mantissa before the float32 projection to System-1's width; float16 keeps 11, a relative
rounding of at most 2^-11 (~4.9e-4) on each stored value, at half float32's disk and read
traffic. `--dtype float32` stores the training path's values as they are: bit-identical to
a live encode at the same batch size. At another batch size the live path itself differs by
up to ~3e-4 relative (XLA's bf16 kernels round differently; measured on CPU with the tiny
preset), the same order as float16's rounding, which is why float16 is the default.
points3d runs in float32 throughout, so its live tokens are exact and float16 is then the
only rounding (2^-11 relative, on unit-RMS tokens); its positions are stored unrounded.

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
from typing import Any, NamedTuple

import jax
import numpy as np
import tyro
from jaxtyping import Bool, Float

from psi0_jax.configs.base import check, check_choice, to_dict
from psi0_jax.configs.system1 import CACHED_FEATURE_SOURCES, IMAGE_SOURCES, DataConfig
from psi0_jax.configs.system2_source import System2Config
from psi0_jax.data import feature_cache as store
from psi0_jax.data.loader import check_camera_columns, iter_recordings, read_recordings
from psi0_jax.runs.cli import run_main, use_compilation_cache
from psi0_jax.system2.features import (
    Params,
    System2Features,
    encode_context,
    params_fingerprint,
    source_gives_positions,
)
from psi0_jax.system2.sources import make_system2

# The System2Config fields a points3d source is built from (`sources._points3d`), each
# fingerprinted under its own name so a refusal names it; the seed is in the weights'
# fingerprint, which it decides.
POINTS3D_FIELDS = ("image_height", "image_width", "feature_dim", "num_tokens", "num_points",
                   "max_depth", "num_candidates", "density_neighbours", "density_weight",
                   "fourier_bands", "fourier_scale")


@dataclasses.dataclass(frozen=True)
class FeatureCacheConfig:
    """What `make features` encodes, with which System-2, and how it stores the result."""

    # The dataset (data.path, data.source, data.action_layout); frames are read at System-2's
    # image size, with depth exactly when System-2 reads it, whatever data.image_height/width
    # and data.depth say, since that is what System-2 takes.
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
        check(self.system2.source in CACHED_FEATURE_SOURCES, "system2.source",
              f"only the features of {' and '.join(CACHED_FEATURE_SOURCES)} are cached (the "
              f"text stand-in costs nothing), got {self.system2.source!r}")
        check(self.system2.source != "points3d" or self.data.source == "lerobot", "data.source",
              f"system2.source='points3d' reads the head camera's depth, which only a LeRobot "
              f"dataset records (make demos ARGS=\"--camera --depth\"), got "
              f"{self.data.source!r}")
        check(self.batch_size > 0, "batch_size", f"must be positive, got {self.batch_size}")
        check_choice(self.dtype, store.CACHE_DTYPES, "dtype")


def system2_fingerprint(source: System2Features, config: System2Config,
                        weights_fingerprint: str) -> dict[str, Any]:
    """Everything that decides a frame's features besides the frame and its instruction. Keys
    name the config field a user changes (weights: preset, seed or model_dir)."""
    if config.source == "points3d":
        return points3d_fingerprint(source, config, weights_fingerprint)
    digest = lambda text: hashlib.blake2b(text.encode(), digest_size=16).hexdigest()  # noqa: E731
    return {
        "system2.source": config.source,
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


def points3d_fingerprint(source: System2Features, config: System2Config,
                         weights_fingerprint: str) -> dict[str, Any]:
    """`system2_fingerprint` of a points3d source: its config fields (POINTS3D_FIELDS), its
    weights, and what is fixed in code but decides its points (the camera mount, the frame
    the points are in; the word hash's table size). JSON types throughout (lists, not
    tuples), so the manifest's copy compares equal."""
    mount = source.mount
    return {
        "system2.source": config.source,
        "system2.weights": weights_fingerprint,
        **{f"system2.{name}": getattr(config, name) for name in POINTS3D_FIELDS},
        "camera_mount": {"rotation": [list(row) for row in mount.rotation],
                         "position": list(mount.position), "fovy": mount.fovy},
        "word_buckets": source.word_buckets,
    }


def dataset_config(config: FeatureCacheConfig) -> DataConfig:
    """The reader's config: frames at System-2's size, with depth for a source that reads it
    (and data.feature_source naming it, so a dataset without the column is refused saying
    why)."""
    return dataclasses.replace(config.data, images=True, image_height=config.system2.image_height,
                               image_width=config.system2.image_width,
                               depth=config.system2.source == "points3d",
                               feature_source=config.system2.source)


class EncodedRows(NamedTuple):
    """A batch of encoded frames, cast as the training path casts them."""

    begin: int  # dataset row of the first
    tokens: Float[np.ndarray, "R N D"]  # float32
    mask: Bool[np.ndarray, "R N"]
    positions: Float[np.ndarray, "R N 3"] | None  # float32, for a source that gives them


class FrameBatcher:
    """Frames arriving an episode at a time, encoded in batches of exactly `batch_size` that
    straddle episodes as the frames come (so a cache equals a live encode at that batch size,
    however the frames were split), the last one padded by repeating its final row. Holds
    fewer than `batch_size` frames between calls. A source that gives its tokens' positions
    (points3d) is encoded with them, whatever System-1 later makes of them."""

    def __init__(self, source: System2Features, params: Params, batch_size: int):
        self.positions = source_gives_positions(source)
        self._encode = jax.jit(lambda p, x, t, d: encode_context(source, p, x, t, d,
                                                                 self.positions))
        self.params = params
        self.batch_size = batch_size
        # Frames not yet encoded, row-aligned: images, token_ids and (with depth) depth.
        self._held: dict[str, np.ndarray] = {}
        self.begin = 0  # dataset row of the first frame held

    def add(self, images: np.ndarray, token_ids: np.ndarray, depth: np.ndarray | None = None
            ) -> Iterator[EncodedRows]:
        """Every full batch the new frames complete."""
        frames = {"images": images, "token_ids": token_ids}
        if depth is not None:
            frames["depth"] = depth
        if self._held:
            frames = {name: np.concatenate([self._held[name], rows])
                      for name, rows in frames.items()}
        count = len(frames["images"])
        full = count - count % self.batch_size
        for start in range(0, full, self.batch_size):
            yield self._batch({name: rows[start : start + self.batch_size]
                               for name, rows in frames.items()})
        # Copies: a view would keep the whole episode's frames alive until the next call.
        self._held = {name: rows[full:].copy() for name, rows in frames.items()}

    def flush(self) -> Iterator[EncodedRows]:
        """The frames left, padded to a full batch."""
        if not self._held or not len(self._held["images"]):
            return
        count = len(self._held["images"])
        rows = np.minimum(np.arange(self.batch_size), count - 1)
        yield self._batch({name: held[rows] for name, held in self._held.items()}, count)
        self._held = {}

    def _batch(self, frames: dict[str, np.ndarray], count: int | None = None) -> EncodedRows:
        tokens, mask, positions = jax.device_get(self._encode(
            self.params, frames["images"], frames["token_ids"], frames.get("depth")))
        count = len(frames["images"]) if count is None else count
        begin, self.begin = self.begin, self.begin + count
        # The training path casts to float32 the same way (vision_context.encode_batch).
        return EncodedRows(begin, np.asarray(tokens, np.float32)[:count],
                           np.asarray(mask)[:count],
                           None if positions is None else np.asarray(positions, np.float32)[:count])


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
    # Before anything is written: a dataset without the camera (or depth) column would leave
    # a staging folder that training then reports as a killed build.
    check_camera_columns(data, root)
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

    table = tuple(dict.fromkeys(summary.instructions))
    prompt_ids = np.asarray(source.tokenize(table), np.int32)
    start = time.perf_counter()
    batcher = FrameBatcher(source, params, config.batch_size)
    writers: dict[int, store.EpisodeWriter] = {}  # episodes with rows still to come
    offsets = [0]  # first dataset row of each episode seen, and one past the last
    files = []

    def dispatch(begin: int, tokens: np.ndarray, mask: np.ndarray,
                 positions: np.ndarray | None) -> None:
        # A batch may straddle episodes: each writer takes its own rows, and closes when full.
        for index in sorted(writers):
            lo, hi = max(begin, offsets[index]), min(begin + len(tokens), offsets[index + 1])
            if lo >= hi:
                continue
            rows = slice(lo - begin, hi - begin)
            writers[index].write(lo - offsets[index], tokens[rows], mask[rows],
                                 None if positions is None else positions[rows])
            if hi == offsets[index + 1]:
                files.append(writers.pop(index).close())

    # Frames come an episode at a time (the reader decodes each when it is reached), so the
    # build holds one episode's frames and one batch, not the dataset's frames.
    # No enumerate: its reused result tuple would keep the last episode alive while the next
    # one decodes.
    index = -1
    for episode in iter_recordings(data, root):
        index += 1
        _check_against_summary(root, summary, index, episode)
        writers[index] = store.EpisodeWriter(staging, index, episode.num_frames,
                                             (source.num_tokens, source.feature_dim),
                                             config.dtype, positions=batcher.positions)
        offsets.append(offsets[-1] + episode.num_frames)
        ids = prompt_ids[np.full(episode.num_frames, table.index(episode.instruction))]
        for batch in batcher.add(episode.images, ids, episode.depth):
            dispatch(*batch)
        del episode  # before the reader decodes the next one
    if len(offsets) - 1 != len(summary.episodes):
        raise store.FeatureCacheError(
            f"{root}: {len(offsets) - 1} episodes read with their frames, {len(summary.episodes)}"
            " without; the dataset changed while the cache was built, or a file's video is "
            "broken")
    for batch in batcher.flush():
        dispatch(*batch)
    offset = offsets[-1]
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
    log(f"[psi0_jax] feature cache written: {folder} ({offset} frames of {len(files)} "
        f"episodes, {seconds:.1f} s, {offset / max(seconds, 1e-9):.1f} frames/s)")
    return BuildResult(folder, key, offset, True)


def _check_against_summary(root: str, summary: store.DatasetSummary, index: int,
                           episode: Any) -> None:
    """The episode read with its frames is the one the summary (read without) lists."""
    listed = store.summarize_dataset(root, [episode.path], [episode.num_frames],
                                     [episode.instruction])
    if index >= len(summary.episodes) or (
            (summary.episodes[index], summary.frame_counts[index], summary.instructions[index])
            != (listed.episodes[0], listed.frame_counts[0], listed.instructions[0])):
        known = (f"{summary.episodes[index]} ({summary.frame_counts[index]} frames)"
                 if index < len(summary.episodes) else "no episode")
        raise store.FeatureCacheError(
            f"{root}: episode {index} read with its frames is {listed.episodes[0]} "
            f"({listed.frame_counts[0]} frames), read without them {known}; the dataset "
            "changed while the cache was built, or a file's video is broken")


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
