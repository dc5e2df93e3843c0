"""Asymmetric actor-critic for PPO (flax linen).

- The actor reads `obs[actor_obs_key]` (default "state": what the real robot can measure); the
  critic reads `obs[critic_obs_key]` (default "privileged_state": simulator-only quantities such
  as contact forces or pushes). The critic only exists at training time, so it may look at
  anything; the actor must not. An array observation feeds both.
- The policy is a tanh-squashed Gaussian: brax's `NormalTanhDistribution` (it keeps actions in
  [-1, 1] and corrects log-probs for the squashing). Its scale is a learned *state-independent*
  parameter per action dim, not a network output: for locomotion this is the usual choice, as it
  keeps exploration from collapsing in states the critic has barely seen, and `init_log_std`
  sets it directly. Sampling, log-probs and PPO ratios work on the pre-tanh ("raw") action.
- Observations are normalised with running statistics (brax `running_statistics`) *before* the
  networks; the statistics live beside the params, never inside them, so the optimiser leaves
  them alone.
- `ActorCritic.policy(params, obs, key, deterministic)` is the pure deployment function: it takes a
  `PolicyParams` (actor weights + the actor input's mean/std) and nothing from training.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Any

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
from brax.training import distribution
from brax.training.acme import running_statistics
from jaxtyping import Array, Float

from psi0_jax.configs.base import ConfigError
from psi0_jax.configs.ppo import PPOConfig

Params = Any  # a flax variables dict
Observation = Array | Mapping[str, Array]

_ACTIVATIONS: dict[str, Callable[[Array], Array]] = {
    "tanh": nn.tanh, "relu": nn.relu, "elu": nn.elu, "silu": nn.silu, "gelu": nn.gelu,
}


class MLP(nn.Module):
    """Orthogonal-init MLP (sqrt(2) gain in hidden layers, `out_scale` on the last one)."""

    hidden_sizes: tuple[int, ...]
    out_size: int
    activation: str = "tanh"
    out_scale: float = 1.0

    @nn.compact
    def __call__(self, x: Float[Array, "... D"]) -> Float[Array, "... O"]:
        act = _ACTIVATIONS[self.activation]
        for width in self.hidden_sizes:
            x = act(nn.Dense(width, kernel_init=nn.initializers.orthogonal(math.sqrt(2.0)))(x))
        return nn.Dense(self.out_size, kernel_init=nn.initializers.orthogonal(self.out_scale))(x)


def _inverse_softplus(y: float) -> float:
    return y + math.log(-math.expm1(-y))


class Actor(nn.Module):
    """Outputs the parameters brax's `NormalTanhDistribution` expects: [loc, raw scale]."""

    hidden_sizes: tuple[int, ...]
    action_size: int
    activation: str
    init_log_std: float
    min_std: float

    @nn.compact
    def __call__(self, x: Float[Array, "... D"]) -> Float[Array, "... 2A"]:
        # A small last layer starts the policy near loc = 0, so early actions come from the
        # chosen std, not from random weights.
        loc = MLP(self.hidden_sizes, self.action_size, self.activation, out_scale=0.01)(x)
        # The distribution maps raw -> softplus(raw) + min_std; invert that for the initial std.
        raw_init = _inverse_softplus(math.exp(self.init_log_std) - self.min_std)
        raw_scale = self.param("raw_scale", nn.initializers.constant(raw_init),
                               (self.action_size,))
        return jnp.concatenate([loc, jnp.broadcast_to(raw_scale, loc.shape)], axis=-1)


class Critic(nn.Module):
    hidden_sizes: tuple[int, ...]
    activation: str

    @nn.compact
    def __call__(self, x: Float[Array, "... D"]) -> Float[Array, "..."]:
        return MLP(self.hidden_sizes, 1, self.activation, out_scale=1.0)(x)[..., 0]


@flax.struct.dataclass
class ActorCriticParams:
    """What the optimiser updates."""

    actor: Params
    critic: Params


@flax.struct.dataclass
class PolicyParams:
    """Everything deployment needs: actor weights and the actor input's normalisation."""

    actor: Params
    obs_mean: Float[Array, " D"]
    obs_std: Float[Array, " D"]


@dataclasses.dataclass(frozen=True, eq=False)
class ActorCritic:
    """Static description of the two networks and how observations reach them (not a pytree)."""

    actor: Actor
    critic: Critic
    action_distribution: distribution.NormalTanhDistribution
    actor_obs_key: str | None  # None: the observation is a plain array
    critic_obs_key: str | None
    obs_clip: float | None  # clip normalised inputs to +-obs_clip; None disables

    # --- observation plumbing ----------------------------------------------------------------
    def normalizer_inputs(self, obs: Observation) -> Observation:
        """The part of an observation the running statistics track (only what a net reads)."""
        if self.actor_obs_key is None:
            return obs
        keys = dict.fromkeys((self.actor_obs_key, self.critic_obs_key))
        return {key: obs[key] for key in keys}

    def _normalized(self, obs: Observation, stats: running_statistics.NestedMeanStd,
                    key: str | None) -> Array:
        x, mean, std = obs, stats.mean, stats.std
        if key is not None:
            x, mean, std = obs[key], mean[key], std[key]
        return running_statistics.normalize(
            x, running_statistics.NestedMeanStd(mean=mean, std=std), self.obs_clip)

    # --- training-time apply -----------------------------------------------------------------
    def init(self, rng: Array, obs: Observation) -> ActorCriticParams:
        """`obs` is one unbatched observation (zeros will do)."""
        actor_rng, critic_rng = jax.random.split(rng)
        actor_in = obs if self.actor_obs_key is None else obs[self.actor_obs_key]
        critic_in = obs if self.critic_obs_key is None else obs[self.critic_obs_key]
        return ActorCriticParams(actor=self.actor.init(actor_rng, actor_in),
                                 critic=self.critic.init(critic_rng, critic_in))

    def distribution_params(self, actor_params: Params, stats: running_statistics.NestedMeanStd,
                            obs: Observation) -> Float[Array, "... 2A"]:
        return self.actor.apply(actor_params, self._normalized(obs, stats, self.actor_obs_key))

    def value(self, critic_params: Params, stats: running_statistics.NestedMeanStd,
              obs: Observation) -> Float[Array, "..."]:
        return self.critic.apply(critic_params, self._normalized(obs, stats, self.critic_obs_key))

    # --- deployment --------------------------------------------------------------------------
    def policy_params(self, params: ActorCriticParams,
                      stats: running_statistics.NestedMeanStd) -> PolicyParams:
        mean, std = stats.mean, stats.std
        if self.actor_obs_key is not None:
            mean, std = mean[self.actor_obs_key], std[self.actor_obs_key]
        return PolicyParams(actor=params.actor, obs_mean=mean, obs_std=std)

    def policy(self, params: PolicyParams, obs: Observation, key: Array | None = None,
               deterministic: bool = False) -> Float[Array, "... A"]:
        """Action in [-1, 1] for `obs` (a dict, or the actor's input array itself).

        Deterministic mode returns tanh(loc), the squashed Gaussian mean (the usual deployment
        action, though not exactly the squashed distribution's mode); otherwise a sample, which
        needs `key`.
        """
        if isinstance(obs, Mapping):
            obs = obs[self.actor_obs_key]
        stats = running_statistics.NestedMeanStd(mean=params.obs_mean, std=params.obs_std)
        dist_params = self.actor.apply(params.actor, self._normalized(obs, stats, None))
        if deterministic:
            return self.action_distribution.mode(dist_params)
        if key is None:
            raise ValueError("policy(): a stochastic action needs a PRNG key "
                             "(pass key=..., or deterministic=True)")
        return self.action_distribution.sample(dist_params, key)


def make_actor_critic(obs: Observation, action_size: int, config: PPOConfig) -> ActorCritic:
    """Build the networks for observations shaped like `obs` (one unbatched observation, or its
    `jax.eval_shape` spec)."""
    if isinstance(obs, Mapping):
        for field in ("actor_obs_key", "critic_obs_key"):
            key = getattr(config, field)
            if key not in obs:
                raise ConfigError(
                    f"config field {field!r}: observation has no key {key!r}; it has "
                    f"{sorted(obs)}")
        actor_key, critic_key = config.actor_obs_key, config.critic_obs_key
    else:
        actor_key = critic_key = None
    return ActorCritic(
        actor=Actor(config.actor_hidden_sizes, action_size, config.activation,
                    config.init_log_std, config.min_std),
        critic=Critic(config.critic_hidden_sizes, config.activation),
        action_distribution=distribution.NormalTanhDistribution(action_size,
                                                                min_std=config.min_std),
        actor_obs_key=actor_key,
        critic_obs_key=critic_key,
        obs_clip=(config.obs_clip or None) if config.normalize_observations else None,
    )
