"""The System-1 train state: everything a resume needs, nothing it can rebuild."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

Params = Any


@struct.dataclass
class TrainState:
    step: jax.Array  # int32 scalar: optimizer steps taken
    params: Params  # fp32 master weights
    ema_params: Params  # exponential moving average of params, used for inference
    opt_state: optax.OptState
    # First step whose loss or gradient was non-finite, or -1. Once set, updates stop, so the
    # state (and the next checkpoint) stays the last good one while the host reports the step.
    nonfinite_step: jax.Array


def create_train_state(params: Params, optimizer: optax.GradientTransformation) -> TrainState:
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        ema_params=jax.tree.map(jnp.copy, params),
        opt_state=optimizer.init(params),
        nonfinite_step=jnp.full((), -1, jnp.int32),
    )
