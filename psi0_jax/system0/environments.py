"""The environments a System-0 config names, and their per-world model randomisation: what
training, sweeps, evaluation and the benchmarks build their worlds from."""

from __future__ import annotations

import dataclasses

from brax.envs.base import Env

from psi0_jax.configs.rl import RLConfig
from psi0_jax.envs.g1.randomize import make_randomization_fn
from psi0_jax.system0 import ppo
from psi0_jax.system0.locomotion import G1LocomotionEnv
from psi0_jax.system0.toy_envs import PointMassReach


def make_env(config: RLConfig) -> Env:
    """The raw, unbatched environment a config names (PPO adds vmap, time limit, auto-reset)."""
    if config.env_name == "g1_locomotion":
        return G1LocomotionEnv(config.g1)
    return PointMassReach(**dataclasses.asdict(config.point_mass))


def make_randomization(config: RLConfig) -> ppo.RandomizationFn | None:
    """Per-world model randomisation for PPO's vmapped worlds (brax's convention), or None."""
    if config.env_name != "g1_locomotion" or not config.domain_randomization:
        return None
    return make_randomization_fn(config.g1.randomization)
