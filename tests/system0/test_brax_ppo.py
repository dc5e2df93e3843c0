"""brax's own PPO trains on the env unchanged (slow: it compiles the whole training step)."""

from __future__ import annotations

import functools

import jax
import numpy as np
import pytest

from psi0_jax.configs.envs import get_env_config
from psi0_jax.envs.g1.randomize import make_randomization_fn
from psi0_jax.envs.wrappers import wrap_for_training
from psi0_jax.system0.brax_compat import device_put_replicated
from psi0_jax.system0.locomotion import G1LocomotionEnv


@pytest.mark.slow
def test_brax_ppo_runs_one_iteration(monkeypatch):
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as ppo

    if not hasattr(jax, "device_put_replicated"):  # brax 0.14 calls it; newer jax dropped it
        monkeypatch.setattr(jax, "device_put_replicated", device_put_replicated, raising=False)
    config = get_env_config("debug")
    env = G1LocomotionEnv(config)
    network_factory = functools.partial(
        ppo_networks.make_ppo_networks,
        policy_hidden_layer_sizes=(32,),
        value_hidden_layer_sizes=(32,),
        policy_obs_key="state",  # the actor sees the noisy history ...
        value_obs_key="privileged_state",  # ... the critic what only a simulator knows
    )
    _, params, metrics = ppo.train(
        environment=env,
        num_timesteps=40,
        num_envs=4,
        episode_length=20,
        unroll_length=5,
        batch_size=4,
        num_minibatches=1,
        num_updates_per_batch=1,
        num_evals=1,
        run_evals=False,
        normalize_observations=True,
        wrap_env_fn=wrap_for_training,
        randomization_fn=make_randomization_fn(config.randomization),
        network_factory=network_factory,
        seed=0,
    )
    assert params is not None
    for value in metrics.values():
        assert np.all(np.isfinite(np.asarray(value)))
