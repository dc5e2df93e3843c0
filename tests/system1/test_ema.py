"""The EMA of the weights, which inference uses: its ramped decay and its update."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psi0_jax.configs.registry import get_train_config
from psi0_jax.data.loader import ChunkDataset
from psi0_jax.data.synthetic_egodex import write_synthetic_dataset
from psi0_jax.runs.optimizer import make_optimizer
from psi0_jax.system1.action_expert import ActionExpert
from psi0_jax.system1.state import create_train_state
from psi0_jax.system1.step import ema_decay_at, make_train_step
from psi0_jax.system1.trainer import feature_source_for


@pytest.mark.parametrize("step, expected", [(0, 0.1), (1, 2 / 11), (90, 91 / 100),
                                            (20_000, 0.999)])
def test_ramped_decay(step, expected):
    assert float(ema_decay_at(jnp.int32(step), 0.999, warmup=True)) == pytest.approx(expected)
    assert float(ema_decay_at(jnp.int32(step), 0.999, warmup=False)) == pytest.approx(0.999)


def test_weight_of_the_initial_weights_after_a_short_run():
    # The product of the decays is the initial weights' share of the average: without the ramp
    # a 1,500-step run from scratch still averages in 22% of the untrained weights.
    steps = jnp.arange(1500)
    fixed = float(jnp.prod(jax.vmap(lambda t: ema_decay_at(t, 0.999, False))(steps)))
    ramped = float(jnp.prod(jax.vmap(lambda t: ema_decay_at(t, 0.999, True))(steps)))
    assert fixed == pytest.approx(0.999 ** 1500, rel=1e-3) and fixed > 0.2
    assert ramped < 1e-6


def test_train_step_applies_the_decay_of_its_step(tmp_path):
    config = get_train_config("debug")
    config = dataclasses.replace(config, data=dataclasses.replace(config.data, max_samples=4))
    write_synthetic_dataset(tmp_path, 1, config.data.synthetic_episode_len, seed=0)
    dataset = ChunkDataset.from_config(config.data, str(tmp_path), feature_source_for(config))
    batch = {k: jnp.asarray(v) for k, v in dataset.batch_at(0, 4, seed=0).items()}
    expert = ActionExpert(config.model, config.flow)
    optimizer = make_optimizer(config.optim, 10)
    state = create_train_state(
        expert.init(jax.random.key(0), config.data.chunk_len, config.data.num_context_tokens),
        optimizer)
    # Start the average away from the weights, so the update's mix is visible.
    state = dataclasses.replace(state, ema_params=jax.tree.map(jnp.zeros_like, state.params))
    step = jax.jit(make_train_step(expert, optimizer, 0.999, ema_warmup=True))
    new_state, _ = step(state, batch, jax.random.key(1))
    decay = 0.1  # the ramp's value at step 0
    for ema, params in zip(jax.tree.leaves(new_state.ema_params),
                           jax.tree.leaves(new_state.params), strict=True):
        np.testing.assert_allclose(ema, (1 - decay) * params, rtol=1e-5, atol=1e-7)
