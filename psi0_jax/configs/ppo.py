"""Typed, frozen config for PPO (System-0's trainer) and a small registry of named runs.

Every field carries a comment; `validate()` rejects out-of-range values before anything is traced
or allocated, with a message naming the field. Fields that a sweep may vary inside one compiled
program (learning rate, loss weights, discounting) are copied into `psi0_jax.system0.ppo.PPOHParams`;
everything else shapes the program and is static.
"""

from __future__ import annotations

import dataclasses
import math

from psi0_jax.configs.base import Registry, check, check_choice

LR_SCHEDULES = ("constant", "linear", "adaptive_kl")
ACTIVATIONS = ("tanh", "relu", "elu", "silu", "gelu")


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """One PPO run: rollout shape, optimisation, loss weights, networks."""

    # --- rollout -----------------------------------------------------------------------------
    num_envs: int = 64  # parallel worlds stepped together (the vmapped batch B)
    unroll_length: int = 16  # env steps per world between updates (the rollout length T)
    episode_length: int = 1000  # time limit in env steps; reaching it truncates (and bootstraps)
    action_repeat: int = 1  # env steps taken with each action (the episode wrapper repeats it)
    # --- optimisation ------------------------------------------------------------------------
    num_updates: int = 100  # rollout + SGD iterations in `train`; env steps = num_updates * B * T
    update_epochs: int = 4  # passes over each rollout batch
    num_minibatches: int = 4  # minibatches per pass; must divide num_envs * unroll_length
    learning_rate: float = 3e-4  # Adam step size at the start of training
    # "adaptive_kl": after every minibatch, divide the step size by lr_adapt_factor when the
    # policy's KL from the behaviour policy exceeds 2 * desired_kl and multiply it when the KL is
    # below desired_kl / 2 (rsl_rl's rule, which legged_gym's locomotion runs train with).
    lr_schedule: str = "constant"  # "constant", "linear" decay to 0, or "adaptive_kl"
    desired_kl: float = 0.01  # adaptive_kl: the KL per minibatch the step size steers toward
    lr_adapt_factor: float = 1.5  # adaptive_kl: multiplicative change of the step size
    min_learning_rate: float = 1e-5  # adaptive_kl: floor of the step size
    max_learning_rate: float = 1e-2  # adaptive_kl: ceiling of the step size
    adam_eps: float = 1e-5  # Adam epsilon (1e-5, not 1e-8, is the PPO habit: calmer early steps)
    max_grad_norm: float = 0.5  # global-norm gradient clipping; 0 disables
    # Separate clips: the critic's gradient (value targets in return units) is often many times
    # the actor's, so one shared clip mostly shrinks the actor's step. Either > 0 replaces
    # max_grad_norm by a clip per network (0 on one of them leaves that network unclipped).
    actor_max_grad_norm: float = 0.0  # global-norm clip of the actor's gradient alone
    critic_max_grad_norm: float = 0.0  # global-norm clip of the critic's gradient alone
    # --- returns -----------------------------------------------------------------------------
    gamma: float = 0.99  # discount per env step
    gae_lambda: float = 0.95  # GAE lambda: 0 = one-step TD, 1 = Monte-Carlo
    reward_scaling: float = 1.0  # rewards are multiplied by this before GAE (logged returns are not)
    # --- loss --------------------------------------------------------------------------------
    clip_eps: float = 0.2  # PPO ratio clip: the surrogate ignores ratios outside [1-eps, 1+eps]
    value_clip_eps: float = 0.0  # clip value updates to +-eps around the rollout value; 0 disables
    entropy_coef: float = 1e-3  # weight of the entropy bonus (subtracted from the loss)
    value_coef: float = 0.5  # weight of the value loss
    normalize_advantages: bool = True  # z-score advantages within each minibatch
    # --- observations ------------------------------------------------------------------------
    normalize_observations: bool = True  # running mean/std (Welford) over every rollout's obs
    obs_clip: float = 10.0  # normalised obs are clipped to +-obs_clip; 0 disables
    actor_obs_key: str = "state"  # dict observations: what the actor (and the robot) sees
    critic_obs_key: str = "privileged_state"  # dict observations: what the critic sees in sim
    # --- networks ----------------------------------------------------------------------------
    actor_hidden_sizes: tuple[int, ...] = (64, 64)  # actor MLP widths
    critic_hidden_sizes: tuple[int, ...] = (64, 64)  # critic MLP widths
    activation: str = "tanh"  # hidden activation of both MLPs
    init_log_std: float = 0.0  # log of the policy's initial (pre-tanh) action std
    min_std: float = 1e-3  # floor on the policy std, keeps log-probs finite late in training
    # --- devices -----------------------------------------------------------------------------
    num_devices: int = 1  # local devices the worlds are split over (params replicated); 0 = all
    # --- randomness --------------------------------------------------------------------------
    seed: int = 0  # root seed for drivers: `train(jax.random.PRNGKey(config.seed))`

    @property
    def batch_size(self) -> int:
        """Transitions per update (one rollout of every world)."""
        return self.num_envs * self.unroll_length

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

    @property
    def env_steps_per_update(self) -> int:
        return self.batch_size * self.action_repeat

    @property
    def total_env_steps(self) -> int:
        return self.num_updates * self.env_steps_per_update

    @property
    def num_optimizer_steps(self) -> int:
        """Gradient steps over the whole run (the linear schedule decays over these)."""
        return self.num_updates * self.update_epochs * self.num_minibatches

    def validate(self) -> None:
        for name in ("num_envs", "unroll_length", "episode_length", "action_repeat",
                     "num_updates", "update_epochs", "num_minibatches"):
            value = getattr(self, name)
            check(isinstance(value, int) and value > 0, name, f"must be a positive int, got {value!r}")
        check(self.batch_size % self.num_minibatches == 0, "num_minibatches",
              f"num_envs * unroll_length = {self.batch_size} is not divisible by "
              f"num_minibatches = {self.num_minibatches}")
        check(self.minibatch_size >= 2, "num_minibatches",
              f"leaves {self.minibatch_size} sample per minibatch; advantage z-scoring needs >= 2")
        check(math.isfinite(self.learning_rate) and self.learning_rate > 0, "learning_rate",
              f"must be positive, got {self.learning_rate}")
        check_choice(self.lr_schedule, LR_SCHEDULES, "lr_schedule")
        if self.lr_schedule == "adaptive_kl":
            check(math.isfinite(self.desired_kl) and self.desired_kl > 0, "desired_kl",
                  f"must be positive, got {self.desired_kl}")
            check(self.lr_adapt_factor > 1, "lr_adapt_factor",
                  f"must exceed 1, got {self.lr_adapt_factor}")
            check(0 < self.min_learning_rate <= self.learning_rate <= self.max_learning_rate,
                  "learning_rate", f"{self.learning_rate} must lie within [min_learning_rate, "
                  f"max_learning_rate] = [{self.min_learning_rate}, {self.max_learning_rate}]")
        check(self.adam_eps > 0, "adam_eps", f"must be positive, got {self.adam_eps}")
        check(self.max_grad_norm >= 0, "max_grad_norm", f"must be >= 0, got {self.max_grad_norm}")
        for name in ("actor_max_grad_norm", "critic_max_grad_norm"):
            check(getattr(self, name) >= 0, name, f"must be >= 0, got {getattr(self, name)}")
        check(0.0 < self.gamma <= 1.0, "gamma", f"must lie in (0, 1], got {self.gamma}")
        check(0.0 <= self.gae_lambda <= 1.0, "gae_lambda", f"must lie in [0, 1], got {self.gae_lambda}")
        check(math.isfinite(self.reward_scaling) and self.reward_scaling > 0, "reward_scaling",
              f"must be positive, got {self.reward_scaling}")
        check(self.clip_eps > 0, "clip_eps", f"must be positive, got {self.clip_eps}")
        check(self.value_clip_eps >= 0, "value_clip_eps", f"must be >= 0, got {self.value_clip_eps}")
        check(self.entropy_coef >= 0, "entropy_coef", f"must be >= 0, got {self.entropy_coef}")
        check(self.value_coef >= 0, "value_coef", f"must be >= 0, got {self.value_coef}")
        check(self.obs_clip >= 0, "obs_clip", f"must be >= 0, got {self.obs_clip}")
        check(bool(self.actor_obs_key), "actor_obs_key", "must be a non-empty observation key")
        check(bool(self.critic_obs_key), "critic_obs_key", "must be a non-empty observation key")
        for name in ("actor_hidden_sizes", "critic_hidden_sizes"):
            sizes = getattr(self, name)
            check(isinstance(sizes, tuple) and all(isinstance(s, int) and s > 0 for s in sizes),
                  name, f"must be a tuple of positive ints, got {sizes!r}")
        check_choice(self.activation, ACTIVATIONS, "activation")
        check(self.min_std > 0, "min_std", f"must be positive, got {self.min_std}")
        check(math.exp(self.init_log_std) > self.min_std, "init_log_std",
              f"initial std exp({self.init_log_std}) must exceed min_std = {self.min_std}")
        check(isinstance(self.num_devices, int) and self.num_devices >= 0, "num_devices",
              f"must be an int >= 0 (0 = all local devices), got {self.num_devices!r}")
        if self.num_devices > 0:  # 0 is checked once the device count is known
            self.check_device_count(self.num_devices)

    def check_device_count(self, num_devices: int) -> None:
        """Every device must hold the same number of worlds and the same share of every
        minibatch, or the replicated learners would diverge."""
        check(self.num_envs % num_devices == 0, "num_devices",
              f"num_envs = {self.num_envs} worlds cannot be split over {num_devices} devices; "
              f"num_envs must be a multiple of {num_devices} (e.g. "
              f"{-(-self.num_envs // num_devices) * num_devices}), or num_devices a divisor "
              f"of {self.num_envs}")
        check(self.minibatch_size % num_devices == 0, "num_devices",
              f"minibatch_size = num_envs * unroll_length / num_minibatches = "
              f"{self.minibatch_size} cannot be split over {num_devices} devices; it must be a "
              f"multiple of {num_devices} (change num_minibatches or unroll_length)")


PPO_CONFIGS: Registry[PPOConfig] = Registry("ppo")


@PPO_CONFIGS.register("debug")
def _debug() -> PPOConfig:
    """Shrunken run that compiles and finishes in seconds on CPU (smoke tests)."""
    return PPOConfig(num_envs=8, unroll_length=8, episode_length=32, num_updates=2,
                     update_epochs=2, num_minibatches=2, actor_hidden_sizes=(16,),
                     critic_hidden_sizes=(16,))


@PPO_CONFIGS.register("point_mass")
def _point_mass() -> PPOConfig:
    """The toy reach task of `psi0_jax.system0.toy_envs`: learns in well under a minute on CPU."""
    return PPOConfig(num_envs=32, unroll_length=25, episode_length=50, num_updates=60,
                     update_epochs=4, num_minibatches=4, learning_rate=3e-3, gamma=0.95,
                     entropy_coef=1e-3, actor_hidden_sizes=(32, 32), critic_hidden_sizes=(32, 32),
                     init_log_std=-0.5)
