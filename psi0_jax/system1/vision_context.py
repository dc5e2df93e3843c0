"""System-1 trained on what System-2 sees: Qwen3-VL features of each window's camera frame and
instruction (`data.feature_source qwen3_vl`, configured by `TrainConfig.system2`).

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
from psi0_jax.configs.system2_source import System2Config
from psi0_jax.data.loader import IMAGES_KEY, INSTRUCTION_IDS_KEY
from psi0_jax.runs import sharding
from psi0_jax.system2.features import System2Features, params_fingerprint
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


def build_frozen_system2(config: System2Config, instructions: Sequence[str]) -> FrozenSystem2:
    """`config`'s source (its preset's seeded random weights, or `model_dir`'s) over the
    dataset's distinct `instructions`."""
    instructions = tuple(instructions)
    if not instructions:
        raise ValueError("the dataset has no instructions to tokenize")
    source = make_system2(config, instructions)
    params = source.init_params()
    return FrozenSystem2(config=config, source=source, params=params,
                         instruction_table=instructions,
                         token_ids=np.asarray(source.tokenize(instructions), np.int32),
                         fingerprint=params_fingerprint(params))


def encode_batch(source: System2Features, params: Any, token_table: Int[Array, "I L"],
                 batch: Batch) -> Batch:
    """Pure: a loader batch with frames [B, H, W, 3] and instruction ids [B] -> the batch the
    train step reads, context_tokens [B, N, D] and context_mask [B, N] in place of both."""
    rest = {k: v for k, v in batch.items() if k not in (IMAGES_KEY, INSTRUCTION_IDS_KEY)}
    token_ids = token_table[batch[INSTRUCTION_IDS_KEY]]
    tokens, mask = source.encode(params, batch[IMAGES_KEY], token_ids)
    return {**rest, "context_tokens": tokens.astype(np.float32), "context_mask": mask}


def make_batch_encoder(frozen: FrozenSystem2, mesh: Mesh) -> Callable[[Batch], Batch]:
    """`encode_batch` jitted over `mesh` (params and table replicated, batch rows sharded as
    the train step shards them), closed over device copies of the params and the table."""
    replicated, rows = sharding.replicated(mesh), sharding.batch_sharding(mesh)
    params = jax.device_put(frozen.params, replicated)
    table = jax.device_put(frozen.token_ids, replicated)
    encode = jax.jit(lambda p, t, b: encode_batch(frozen.source, p, t, b),
                     in_shardings=(replicated, replicated, rows), out_shardings=rows)
    return lambda batch: encode(params, table, batch)


def system2_asset(frozen: FrozenSystem2) -> dict[str, Any]:
    """What the checkpoint's `feature_source` asset records about System-2: enough to rebuild
    the same weights (the config: preset and seed, or model_dir) and to check them."""
    return {"name": frozen.source.name, "num_tokens": frozen.source.num_tokens,
            "feature_dim": frozen.source.feature_dim, "system2": to_dict(frozen.config),
            "fingerprint": frozen.fingerprint}

