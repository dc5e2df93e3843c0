"""System-2 feature caches on disk: per-frame context tokens stored beside a dataset.

Layout (under the dataset root):

    features/<key>/manifest.json
    features/<key>/episode_000000.tokens.npy   float16 (or float32) [T, N, D]
    features/<key>/episode_000000.mask.npy     bool [T, N]
    features/<key>/episode_000000.positions.npy  float32 [T, N, 3]   (points3d only)

The tokens and mask are what System-2's `encode` gives; a source whose tokens sit at 3D points
(points3d) also stores each token's position, as `encode_points` gives it, so a System-1 with
`model.rope_3d` reads from the cache what a live encode hands it. Positions stay float32
whatever the tokens' dtype: they are 3 values per token against D, and float16 would move a
point 3 m away by up to 1 mm (half its float16 step), which RoPE would then rotate by.

`<key>` is a hash of the fingerprint, the System-2 inputs that decide the features (for
Qwen3-VL: weights, layer, image size, text buckets, prompt template, tokenizer, image
processor, width; for points3d: its weights and every sampling and feature field, the camera
mount included), so caches of several System-2 configurations live side by side and a lookup
never opens the wrong one.
The manifest holds the fingerprint itself (so a refusal can name the field that differs), the
System-2 config that built it, and what the dataset looked like (episode count, frame counts,
instructions), so a dataset that changed since is refused too.

Why one set of .npy files per episode: np.load(mmap_mode="r") maps them, so training reads
the rows a batch needs instead of holding every frame's tokens in memory, and a dataset's own
unit (the episode) stays the unit of the check.

Atomicity: a build writes into `features/<key>.partial` and renames it into place once the
manifest is written last, so a folder named `<key>` is always complete. A killed build leaves
only the staging folder, which the next build deletes before starting over.

This module is storage only (numpy, no model code); `psi0_jax.system2.feature_cache` builds
caches and `psi0_jax.system1.vision_context` opens them for training.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
from jaxtyping import Bool, Float, Int

from psi0_jax.configs.system2_source import System2Config
from psi0_jax.data.lerobot.write import commit_staged_dir

FEATURES_DIR = "features"
MANIFEST_NAME = "manifest.json"
STAGING_SUFFIX = ".partial"
FORMAT_VERSION = 1
CACHE_DTYPES = ("float16", "float32")
POSITIONS_DTYPE = "float32"


class FeatureCacheError(ValueError):
    """A feature cache that cannot be used: missing, of another System-2, of another dataset,
    half-written or damaged. The message names the field or file and the rebuild command."""


def cache_key(fingerprint: dict[str, Any]) -> str:
    """The folder name of the cache for `fingerprint` (a JSON-able dict)."""
    text = json.dumps(fingerprint, sort_keys=True, separators=(",", ":"))
    return hashlib.blake2b(text.encode(), digest_size=8).hexdigest()


def features_root(root: str | os.PathLike) -> str:
    return os.path.join(os.fspath(root), FEATURES_DIR)


def cache_path(root: str | os.PathLike, key: str) -> str:
    return os.path.join(features_root(root), key)


def staging_path(root: str | os.PathLike, key: str) -> str:
    return cache_path(root, key) + STAGING_SUFFIX


def episode_files(index: int) -> tuple[str, str]:
    return f"episode_{index:06d}.tokens.npy", f"episode_{index:06d}.mask.npy"


def positions_file(index: int) -> str:
    return f"episode_{index:06d}.positions.npy"


def rebuild_command(root: str | os.PathLike, system2: System2Config, data_source: str = "lerobot",
                    action_layout: str = "g1_36") -> str:
    """The `make features` line that builds the cache for `system2` over the dataset at `root`:
    the System-2 fields that differ from their defaults become flags, so the command builds the
    same fingerprint the caller asked for."""
    flags = []
    if data_source != "lerobot":
        flags.append(f"--data.source {data_source}")
    if action_layout != "g1_36":
        flags.append(f"--data.action-layout {action_layout}")
    defaults = System2Config(source="qwen3_vl")
    for field in dataclasses.fields(System2Config):
        value = getattr(system2, field.name)
        if value != getattr(defaults, field.name):
            shown = " ".join(map(str, value)) if isinstance(value, tuple) else value
            flags.append(f"--system2.{field.name.replace('_', '-')} {shown if shown != '' else repr('')}")
    args = f' ARGS="{" ".join(flags)}"' if flags else ""
    return f"make features DATA={os.fspath(root)}{args}"


@dataclasses.dataclass(frozen=True)
class DatasetSummary:
    """What a cache checks a dataset against: its episodes, in order, with their lengths and
    instructions (paths relative to the dataset root, so a moved dataset keeps its cache)."""

    episodes: tuple[str, ...]
    frame_counts: tuple[int, ...]
    instructions: tuple[str, ...]

    def to_json_dict(self) -> dict[str, Any]:
        return {"num_episodes": len(self.episodes), "episodes": list(self.episodes),
                "frame_counts": list(self.frame_counts), "instructions": list(self.instructions)}


def summarize_dataset(root: str | os.PathLike, paths: Sequence[str], frame_counts: Sequence[int],
                      instructions: Sequence[str]) -> DatasetSummary:
    root = os.path.abspath(os.fspath(root))
    return DatasetSummary(tuple(os.path.relpath(os.path.abspath(p), root) for p in paths),
                          tuple(int(n) for n in frame_counts), tuple(instructions))


class EpisodeWriter:
    """Episode `index`'s arrays in the staging folder (tokens and mask, and with `positions`
    each token's 3D position), written as rows arrive (memory-mapped .npy files, so a build
    holds one batch of tokens in memory, not the dataset's)."""

    def __init__(self, staging: str, index: int, frames: int, token_shape: tuple[int, int],
                 dtype: str, positions: bool = False):
        self.index, self.frames, self.dtype = index, frames, dtype
        tokens_name, mask_name = episode_files(index)
        self.names = {"tokens": tokens_name, "mask": mask_name}
        shapes = {"tokens": ((frames, *token_shape), dtype), "mask": ((frames, token_shape[0]), bool)}
        if positions:
            self.names["positions"] = positions_file(index)
            shapes["positions"] = ((frames, token_shape[0], 3), POSITIONS_DTYPE)
        self.arrays = {name: np.lib.format.open_memmap(os.path.join(staging, self.names[name]),
                                                       "w+", array_dtype, shape)
                       for name, (shape, array_dtype) in shapes.items()}
        self.staging = staging

    def write(self, begin: int, tokens: Float[np.ndarray, "R N D"], mask: Bool[np.ndarray, "R N"],
              positions: Float[np.ndarray, "R N 3"] | None = None) -> None:
        """Rows begin .. begin + R of the episode (`positions` exactly when the writer was
        opened with them)."""
        if (positions is None) != ("positions" not in self.arrays):
            raise ValueError(f"episode {self.index}: the writer stores "
                             f"{'positions' if 'positions' in self.arrays else 'no positions'}, "
                             f"but the batch has {'none' if positions is None else 'them'}")
        stored = tokens.astype(self.dtype)
        if not np.isfinite(stored).all():
            raise FeatureCacheError(
                f"episode {self.index}: System-2 features overflow {self.dtype} (largest "
                f"magnitude {float(np.abs(tokens).max()):.3g}); build with --dtype float32")
        rows = slice(begin, begin + len(tokens))
        self.arrays["tokens"][rows] = stored
        self.arrays["mask"][rows] = mask
        if positions is not None:
            self.arrays["positions"][rows] = positions

    def close(self) -> dict[str, Any]:
        """Flush to disk; returns the episode's manifest entry."""
        for name, array in self.arrays.items():
            array.flush()
            with open(os.path.join(self.staging, self.names[name]), "rb+") as f:
                os.fsync(f.fileno())
        self.arrays = {}
        return {"episode": self.index, "frames": self.frames, **self.names}


def begin_staging(root: str | os.PathLike, key: str) -> str:
    """A fresh, empty staging folder for `key`: whatever a killed build left there is deleted
    (it is never complete: the rename that completes a build removes the staging name)."""
    staging = staging_path(root, key)
    if os.path.lexists(staging):
        shutil.rmtree(staging)
    os.makedirs(staging)
    return staging


def commit_staging(staging: str, manifest: dict[str, Any]) -> str:
    """Write the manifest last, then rename the staging folder into place (replacing an older
    cache of the same key). Returns the cache folder."""
    final = staging[: -len(STAGING_SUFFIX)]
    tmp = os.path.join(staging, MANIFEST_NAME + ".tmp")
    with open(tmp, "w") as f:
        json.dump(manifest, f, indent=2)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, os.path.join(staging, MANIFEST_NAME))
    # Between its two renames the key is briefly absent (a later build makes it again), never
    # half-written.
    commit_staged_dir(staging, final)
    return final


def read_manifest(folder: str) -> dict[str, Any]:
    path = os.path.join(folder, MANIFEST_NAME)
    try:
        with open(path) as f:
            manifest = json.load(f)
    except FileNotFoundError:
        raise FeatureCacheError(f"{path}: missing (the cache folder is damaged)") from None
    except json.JSONDecodeError as error:
        raise FeatureCacheError(f"{path}: not valid JSON ({error})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_VERSION:
        raise FeatureCacheError(f"{path}: not a feature cache manifest of format {FORMAT_VERSION}")
    return manifest


def fingerprint_differences(found: dict[str, Any], wanted: dict[str, Any]) -> list[str]:
    """'field: cache X, config Y' for every fingerprint entry that differs."""
    return [f"{name}: cache {found.get(name)!r}, config {wanted.get(name)!r}"
            for name in sorted(set(found) | set(wanted)) if found.get(name) != wanted.get(name)]


def other_caches(root: str | os.PathLike, key: str) -> list[tuple[str, dict[str, Any]]]:
    """Complete caches of other keys under `root`, with their manifests."""
    base = features_root(root)
    if not os.path.isdir(base):
        return []
    found = []
    for name in sorted(os.listdir(base)):
        folder = os.path.join(base, name)
        if name == key or not os.path.isdir(folder) or "." in name:
            continue
        try:
            found.append((name, read_manifest(folder)))
        except FeatureCacheError:
            continue
    return found


class ContextRows(NamedTuple):
    """Cached context of a loader's rows, as the live encoder gives it to the train step."""

    tokens: Float[np.ndarray, "B N D"]  # float32, as the training path casts them
    mask: Bool[np.ndarray, "B N"]
    positions: Float[np.ndarray, "B N 3"] | None  # None unless the cache was opened with them


class FrameContext:
    """Cached context, row-aligned with a loader's concatenated frames: `gather(rows)` gives
    the tokens and mask of those frames (and their tokens' positions, where opened), read from
    the memory-mapped episode files."""

    def __init__(self, tokens: Sequence[np.ndarray], masks: Sequence[np.ndarray],
                 positions: Sequence[np.ndarray] | None = None):
        self.tokens = list(tokens)
        self.masks = list(masks)
        self.positions = None if positions is None else list(positions)
        self.offsets = np.cumsum([0] + [len(t) for t in self.tokens])

    @property
    def num_frames(self) -> int:
        return int(self.offsets[-1])

    def gather(self, rows: Int[np.ndarray, " B"]) -> ContextRows:
        episodes = np.searchsorted(self.offsets, rows, side="right") - 1
        local = rows - self.offsets[episodes]

        def take(arrays: list[np.ndarray]) -> np.ndarray:
            return np.stack([arrays[e][t] for e, t in zip(episodes, local, strict=True)])

        return ContextRows(take(self.tokens).astype(np.float32), take(self.masks).astype(bool),
                           None if self.positions is None
                           else take(self.positions).astype(np.float32))


@dataclasses.dataclass(frozen=True)
class FeatureCache:
    """A complete cache whose fingerprint equals the configured System-2's."""

    folder: str
    manifest: dict[str, Any]
    rebuild: str  # the command that rebuilds it, for error messages
    # Whether `frame_context` opens the tokens' 3D positions too (a System-1 with
    # model.rope_3d reads them, as the live encoder then gives them).
    positions: bool = False

    def frame_context(self, dataset: DatasetSummary) -> FrameContext:
        """The cache's arrays for `dataset`, after checking it is the dataset the cache was
        built from and that every file is whole."""
        recorded = self.manifest["dataset"]
        for name, now in (("episodes", list(dataset.episodes)),
                          ("frame_counts", list(dataset.frame_counts)),
                          ("instructions", list(dataset.instructions))):
            if recorded.get(name) != now:
                raise FeatureCacheError(
                    f"{self.folder}: built for another version of the dataset (its {name} "
                    f"differ: cache {_short(recorded.get(name))}, dataset {_short(now)}); "
                    f"rebuild it with: {self.rebuild}")
        shape = tuple(self.manifest["token_shape"])
        tokens, masks, positions = [], [], []
        for entry, frames in zip(self.manifest["files"], dataset.frame_counts, strict=True):
            tokens.append(self._open(entry["tokens"], (frames, *shape), self.manifest["dtype"]))
            masks.append(self._open(entry["mask"], (frames, shape[0]), "bool"))
            if self.positions:
                positions.append(self._open(entry["positions"], (frames, shape[0], 3),
                                            POSITIONS_DTYPE))
        return FrameContext(tokens, masks, positions if self.positions else None)

    def _open(self, name: str, shape: tuple[int, ...], dtype: str) -> np.ndarray:
        return _open_array(os.path.join(self.folder, name), shape, dtype, self.rebuild)


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 120 else text[:117] + "..."


def _open_array(path: str, shape: tuple[int, ...], dtype: str, rebuild: str) -> np.ndarray:
    try:
        array = np.load(path, mmap_mode="r")
    except (OSError, ValueError) as error:
        raise FeatureCacheError(f"{path}: unreadable or truncated ({error}); rebuild the cache "
                                f"with: {rebuild}") from None
    if array.shape != shape or array.dtype != np.dtype(dtype):
        raise FeatureCacheError(f"{path}: expected {dtype} {list(shape)}, found {array.dtype} "
                                f"{list(array.shape)}; rebuild the cache with: {rebuild}")
    return array


def find_cache(root: str | os.PathLike, fingerprint: dict[str, Any], rebuild: str,
               positions: bool = False) -> FeatureCache:
    """The complete cache under `root` for `fingerprint` (storing the tokens' 3D positions,
    if `positions` asks for them), or a FeatureCacheError saying why there is none: a
    half-written build, or caches of another System-2 (naming the fields that differ), or
    nothing at all."""
    key = cache_key(fingerprint)
    folder = cache_path(root, key)
    if os.path.isdir(folder):
        manifest = read_manifest(folder)
        differences = fingerprint_differences(manifest.get("fingerprint", {}), fingerprint)
        if differences:  # a hand-edited or colliding manifest
            raise FeatureCacheError(f"{folder}: its fingerprint differs from the configured "
                                    f"System-2 ({'; '.join(differences)}); rebuild it with: "
                                    f"{rebuild}")
        if positions and not all("positions" in entry for entry in manifest.get("files", [])):
            raise FeatureCacheError(
                f"{os.path.join(folder, MANIFEST_NAME)}: the cache of System-2 "
                f"{manifest.get('source')!r} stores no 3D positions of its tokens, which "
                f"model.rope_3d reads (a points3d cache stores them); rebuild it with: {rebuild}")
        return FeatureCache(folder, manifest, rebuild, positions)
    if os.path.isdir(staging_path(root, key)):
        raise FeatureCacheError(
            f"{staging_path(root, key)}: a feature cache build for this System-2 was killed "
            f"half-way; run it again (it deletes the half-written folder first): {rebuild}")
    others = other_caches(root, key)
    if others:
        name, manifest = min(others, key=lambda item: len(fingerprint_differences(
            item[1].get("fingerprint", {}), fingerprint)))
        differences = fingerprint_differences(manifest.get("fingerprint", {}), fingerprint)
        raise FeatureCacheError(
            f"{features_root(root)}: the feature cache there ({name}) was built by another "
            f"System-2 ({'; '.join(differences)}); build one for this System-2 with: {rebuild}")
    raise FeatureCacheError(f"{features_root(root)}: no System-2 feature cache for this "
                            f"dataset; build it with: {rebuild}")
