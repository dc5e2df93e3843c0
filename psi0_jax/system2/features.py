"""System-2 as one jittable function: (images, token ids) -> (context tokens, mask).

The host-side `text_features.FeatureSource` maps an instruction string to numpy, so the closed
loop has to precompute a table per instruction and nothing visual can reach System-1. Here every
source is split in two:
- `tokenize(instructions)` on the host: strings -> token ids [B, L], right-padded with `pad_id`
  to the smallest of a few fixed lengths (`text_buckets`), so a jitted caller compiles once per
  bucket, never per instruction;
- `encode(params, images, token_ids, scene=None)`, pure and jittable: uint8 images [B, H, W, 3]
  of the source's one fixed size and the ids -> tokens [B, N, D] and mask [B, N], with N and D
  fixed by the source whatever the bucket, so System-1 downstream compiles exactly once.

Implementations: `TextTokenFeatures` (the hashed-word stand-in, bit for bit the same tokens as
`TextProjectionFeatures`), `SceneTokenFeatures` (the privileged oracle scene token: it reads the
extra `scene` input, the simulator's positions, because by definition it sees what no camera
input carries), `ConcatFeatures` (text then scene, what the loader builds),
`qwen3_vl_features.Qwen3VLFeatures` (the VLM) and `points3d.Points3DFeatures` (3D scene tokens
from the camera's depth). The host classes stay as they are for their callers; these adapt them.

Depth: a source that reads the camera's z-depth as well says so with `needs_depth = True` and
takes it as the keyword `encode(..., depth=[B, H, W])` (metres, 0 = nothing hit). The attribute
is optional (`source_needs_depth` reads it as False when absent) and callers pass `depth` only
to a source that asks for it, so the sources without it keep their four-argument `encode`.

Positions: a source whose tokens sit at 3D points (points3d) also has `encode_points`, which
gives each token's position beside the tokens and mask. `encode_context` is the one call of
either for the frames of a dataset, shared by System-1's training path and the feature cache's
build, so a cached token is computed by the very function a live one is.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from typing import Any, NamedTuple, Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, UInt8

from psi0_jax.system2.scene_features import SceneProjection
from psi0_jax.system2.text_features import EMPTY_TOKEN, TextProjectionFeatures, tokenize

Params = Any


class ContextBatch(NamedTuple):
    """What System-1 reads (unpacks as `tokens, mask = source.encode(...)`)."""

    tokens: Float[Array, "B N D"]  # zero rows where mask is False
    mask: Bool[Array, "B N"]  # True on real tokens


@runtime_checkable
class System2Features(Protocol):
    """A System-2 feature source with a host tokenizer and a pure, jittable encoder."""

    name: str
    num_tokens: int  # N, fixed
    feature_dim: int  # D, fixed
    image_hw: tuple[int, int]  # the one image size `encode` takes
    # False for a blind source, whose `encode` ignores `images` (None is then fine), so a caller
    # that would have to render a camera for it does not.
    needs_images: bool
    text_buckets: tuple[int, ...]  # padded lengths `tokenize` produces (ascending)
    pad_id: int  # id of padding in token_ids

    def tokenize(self, instructions: Sequence[str]) -> Int[np.ndarray, "B L"]: ...

    def init_params(self) -> Params: ...

    def encode(self, params: Params, images: UInt8[Array, "B H W 3"], token_ids: Int[Array, "B L"],
               scene: Float[Array, "B S"] | None = None) -> ContextBatch: ...


def source_needs_depth(source: Any) -> bool:
    """Whether `source.encode` must be given the camera's depth (module doc)."""
    return bool(getattr(source, "needs_depth", False))


def source_gives_positions(source: Any) -> bool:
    """Whether `source` gives its tokens' 3D positions (`encode_points`, module doc)."""
    return hasattr(source, "encode_points")


def encode_context(source: System2Features, params: Params, images: UInt8[Array, "B H W 3"],
                   token_ids: Int[Array, "B L"], depth: Float[Array, "B H W"] | None = None,
                   positions: bool = False
                   ) -> tuple[Float[Array, "B N D"], Bool[Array, "B N"],
                              Float[Array, "B N 3"] | None]:
    """Pure: frames (with their depth, for a source that reads it) and prompt ids -> tokens,
    mask and, with `positions`, each token's 3D position (else None)."""
    if positions:
        if not source_gives_positions(source):
            raise ValueError(f"System-2 {source.name!r} gives no 3D positions of its tokens")
        return tuple(source.encode_points(params, images, token_ids, depth=depth))
    if not source_needs_depth(source):
        tokens, mask = source.encode(params, images, token_ids)
    elif depth is None:
        raise ValueError(f"System-2 {source.name!r} reads depth [B, H, W], but none was given")
    else:
        tokens, mask = source.encode(params, images, token_ids, depth=depth)
    return tokens, mask, None


def pad_to_bucket(sequences: Sequence[Sequence[int]], buckets: Sequence[int], pad_id: int,
                  field: str = "text_buckets") -> Int[np.ndarray, "B L"]:
    """Right-pad to the smallest bucket that holds the longest sequence; longer than the largest
    bucket is an error naming `field` (truncating would silently drop words or image tokens)."""
    longest = max((len(s) for s in sequences), default=0)
    fitting = [b for b in sorted(buckets) if b >= longest]
    if not fitting:
        raise ValueError(f"config field {field!r}: a prompt of {longest} tokens is longer than the "
                         f"largest bucket {max(buckets)}")
    out = np.full((len(sequences), fitting[0]), pad_id, np.int32)
    for row, sequence in enumerate(sequences):
        out[row, : len(sequence)] = sequence
    return out


def check_images(images, image_hw: tuple[int, int], name: str) -> None:
    """Shape and dtype at trace time: a wrong camera size would otherwise recompile silently."""
    expected = (*image_hw, 3)
    if images.ndim != 4 or tuple(images.shape[1:]) != expected:
        raise ValueError(f"{name}: images must be [B, {expected[0]}, {expected[1]}, 3], got "
                         f"{tuple(images.shape)}")
    if images.dtype != jnp.uint8:
        raise ValueError(f"{name}: images must be uint8, got {images.dtype}")


class TextTokenFeatures:
    """The hashed-word stand-in behind the jittable interface. Its vocabulary is the words of a
    fixed set of instructions (a dataset's, or a task's), so the word-vector table is a constant
    array and `encode` is a gather. Images are accepted and ignored: the stand-in is blind."""

    name = "text_projection"
    pad_id = 0
    needs_images = False
    EMPTY_ID = 1  # an instruction without words gets one valid <empty> token, as in the host class

    def __init__(self, host: TextProjectionFeatures, instructions: Sequence[str],
                 image_hw: tuple[int, int] = (64, 64), text_buckets: tuple[int, ...] = ()):
        self.host = host
        self.num_tokens = host.num_tokens
        self.feature_dim = host.feature_dim
        self.image_hw = tuple(image_hw)
        # Tokens past num_tokens are dropped by the host class too, so one bucket suffices.
        self.text_buckets = tuple(text_buckets) or (host.num_tokens,)
        words = sorted({w for text in instructions for w in tokenize(text)})
        self.vocabulary = {EMPTY_TOKEN: self.EMPTY_ID, **{w: i + 2 for i, w in enumerate(words)}}

    def tokenize(self, instructions: Sequence[str]) -> Int[np.ndarray, "B L"]:
        rows = []
        for text in instructions:
            words = tokenize(text)[: self.num_tokens] or [EMPTY_TOKEN]
            unknown = [w for w in words if w not in self.vocabulary]
            if unknown:
                raise KeyError(f"{self.name}: words {unknown} of {text!r} are not in the fixed "
                               "vocabulary; build the source with every instruction it will see")
            rows.append([self.vocabulary[w] for w in words])
        return pad_to_bucket(rows, self.text_buckets, self.pad_id)

    def init_params(self) -> Params:
        table = np.zeros((len(self.vocabulary) + 1, self.feature_dim), np.float32)  # row 0: padding
        for word, index in self.vocabulary.items():
            table[index] = self.host.word_vector(word)
        return {"word_vectors": jnp.asarray(table)}

    def encode(self, params, images, token_ids, scene=None) -> ContextBatch:
        ids = token_ids[:, : self.num_tokens]
        ids = jnp.pad(ids, ((0, 0), (0, self.num_tokens - ids.shape[1])), constant_values=self.pad_id)
        mask = ids != self.pad_id
        tokens = params["word_vectors"][ids] * mask[..., None]
        return ContextBatch(tokens, mask)


class SceneTokenFeatures:
    """The oracle scene token behind the interface: normalised scene state -> one token through
    the frozen `SceneProjection` matrix. It reads `scene`, never the images or the text."""

    name = "scene_projection"
    num_tokens = 1
    pad_id = 0
    needs_images = False
    text_buckets = (1,)

    def __init__(self, projection: SceneProjection, image_hw: tuple[int, int] = (64, 64)):
        self.projection = projection
        self.feature_dim = projection.feature_dim
        self.image_hw = tuple(image_hw)

    def tokenize(self, instructions: Sequence[str]) -> Int[np.ndarray, "B L"]:
        return np.zeros((len(instructions), 1), np.int32)

    def init_params(self) -> Params:
        return {"matrix": jnp.asarray(self.projection.matrix)}

    def encode(self, params, images, token_ids, scene=None) -> ContextBatch:
        if scene is None:
            raise ValueError(f"{self.name}: needs scene [B, {self.projection.scene_dim}] "
                             "(normalised environment state)")
        token = (scene @ params["matrix"])[:, None, :]
        return ContextBatch(token, jnp.ones(token.shape[:2], bool))


class ConcatFeatures:
    """Several sources side by side: their tokens concatenated in order (text, then the scene
    token, as the loader lays them out). Token ids are the parts' ids concatenated; each part
    reads its own slice."""

    def __init__(self, parts: Sequence[System2Features]):
        if not parts:
            raise ValueError("ConcatFeatures needs at least one part")
        widths = {p.feature_dim for p in parts}
        if len(widths) != 1:
            raise ValueError(f"parts give different feature widths {sorted(widths)}")
        sizes = {tuple(p.image_hw) for p in parts}
        if len(sizes) != 1:
            raise ValueError(f"parts expect different image sizes {sorted(sizes)}")
        if any(len(p.text_buckets) != 1 for p in parts):
            raise ValueError("ConcatFeatures needs parts with one text bucket each (it slices "
                             "the ids by fixed offsets)")
        self.parts = tuple(parts)
        self.name = "+".join(p.name for p in parts)
        self.num_tokens = sum(p.num_tokens for p in parts)
        self.feature_dim = widths.pop()
        self.image_hw = sizes.pop()
        self.needs_images = any(p.needs_images for p in parts)
        self.pad_id = parts[0].pad_id
        self._lengths = [p.text_buckets[0] for p in parts]
        self.text_buckets = (sum(self._lengths),)

    def tokenize(self, instructions: Sequence[str]) -> Int[np.ndarray, "B L"]:
        return np.concatenate([p.tokenize(instructions) for p in self.parts], axis=1)

    def init_params(self) -> Params:
        return tuple(p.init_params() for p in self.parts)

    def encode(self, params, images, token_ids, scene=None) -> ContextBatch:
        outputs, start = [], 0
        for part, part_params, length in zip(self.parts, params, self._lengths, strict=True):
            outputs.append(part.encode(part_params, images, token_ids[:, start : start + length],
                                       scene))
            start += length
        return ContextBatch(jnp.concatenate([o.tokens for o in outputs], axis=1),
                            jnp.concatenate([o.mask for o in outputs], axis=1))


def width_projection(in_dim: int, out_dim: int, seed: int, name: str) -> Float[np.ndarray, "I O"]:
    """Fixed random Gaussian matrix [in, out] scaled 1/sqrt(in), seeded by a hash of
    (seed, name, shape) so that every process builds the same one (as SceneProjection does)."""
    digest = hashlib.blake2b(f"{seed}\x00{name}\x00{in_dim}\x00{out_dim}".encode(),
                             digest_size=16).digest()
    rng = np.random.default_rng(int.from_bytes(digest, "little"))
    return (rng.standard_normal((in_dim, out_dim)) / np.sqrt(in_dim)).astype(np.float32)


def params_fingerprint(params: Params) -> str:
    """A hash of every array of `params` (tree paths, dtypes, shapes and bytes): a checkpoint
    records its System-2's, so that evaluation can tell the weights it rebuilt are the ones
    System-1 was trained on, wherever they were loaded from."""
    digest = hashlib.blake2b(digest_size=16)
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        array = np.asarray(leaf)
        digest.update(f"{jax.tree_util.keystr(path)}\x00{array.dtype}\x00{array.shape}\x00"
                      .encode())
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()
