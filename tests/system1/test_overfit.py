"""The tiny MM-DiT memorises 8 synthetic EgoDex chunks: flow matching really learns."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psi0_jax.configs.registry import get_train_config
from psi0_jax.configs.system1 import OptimizerConfig
from psi0_jax.data.loader import ChunkDataset
from psi0_jax.data.synthetic_egodex import write_synthetic_dataset
from psi0_jax.runs.optimizer import make_optimizer
from psi0_jax.system1.action_expert import ActionExpert, masked_mse
from psi0_jax.system1.state import create_train_state
from psi0_jax.system1.step import make_train_step
from psi0_jax.system1.trainer import feature_source_for

NUM_STEPS = 500


def test_tiny_model_overfits_eight_chunks(tmp_path):
    base = get_train_config("debug")
    config = dataclasses.replace(
        base,
        data=dataclasses.replace(base.data, max_samples=8),
        optim=OptimizerConfig(learning_rate=2e-3, schedule="constant", warmup_steps=20,
                              weight_decay=0.0, ema_decay=0.0),
    )
    write_synthetic_dataset(tmp_path, 2, config.data.synthetic_episode_len, seed=3)
    dataset = ChunkDataset.from_config(config.data, str(tmp_path), feature_source_for(config))
    assert len(dataset) == 8
    batch = {k: jnp.asarray(v) for k, v in dataset.batch_at(0, 8, seed=0).items()}

    expert = ActionExpert(config.model, config.flow)
    optimizer = make_optimizer(config.optim, NUM_STEPS)
    state = create_train_state(
        expert.init(jax.random.key(0), config.data.chunk_len, config.data.num_context_tokens),
        optimizer)
    step = jax.jit(make_train_step(expert, optimizer, ema_decay=0.0), donate_argnums=0)

    def run(state, _):
        state, metrics = step(state, batch, jax.random.key(1))
        return state, metrics["loss"]

    state, losses = jax.lax.scan(run, state, None, length=NUM_STEPS)
    losses = np.asarray(losses)
    assert np.all(np.isfinite(losses))
    first, last = losses[:20].mean(), losses[-20:].mean()
    assert last < first / 10, (first, last)

    # Sampled chunks land on each observation's own chunk (normalised units, data var ~ 1).
    sampled = expert.sample(state.params, batch, jax.random.key(2), config.data.chunk_len)
    error = float(masked_mse(sampled, batch["actions"], batch["action_mask"]))
    spread = float(masked_mse(jnp.zeros_like(batch["actions"]), batch["actions"],
                              batch["action_mask"]))
    print(f"loss {first:.4f} -> {last:.4f}; sample mse {error:.4f} vs spread {spread:.4f}")
    assert error < 0.05 * spread, (error, spread)


@pytest.mark.slow  # a second training run; the RTC loss itself is pinned in test_flow.py
def test_training_rtc_loss_is_finite_and_falls():
    """A few dozen steps of the tiny model with training-time real-time chunking on: the
    prefix-masked loss stays finite and falls, and the step reports the delays it drew."""
    base = get_train_config("debug")
    flow = dataclasses.replace(base.flow, training_rtc=True, rtc_max_delay=5)
    config = dataclasses.replace(
        base, flow=flow,
        optim=OptimizerConfig(learning_rate=2e-3, schedule="constant", warmup_steps=5,
                              weight_decay=0.0, ema_decay=0.0))
    config.validate()
    model, chunk, num_steps = config.model, config.data.chunk_len, 60
    keys = jax.random.split(jax.random.key(4), 3)
    phase = jax.random.uniform(keys[0], (8, 1, 1), maxval=6.0)
    time = jnp.arange(chunk, dtype=jnp.float32)[None, :, None] / chunk
    dims = jnp.arange(model.action_dim, dtype=jnp.float32)[None, None, :]
    batch = {"actions": jnp.sin(phase + 3.0 * time + 0.3 * dims),  # smooth chunks, one per phase
             "action_mask": jnp.ones((8, model.action_dim), bool),
             "context_tokens": jax.random.normal(keys[1], (8, 4, model.context_dim)),
             "context_mask": jnp.ones((8, 4), bool),
             "proprio": jnp.sin(phase[:, 0] + 0.3 * dims[0])}

    expert = ActionExpert(config.model, config.flow)
    optimizer = make_optimizer(config.optim, num_steps)
    state = create_train_state(expert.init(keys[2], chunk, 4), optimizer)
    step = jax.jit(make_train_step(expert, optimizer, ema_decay=0.0), donate_argnums=0)

    def run(state, _):
        state, metrics = step(state, batch, jax.random.key(5))
        return state, (metrics["loss"], metrics["rtc_delay_mean"])

    _, (losses, delays) = jax.lax.scan(run, state, None, length=num_steps)
    losses, delays = np.asarray(losses), np.asarray(delays)
    assert np.all(np.isfinite(losses))
    assert 0.0 < delays.mean() < 5.0  # U{0..5} over 8 examples, mean 2.5
    first, last = losses[:10].mean(), losses[-10:].mean()
    assert last < 0.5 * first, (first, last)
