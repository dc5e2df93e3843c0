"""System-1 trained on what System-2 sees: Qwen3-VL features of each window's camera frame and
instruction (`data.feature_source qwen3_vl`), or points3d's scene tokens of its depth and
colour (`data.feature_source points3d`, with `data.depth`), configured by `TrainConfig.system2`.

The loader hands over the frames (`data.images`) and each window's instruction as a row of its
instruction table; the instructions are tokenized once on the host into a table [I, L] padded to
one bucket, exactly as the closed loop tokenizes the task's (`pipeline.context`), and gathered by
id on device. The frozen System-2 then runs the same `encode(params, images, token_ids)` the
closed loop runs on its ray-cast frames, so at a given frame and instruction System-1 reads the
same tokens in training and in the rollout.

Where System-2 runs: in its own jitted program per batch, right before the train step, and not
inside the train step. The train step then stays the one program every feature source trains
with (the same signature, shardings, donation, profile scopes and non-finite guard); System-2's
params never enter the differentiated function, so they get no gradient, no optimizer moments
and no EMA copy without needing a stop_gradient; and the encoder compiles once (one frame size,
one bucket). Both programs run back to back on the device, and the features never visit the
host. The System-2 params are an argument of the encoder, not a constant folded into it.

With a feature cache (`data.feature_cache`, built by `make features`) System-2 does not run at
all: the loader hands over each window's frame's cached tokens and mask (and, for points3d with
model.rope_3d, the tokens' positions), in the same batch keys, dtypes and shapes the encoder
gives, so the train step is the same compiled program either way. The weights are still loaded,
because the cache is trusted only if its fingerprint equals theirs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh
from jaxtyping import Array, Int

from psi0_jax.configs.base import to_dict
from psi0_jax.configs.system1 import DataConfig
from psi0_jax.configs.system2_source import System2Config
from psi0_jax.data import feature_cache as store
from psi0_jax.data.loader import (
    CONTEXT_POSITIONS_KEY,
    DEPTH_KEY,
    IMAGES_KEY,
    INSTRUCTION_IDS_KEY,
)
from psi0_jax.runs import sharding
from psi0_jax.system2.feature_cache import system2_fingerprint
from psi0_jax.system2.features import (
    System2Features,
    encode_context,
    params_fingerprint,
    source_gives_positions,
    source_needs_depth,
)
from psi0_jax.system2.sources import make_system2

Batch = dict[str, Any]


@dataclasses.dataclass(frozen=True)
class FrozenSystem2:
    """The System-2 a System-1 run trains on, with its instruction table."""

    config: System2Config
    source: System2Features
    params: Any  # never updated
    instruction_table: tuple[str, ...]  # row i of token_ids is instruction_table[i]
    token_ids: Int[np.ndarray, "I L"]  # one bucket for all rows, so the encoder compiles once
    fingerprint: str  # params_fingerprint(params)


def load_system2(config: System2Config) -> FrozenSystem2:
    """`config`'s source (its preset's seeded random weights, or `model_dir`'s) with no
    instruction table yet: enough to record it and to check a feature cache against it."""
    source = make_system2(config)
    params = source.init_params()
    return FrozenSystem2(config=config, source=source, params=params, instruction_table=(),
                         token_ids=np.zeros((0, source.text_buckets[0]), np.int32),
                         fingerprint=params_fingerprint(params))


def with_instructions(frozen: FrozenSystem2, instructions: Sequence[str]) -> FrozenSystem2:
    """`frozen` with the dataset's distinct `instructions` tokenized into its table."""
    instructions = tuple(instructions)
    if not instructions:
        raise ValueError("the dataset has no instructions to tokenize")
    return dataclasses.replace(frozen, instruction_table=instructions,
                               token_ids=np.asarray(frozen.source.tokenize(instructions), np.int32))


def build_frozen_system2(config: System2Config, instructions: Sequence[str]) -> FrozenSystem2:
    """`load_system2(config)` over the dataset's distinct `instructions`."""
    return with_instructions(load_system2(config), instructions)


def open_feature_cache(data: DataConfig, root: str, frozen: FrozenSystem2,
                       log: Callable[[str], None] = print,
                       positions: bool = False) -> store.FeatureCache | None:
    """The cache `data.feature_cache` asks for: None when off, or (auto) when no cache matches
    `frozen`; raises FeatureCacheError (require) naming what is missing or differs. With
    `positions` (model.rope_3d, as `make_batch_encoder` takes it) the cache's batches carry
    the tokens' 3D positions too."""
    if data.feature_cache == "off":
        return None
    fingerprint = system2_fingerprint(frozen.source, frozen.config, frozen.fingerprint)
    rebuild = store.rebuild_command(root, frozen.config, data.source, data.action_layout)
    try:
        cache = store.find_cache(root, fingerprint, rebuild, positions=positions)
    except store.FeatureCacheError as error:
        if data.feature_cache == "require":
            raise store.FeatureCacheError(f"config field 'data.feature_cache': {error}") from None
        log(f"[psi0_jax] data.feature_cache='auto': running System-2 on every batch, since {error}")
        return None
    log(f"[psi0_jax] System-2 features from the cache {cache.folder}")
    return cache


def encode_batch(source: System2Features, params: Any, token_table: Int[Array, "I L"],
                 batch: Batch, positions: bool = False) -> Batch:
    """Pure: a loader batch with frames [B, H, W, 3] (and, for a source that reads depth,
    depth [B, H, W]) and instruction ids [B] -> the batch the train step reads,
    context_tokens [B, N, D] and context_mask [B, N] in place of them; with `positions`
    (model.rope_3d) also each token's 3D position, context_positions [B, N, 3], which only a
    source with `encode_points` (points3d) gives."""
    rest = {k: v for k, v in batch.items()
            if k not in (IMAGES_KEY, DEPTH_KEY, INSTRUCTION_IDS_KEY)}
    if positions and not source_gives_positions(source):
        raise ValueError(f"config field 'model.rope_3d': System-2 {source.name!r} gives no "
                         "3D positions of its tokens; data.feature_source='points3d' does")
    if source_needs_depth(source) and DEPTH_KEY not in batch:
        raise ValueError(f"System-2 {source.name!r} reads depth, but the batch has none: "
                         "set data.depth=True")
    tokens, mask, token_positions = encode_context(
        source, params, batch[IMAGES_KEY], token_table[batch[INSTRUCTION_IDS_KEY]],
        depth=batch.get(DEPTH_KEY), positions=positions)
    encoded = {**rest, "context_tokens": tokens.astype(np.float32), "context_mask": mask}
    if positions:
        encoded[CONTEXT_POSITIONS_KEY] = token_positions.astype(np.float32)
    return encoded


def make_batch_encoder(frozen: FrozenSystem2, mesh: Mesh,
                       positions: bool = False) -> Callable[[Batch], Batch]:
    """`encode_batch` jitted over `mesh` (params and table replicated, batch rows sharded as
    the train step shards them), closed over device copies of the params and the table;
    `positions` as `encode_batch` takes it."""
    replicated, rows = sharding.replicated(mesh), sharding.batch_sharding(mesh)
    params = jax.device_put(frozen.params, replicated)
    table = jax.device_put(frozen.token_ids, replicated)
    encode = jax.jit(lambda p, t, b: encode_batch(frozen.source, p, t, b, positions),
                     in_shardings=(replicated, replicated, rows), out_shardings=rows)
    return lambda batch: encode(params, table, batch)


def system2_asset(frozen: FrozenSystem2) -> dict[str, Any]:
    """What the checkpoint's `feature_source` asset records about System-2: enough to rebuild
    the same weights (the config: preset and seed, or model_dir) and to check them."""
    return {"name": frozen.source.name, "num_tokens": frozen.source.num_tokens,
            "feature_dim": frozen.source.feature_dim, "system2": to_dict(frozen.config),
            "fingerprint": frozen.fingerprint}

