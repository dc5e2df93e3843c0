"""PPO as pure JAX: one update = rollout scan -> GAE -> epochs x minibatches scans.

Entry points (all take a raw, unbatched brax `Env`; wrapping happens here):

- `make_train(env, config) -> train(key, hparams=None) -> (TrainState, metrics)`: the whole run
  as ONE jitted program (init + `lax.scan` over `config.num_updates` updates). Because it is a
  pure function of its inputs, `jax.vmap(train)(keys)` trains several seeds in one compiled run,
  and `jax.vmap(train)(keys, sweep_hparams(config, learning_rate=[...]))` sweeps a hyperparameter.
- `make_init(env, config)` and `make_update_step(env, config, updates_per_call)`: the same program
  cut into jitted chunks (the train state is donated), so a long run can log, checkpoint and stop
  from Python between chunks without host callbacks inside the program.

Choices worth knowing:

- Hyperparameters that a sweep varies travel as traced scalars in `PPOHParams`, which lives in the
  `TrainState`; the optimiser is rebuilt from them inside every update (a pure function, so this
  costs nothing at run time). Everything that shapes the program stays in the static config.
- Time limits bootstrap: `FreshAutoResetWrapper` keeps each world's pre-reset observation, and
  GAE gets V(cut-off state) at truncated steps (see `psi0_jax.rl.gae`).
- Auto-reset draws a *fresh* initial state (brax's `AutoResetWrapper` replays the first one it
  ever saw, so every episode of a world would start alike). This costs one reset per step for
  every world, selected with `where`; for MJX that is one `forward` next to `n_frames` steps.
- Observation statistics are updated with each rollout before the SGD epochs (brax's order);
  old values for GAE are recomputed under the new statistics so the critic's targets and inputs
  agree, while old log-probs stay those of the behaviour policy that actually acted.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from brax.envs.base import Env, State
from brax.training.acme import running_statistics
from jaxtyping import Array, Float, Int

from psi0_jax.configs.ppo import PPOConfig
from psi0_jax.envs.wrappers import wrap_for_training
from psi0_jax.rl.gae import compute_gae
from psi0_jax.rl.networks import ActorCritic, ActorCriticParams, Observation, make_actor_critic

Metrics = dict[str, Array]
RandomizationFn = Callable[..., tuple[Any, Any]]  # (sys, rng=[worlds] keys) -> (sys batch, in_axes)

# ----------------------------------------------------------------------------------------------
# State
# ----------------------------------------------------------------------------------------------


@flax.struct.dataclass
class PPOHParams:
    """Hyperparameters that may differ between members of one vmapped sweep (traced scalars)."""

    learning_rate: Float[Array, ""]
    clip_eps: Float[Array, ""]
    entropy_coef: Float[Array, ""]
    value_coef: Float[Array, ""]
    gamma: Float[Array, ""]
    gae_lambda: Float[Array, ""]
    reward_scaling: Float[Array, ""]

    @classmethod
    def from_config(cls, config: PPOConfig) -> PPOHParams:
        return cls(**{f.name: jnp.asarray(getattr(config, f.name), jnp.float32)
                      for f in dataclasses.fields(cls)})


def sweep_hparams(config: PPOConfig, **values: Sequence[float]) -> PPOHParams:
    """Stack hyperparameters for `jax.vmap(train)(keys, hparams)`: each named field takes its list
    (all lists the same length N), the others repeat the config's value. Every member is
    validated as a config, so a bad sweep value fails here with the field's name."""
    names = {f.name for f in dataclasses.fields(PPOHParams)}
    unknown = set(values) - names
    if unknown:
        raise ValueError(f"sweep_hparams: {sorted(unknown)} cannot vary inside one program; "
                         f"sweepable fields are {sorted(names)}")
    lengths = {len(v) for v in values.values()}
    if len(lengths) != 1:
        raise ValueError(f"sweep_hparams: every swept field needs the same number of values, "
                         f"got {({k: len(v) for k, v in values.items()})}")
    (size,) = lengths
    members = [dataclasses.replace(config, **{k: v[i] for k, v in values.items()})
               for i in range(size)]
    for member in members:
        member.validate()
    return jax.tree.map(lambda *leaves: jnp.stack(leaves),
                        *[PPOHParams.from_config(m) for m in members])


@flax.struct.dataclass
class TrainState:
    """Everything one PPO run carries from update to update."""

    params: ActorCriticParams
    opt_state: optax.OptState
    obs_stats: running_statistics.RunningStatisticsState  # identity (0, 1) if not normalising
    env_state: State  # batched over num_envs worlds
    hparams: PPOHParams
    key: Array  # root key of the run; update k uses fold_in(key, k)
    update_step: Int[Array, ""]  # updates done so far


@flax.struct.dataclass
class Batch:
    """Flat (T*B-long, or minibatch-long) training samples for the PPO loss."""

    obs: Observation
    raw_action: Float[Array, "N A"]  # pre-tanh action the behaviour policy sampled
    log_prob: Float[Array, " N"]  # its log-prob under the behaviour policy
    value: Float[Array, " N"]  # V(obs) before this update (for value clipping)
    advantage: Float[Array, " N"]
    target: Float[Array, " N"]  # GAE return, the value target


# ----------------------------------------------------------------------------------------------
# Losses (pure, each returns (loss, metrics))
# ----------------------------------------------------------------------------------------------


def clipped_surrogate_loss(
    log_prob: Float[Array, " N"], old_log_prob: Float[Array, " N"],
    advantage: Float[Array, " N"], clip_eps: float | Array,
) -> tuple[Array, Metrics]:
    """PPO's pessimistic clipped objective, negated into a loss."""
    log_ratio = log_prob - old_log_prob
    ratio = jnp.exp(log_ratio)
    unclipped = ratio * advantage
    clipped = jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * advantage
    loss = -jnp.mean(jnp.minimum(unclipped, clipped))
    # KL(old || new) estimated as E[(r - 1) - log r]: unbiased and never negative.
    approx_kl = jnp.mean((ratio - 1.0) - log_ratio)
    clip_fraction = jnp.mean((jnp.abs(ratio - 1.0) > clip_eps).astype(jnp.float32))
    return loss, {"approx_kl": approx_kl, "clip_fraction": clip_fraction}


def value_loss(
    value: Float[Array, " N"], old_value: Float[Array, " N"], target: Float[Array, " N"],
    clip_eps: float = 0.0,
) -> tuple[Array, Metrics]:
    """0.5 * mean squared error to the GAE target; with `clip_eps` > 0 (static), the pessimistic
    max with the error of a value update clipped to +-clip_eps around `old_value`."""
    squared_error = (value - target) ** 2
    if clip_eps > 0:
        clipped_value = old_value + jnp.clip(value - old_value, -clip_eps, clip_eps)
        squared_error = jnp.maximum(squared_error, (clipped_value - target) ** 2)
    loss = 0.5 * jnp.mean(squared_error)
    return loss, {}


def ppo_loss(
    params: ActorCriticParams,
    networks: ActorCritic,
    obs_stats: running_statistics.NestedMeanStd,
    batch: Batch,
    hparams: PPOHParams,
    key: Array,
    *,
    normalize_advantages: bool = True,
    value_clip_eps: float = 0.0,
) -> tuple[Array, Metrics]:
    """policy loss + value_coef * value loss - entropy_coef * entropy, on one minibatch.

    The entropy of a tanh-squashed Gaussian has no closed form; brax's distribution estimates it
    from one sample drawn with `key`.
    """
    dist = networks.action_distribution
    dist_params = networks.distribution_params(params.actor, obs_stats, batch.obs)
    log_prob = dist.log_prob(dist_params, batch.raw_action)
    value = networks.value(params.critic, obs_stats, batch.obs)

    advantage = batch.advantage
    if normalize_advantages:
        advantage = (advantage - advantage.mean()) / (advantage.std() + 1e-8)
    policy_loss, policy_metrics = clipped_surrogate_loss(log_prob, batch.log_prob, advantage,
                                                         hparams.clip_eps)
    v_loss, _ = value_loss(value, batch.value, batch.target, value_clip_eps)
    entropy = jnp.mean(dist.entropy(dist_params, key))
    total = policy_loss + hparams.value_coef * v_loss - hparams.entropy_coef * entropy
    return total, {
        "loss/total": total,
        "loss/policy": policy_loss,
        "loss/value": v_loss,
        "policy/entropy": entropy,
        "policy/approx_kl": policy_metrics["approx_kl"],
        "policy/clip_fraction": policy_metrics["clip_fraction"],
    }


# ----------------------------------------------------------------------------------------------
# The program
# ----------------------------------------------------------------------------------------------


def explained_variance(prediction: Array, target: Array) -> Array:
    """1 - Var(target - prediction) / Var(target): 1 is perfect, 0 is no better than a constant."""
    return 1.0 - jnp.var(target - prediction) / (jnp.var(target) + 1e-8)


@dataclasses.dataclass(frozen=True, eq=False)
class PPOProgram:
    """The static parts of one PPO run (env, networks, config) and its two pure functions."""

    env: Env  # wrapped: batched, time-limited, auto-resetting
    networks: ActorCritic
    config: PPOConfig
    obs_spec: Any  # one unbatched observation as ShapeDtypeStructs

    def optimizer(self, hparams: PPOHParams) -> optax.GradientTransformation:
        cfg = self.config
        total_steps = cfg.num_optimizer_steps

        def learning_rate(count: Array) -> Array:
            if cfg.lr_schedule == "linear":
                return hparams.learning_rate * jnp.maximum(1.0 - count / total_steps, 0.0)
            return hparams.learning_rate * jnp.ones_like(count, jnp.float32)

        adam = optax.adam(learning_rate, eps=cfg.adam_eps)
        if cfg.max_grad_norm > 0:
            return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), adam)
        return adam

    def learning_rate_at(self, hparams: PPOHParams, update_step: Array) -> Array:
        cfg = self.config
        if cfg.lr_schedule == "linear":
            done = update_step * cfg.update_epochs * cfg.num_minibatches / cfg.num_optimizer_steps
            return hparams.learning_rate * jnp.maximum(1.0 - done, 0.0)
        return hparams.learning_rate

    # --- init --------------------------------------------------------------------------------
    def init(self, key: Array, hparams: PPOHParams | None = None) -> TrainState:
        key = _raw_key(key)
        if hparams is None:
            hparams = PPOHParams.from_config(self.config)
        params_key, env_key, run_key = jax.random.split(key, 3)
        del key
        zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), self.obs_spec)
        params = self.networks.init(params_key, zeros)
        env_state = self.env.reset(jax.random.split(env_key, self.config.num_envs))
        obs_stats = running_statistics.init_state(self.networks.normalizer_inputs(self.obs_spec))
        return TrainState(
            params=params,
            opt_state=self.optimizer(hparams).init(params),
            obs_stats=obs_stats,
            env_state=env_state,
            hparams=hparams,
            key=run_key,
            update_step=jnp.zeros((), jnp.int32),
        )

    # --- one update --------------------------------------------------------------------------
    def update(self, state: TrainState) -> tuple[TrainState, Metrics]:
        cfg, nets, hp = self.config, self.networks, state.hparams
        dist = nets.action_distribution
        update_key = jax.random.fold_in(state.key, state.update_step)
        rollout_key, sgd_key = jax.random.split(update_key)
        del update_key

        # 1. Rollout: T steps of every world under the current (behaviour) policy.
        def env_step(env_state: State, step_key: Array):
            obs = env_state.obs
            dist_params = nets.distribution_params(state.params.actor, state.obs_stats, obs)
            raw_action = dist.sample_no_postprocessing(dist_params, step_key)
            next_state = self.env.step(env_state, dist.postprocess(raw_action))
            record = {
                "obs": obs,
                "raw_action": raw_action,
                "log_prob": dist.log_prob(dist_params, raw_action),
                "reward": next_state.reward,
                "done": next_state.done,
                "truncation": next_state.info["truncation"],
                "pre_reset_obs": next_state.info["pre_reset_obs"],
                # Totals of the episode that ended on this step (read where done).
                "episode_return": next_state.info["episode_metrics"]["sum_reward"],
                "episode_length": next_state.info["episode_metrics"]["length"],
                "env_metrics": next_state.metrics,
            }
            return next_state, record

        step_keys = jax.random.split(rollout_key, cfg.unroll_length)
        env_state, rollout = jax.lax.scan(env_step, state.env_state, step_keys)  # leaves [T, B]

        # 2. Observation statistics, then old values under them.
        obs_stats = state.obs_stats
        if cfg.normalize_observations:
            obs_stats = running_statistics.update(obs_stats, nets.normalizer_inputs(rollout["obs"]))
        critic = lambda obs: nets.value(state.params.critic, obs_stats, obs)
        values = critic(rollout["obs"])  # [T, B]
        bootstrap_value = critic(env_state.obs)  # [B]
        truncation_values = critic(rollout["pre_reset_obs"])  # [T, B]; used where truncated

        # 3. Advantages.
        advantages, targets = compute_gae(
            rewards=rollout["reward"] * hp.reward_scaling,
            values=values,
            dones=rollout["done"],
            truncations=rollout["truncation"],
            bootstrap_value=bootstrap_value,
            gamma=hp.gamma,
            lam=hp.gae_lambda,
            truncation_values=truncation_values,
        )
        flat = lambda x: jnp.reshape(x, (cfg.batch_size,) + x.shape[2:])
        batch = Batch(
            obs=jax.tree.map(flat, rollout["obs"]),
            raw_action=flat(rollout["raw_action"]),
            log_prob=flat(rollout["log_prob"]),
            value=flat(values),
            advantage=flat(advantages),
            target=flat(targets),
        )

        # 4. Epochs x minibatches of SGD.
        optimizer = self.optimizer(hp)
        loss_fn = lambda params, minibatch, key: ppo_loss(
            params, nets, obs_stats, minibatch, hp, key,
            normalize_advantages=cfg.normalize_advantages, value_clip_eps=cfg.value_clip_eps)
        grad_fn = jax.value_and_grad(loss_fn, has_aux=True)

        def minibatch_step(carry, inputs):
            params, opt_state = carry
            minibatch, key = inputs
            (_, metrics), grads = grad_fn(params, minibatch, key)
            updates, opt_state = optimizer.update(grads, opt_state, params)
            params = optax.apply_updates(params, updates)
            metrics["optim/grad_norm"] = optax.tree.norm(grads)
            return (params, opt_state), metrics

        def epoch(carry, epoch_key):
            perm_key, loss_key = jax.random.split(epoch_key)
            order = jax.random.permutation(perm_key, cfg.batch_size)
            shuffled = jax.tree.map(
                lambda x: jnp.reshape(x[order], (cfg.num_minibatches, cfg.minibatch_size)
                                      + x.shape[1:]),
                batch)
            loss_keys = jax.random.split(loss_key, cfg.num_minibatches)
            return jax.lax.scan(minibatch_step, carry, (shuffled, loss_keys))

        (params, opt_state), sgd_metrics = jax.lax.scan(
            epoch, (state.params, state.opt_state), jax.random.split(sgd_key, cfg.update_epochs))

        # 5. Metrics: SGD means, episodes that finished in this rollout, env term means.
        metrics = {name: jnp.mean(value) for name, value in sgd_metrics.items()}
        finished = rollout["done"]
        num_finished = jnp.sum(finished)
        per_episode = lambda x: jnp.where(num_finished > 0,
                                          jnp.sum(x * finished) / jnp.maximum(num_finished, 1.0),
                                          jnp.nan)
        metrics["episode/return"] = per_episode(rollout["episode_return"])  # NaN: none finished
        metrics["episode/length"] = per_episode(rollout["episode_length"])
        metrics["episode/count"] = num_finished
        metrics["episode/truncated_fraction"] = jnp.sum(rollout["truncation"]) / jnp.maximum(
            num_finished, 1.0)
        metrics["value/explained_variance"] = explained_variance(batch.value, batch.target)
        metrics["value/mean_target"] = jnp.mean(batch.target)
        metrics["rollout/reward"] = jnp.mean(rollout["reward"])
        for name, value in rollout["env_metrics"].items():
            metrics[name] = jnp.mean(value)
        metrics["optim/learning_rate"] = self.learning_rate_at(hp, state.update_step)
        # float32: exact to 2**24 steps, then a relative error below 1e-7; for logging only.
        metrics["env_steps"] = ((state.update_step + 1).astype(jnp.float32)
                                * cfg.env_steps_per_update)

        new_state = state.replace(params=params, opt_state=opt_state, obs_stats=obs_stats,
                                  env_state=env_state, update_step=state.update_step + 1)
        return new_state, metrics

    def run(self, state: TrainState, num_updates: int) -> tuple[TrainState, Metrics]:
        """`num_updates` updates in one scan; metrics gain a leading [num_updates] axis."""
        return jax.lax.scan(lambda s, _: self.update(s), state, None, length=num_updates)

    def policy_params(self, state: TrainState):
        """Deployment parameters (actor + its input statistics) from a train state."""
        return self.networks.policy_params(state.params, state.obs_stats)


def _raw_key(key: Array) -> Array:
    """brax's wrappers read batch shapes off `rng.shape[:-1]`, so keys travel as raw uint32."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        return jax.random.key_data(key)
    return key


def make_program(
    env: Env, config: PPOConfig, randomization_fn: RandomizationFn | None = None
) -> PPOProgram:
    """Validate the config, wrap the env and build the networks (nothing is traced yet).
    `randomization_fn(sys, rng) -> (sys_batch, in_axes)` gives each world its own model
    (domain randomisation, brax's convention); the batch of keys fixes the number of worlds."""
    config.validate()
    obs_spec = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs
    networks = make_actor_critic(obs_spec, env.action_size, config)
    if randomization_fn is not None:
        world_keys = jax.random.split(jax.random.PRNGKey(config.seed), config.num_envs)
        randomization_fn = functools.partial(randomization_fn, rng=world_keys)
    wrapped = wrap_for_training(env, config.episode_length, config.action_repeat, randomization_fn)
    return PPOProgram(env=wrapped, networks=networks, config=config, obs_spec=obs_spec)


def make_init(
    env: Env, config: PPOConfig, randomization_fn: RandomizationFn | None = None
) -> Callable[..., TrainState]:
    """Jitted `init(key, hparams=None) -> TrainState`."""
    return jax.jit(make_program(env, config, randomization_fn).init)


def make_update_step(
    env: Env, config: PPOConfig, updates_per_call: int = 1,
    randomization_fn: RandomizationFn | None = None,
) -> Callable[[TrainState], tuple[TrainState, Metrics]]:
    """Jitted `step(state) -> (state, metrics)` running `updates_per_call` updates; the input
    state is donated, so do not reuse it. Metrics have a leading [updates_per_call] axis."""
    if updates_per_call <= 0:
        raise ValueError(f"updates_per_call must be positive, got {updates_per_call}")
    program = make_program(env, config, randomization_fn)
    return jax.jit(lambda state: program.run(state, updates_per_call), donate_argnums=0)


def make_train(
    env: Env, config: PPOConfig, randomization_fn: RandomizationFn | None = None
) -> Callable[..., tuple[TrainState, Metrics]]:
    """Jitted `train(key, hparams=None) -> (final TrainState, metrics [num_updates])`."""
    program = make_program(env, config, randomization_fn)

    def train(key: Array, hparams: PPOHParams | None = None) -> tuple[TrainState, Metrics]:
        return program.run(program.init(key, hparams), config.num_updates)

    return jax.jit(train)


def metrics_to_numpy(metrics: Metrics) -> dict[str, np.ndarray]:
    """Device metrics to host arrays (one transfer), for logging between jitted chunks."""
    return {name: np.asarray(value) for name, value in jax.device_get(metrics).items()}
