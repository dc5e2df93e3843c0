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
  GAE gets V(cut-off state) at truncated steps (see `psi0_jax.system0.gae`).
- Auto-reset draws a *fresh* initial state (brax's `AutoResetWrapper` replays the first one it
  ever saw, so every episode of a world would start alike). This costs one reset per step for
  every world, selected with `where`; for MJX that is one `forward` next to `n_frames` steps.
- Domain randomisation (`randomization_fn`, brax's contract) draws each world's model from its
  key in `init` and carries it in the world's state (`WorldModelWrapper`), rather than baking
  one model batch into the program as brax's wrapper does: seeds and members of a vmapped
  sweep get worlds of their own, and the models shard with their worlds.
- Observation statistics are updated with each rollout before the SGD epochs (brax's order);
  old values for GAE are recomputed under the new statistics so the critic's targets and inputs
  agree, while old log-probs stay those of the behaviour policy that actually acted.

Several devices (`PPOConfig.num_devices`): the program runs under `jax.shard_map` over a 1-D mesh
axis `worlds`. Each device steps its contiguous slice of the worlds (env state, observations and
rollouts split on their num_envs axis); params, optimiser state, observation statistics and the
run key are replicated, and every device applies the same update because gradients, statistics
and metrics are averaged or summed over the axis. The sharded program computes the same numbers
as the one-device program (up to float summation order), so runs are comparable and resumable
across device counts:

- randomness that spans worlds is drawn for the whole batch and each device keeps its rows
  (`_rows_of_global_draw`), so world b's action noise is the same on 1 or N devices;
- SGD shuffles the whole batch with the one-device permutation and each device takes its
  equal, contiguous share of every minibatch; this costs one all-gather of the flat training
  batch per update (observations, actions, advantages; never the physics state), and every
  device holds that whole batch during SGD.
With one device (the default) none of this is traced and the program is exactly the one above.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from brax.envs.base import Env, State
from brax.training.acme import running_statistics
from jax.sharding import Mesh, NamedSharding, PartitionSpec, SingleDeviceSharding
from jaxtyping import Array, Float, Int

from psi0_jax.configs.base import ConfigError
from psi0_jax.configs.ppo import PPOConfig
from psi0_jax.envs.wrappers import set_curriculum_progress, wrap_for_training
from psi0_jax.system0.gae import compute_gae
from psi0_jax.system0.networks import ActorCritic, ActorCriticParams, Observation, make_actor_critic

Metrics = dict[str, Array]
RandomizationFn = Callable[..., tuple[Any, Any]]  # (sys, rng=[worlds] keys) -> (sys batch, in_axes)
WORLD_AXIS = "worlds"  # the device-mesh axis the worlds are split over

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
    desired_kl: Float[Array, ""]  # read by the adaptive_kl schedule only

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
# Reductions over the world axis (axis_name None: plain jnp, i.e. the one-device program)
# ----------------------------------------------------------------------------------------------


def _mean(x: Array, axis_name: str | None) -> Array:
    """Mean over every element of every shard. Shards are equal-sized, so the mean of the
    per-shard means is the global mean."""
    mean = jnp.mean(x)
    return mean if axis_name is None else jax.lax.pmean(mean, axis_name)


def _sum(x: Array, axis_name: str | None) -> Array:
    total = jnp.sum(x)
    return total if axis_name is None else jax.lax.psum(total, axis_name)


def _var(x: Array, axis_name: str | None) -> Array:
    if axis_name is None:
        return jnp.var(x)
    # Two passes around the global mean: as stable as jnp.var, unlike E[x^2] - E[x]^2.
    return _mean(jnp.square(x - _mean(x, axis_name)), axis_name)


def _local_rows(rows: Array, axis_name: str | None) -> Array:
    """This shard's contiguous block of a [num_envs, ...] array that every shard holds whole."""
    if axis_name is None:
        return rows
    num_rows = rows.shape[0] // jax.lax.axis_size(axis_name)
    return jax.lax.dynamic_slice_in_dim(rows, jax.lax.axis_index(axis_name) * num_rows, num_rows)


def _rows_of_global_draw(draw: Callable[[Any], Any], rows: Any, axis_name: str | None) -> Any:
    """`draw(rows)` for a row-wise random function whose key covers the whole batch, such as a
    Gaussian sample with one key for every world. Per shard, the result is this shard's block
    of the draw over the batch concatenated across `axis_name`, so a world's noise does not
    depend on how many devices share the batch. The shard is tiled up to the global row count
    (a copy at every shard's offset, its own included) and its block is cut back out; the draw
    then costs O(global rows) on every device, negligible beside an env step or an MLP."""
    if axis_name is None:
        return draw(rows)
    num_shards = jax.lax.axis_size(axis_name)
    tiled = jax.tree.map(lambda x: jnp.tile(x, (num_shards,) + (1,) * (x.ndim - 1)), rows)
    num_rows = jax.tree.leaves(rows)[0].shape[0]
    start = jax.lax.axis_index(axis_name) * num_rows
    return jax.tree.map(lambda y: jax.lax.dynamic_slice_in_dim(y, start, num_rows), draw(tiled))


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
    axis_name: str | None = None,
) -> tuple[Array, Metrics]:
    """policy loss + value_coef * value loss - entropy_coef * entropy, on one minibatch.

    The entropy of a tanh-squashed Gaussian has no closed form; brax's distribution estimates it
    from one sample drawn with `key`.

    With `axis_name` (inside `shard_map`), `batch` is this device's equal share of a minibatch
    that spans the axis: advantages are z-scored with the whole minibatch's statistics, the
    returned loss is this share's (its gradient, averaged over the axis, is the gradient of the
    whole minibatch's loss) and the metrics are the whole minibatch's.
    """
    dist = networks.action_distribution
    dist_params = networks.distribution_params(params.actor, obs_stats, batch.obs)
    log_prob = dist.log_prob(dist_params, batch.raw_action)
    value = networks.value(params.critic, obs_stats, batch.obs)

    advantage = batch.advantage
    if normalize_advantages:
        if axis_name is None:
            advantage = (advantage - advantage.mean()) / (advantage.std() + 1e-8)
        else:
            mean = _mean(advantage, axis_name)
            std = jnp.sqrt(_mean(jnp.square(advantage - mean), axis_name))
            advantage = (advantage - mean) / (std + 1e-8)
    policy_loss, policy_metrics = clipped_surrogate_loss(log_prob, batch.log_prob, advantage,
                                                         hparams.clip_eps)
    v_loss, _ = value_loss(value, batch.value, batch.target, value_clip_eps)
    entropy = jnp.mean(_rows_of_global_draw(lambda p: dist.entropy(p, key), dist_params,
                                            axis_name))
    total = policy_loss + hparams.value_coef * v_loss - hparams.entropy_coef * entropy
    metrics = {
        "loss/total": total,
        "loss/policy": policy_loss,
        "loss/value": v_loss,
        "policy/entropy": entropy,
        "policy/approx_kl": policy_metrics["approx_kl"],
        "policy/clip_fraction": policy_metrics["clip_fraction"],
    }
    if axis_name is not None:  # every term is a mean over an equal share: average the shares
        metrics = jax.lax.pmean(metrics, axis_name)
    return total, metrics


# ----------------------------------------------------------------------------------------------
# The program
# ----------------------------------------------------------------------------------------------


def explained_variance(prediction: Array, target: Array, axis_name: str | None = None) -> Array:
    """1 - Var(target - prediction) / Var(target): 1 is perfect, 0 is no better than a constant.
    With `axis_name`, the variances are those of the arrays concatenated across the axis."""
    return 1.0 - _var(target - prediction, axis_name) / (_var(target, axis_name) + 1e-8)


@dataclasses.dataclass(frozen=True, eq=False)
class PPOProgram:
    """The static parts of one PPO run (env, networks, config, devices) and its two pure
    functions, `init` and `run`."""

    env: Env  # wrapped: batched, time-limited, auto-resetting (over one device's worlds)
    networks: ActorCritic
    config: PPOConfig
    obs_spec: Any  # one unbatched observation as ShapeDtypeStructs
    mesh: Mesh | None = None  # 1-D over WORLD_AXIS when the worlds are split; None: one device

    @property
    def axis_name(self) -> str | None:
        """The mesh axis collectives reduce over, or None in the one-device program."""
        return None if self.mesh is None else WORLD_AXIS

    @property
    def num_devices(self) -> int:
        return 1 if self.mesh is None else self.mesh.size

    def state_specs(self) -> TrainState:
        """PartitionSpecs of a train state (a pytree prefix of it): the worlds are split over
        the mesh, everything else is replicated."""
        replicated = PartitionSpec()
        return TrainState(params=replicated, opt_state=replicated, obs_stats=replicated,
                          env_state=PartitionSpec(WORLD_AXIS), hparams=replicated,
                          key=replicated, update_step=replicated)

    def state_shardings(self, abstract_state: TrainState) -> Any:
        """A sharding for every leaf of `abstract_state`: what a checkpoint restores onto."""
        if self.mesh is None:
            device = SingleDeviceSharding(jax.devices()[0])
            return jax.tree.map(lambda _: device, abstract_state)
        return jax.tree.map(
            lambda spec, subtree: jax.tree.map(lambda _: NamedSharding(self.mesh, spec), subtree),
            self.state_specs(), abstract_state, is_leaf=lambda x: isinstance(x, PartitionSpec))

    def optimizer(self, hparams: PPOHParams) -> optax.GradientTransformation:
        cfg = self.config
        total_steps = cfg.num_optimizer_steps

        def clipped_adam(learning_rate: Any) -> optax.GradientTransformation:
            adam = optax.adam(learning_rate, eps=cfg.adam_eps)
            if cfg.actor_max_grad_norm > 0 or cfg.critic_max_grad_norm > 0:
                return optax.chain(clip_per_network(cfg.actor_max_grad_norm,
                                                    cfg.critic_max_grad_norm), adam)
            if cfg.max_grad_norm > 0:
                return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), adam)
            return adam

        if cfg.lr_schedule == "adaptive_kl":
            # The step size is state, not a function of the step count: it lives in the
            # optimiser state (`hyperparams["learning_rate"]`) and `adapt_learning_rate` moves it.
            return optax.inject_hyperparams(clipped_adam)(learning_rate=hparams.learning_rate)

        def learning_rate(count: Array) -> Array:
            if cfg.lr_schedule == "linear":
                return hparams.learning_rate * jnp.maximum(1.0 - count / total_steps, 0.0)
            return hparams.learning_rate * jnp.ones_like(count, jnp.float32)

        return clipped_adam(learning_rate)

    def learning_rate_at(self, hparams: PPOHParams, update_step: Array,
                         opt_state: optax.OptState | None = None) -> Array:
        """The step size in force at `update_step` (for the adaptive schedule: in `opt_state`)."""
        cfg = self.config
        if cfg.lr_schedule == "adaptive_kl":
            return opt_state.hyperparams["learning_rate"]
        if cfg.lr_schedule == "linear":
            done = update_step * cfg.update_epochs * cfg.num_minibatches / cfg.num_optimizer_steps
            return hparams.learning_rate * jnp.maximum(1.0 - done, 0.0)
        return hparams.learning_rate

    # --- init --------------------------------------------------------------------------------
    def init(self, key: Array, hparams: PPOHParams | None = None) -> TrainState:
        """The train state before the first update (its worlds split over the mesh, if any)."""
        key = _raw_key(key)
        if hparams is None:
            hparams = PPOHParams.from_config(self.config)
        if self.mesh is None:
            return self._init_shard(key, hparams)
        replicated = PartitionSpec()
        return jax.shard_map(self._init_shard, mesh=self.mesh, in_specs=(replicated, replicated),
                             out_specs=self.state_specs())(key, hparams)

    def _init_shard(self, key: Array, hparams: PPOHParams) -> TrainState:
        params_key, env_key, run_key = jax.random.split(key, 3)
        del key
        zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), self.obs_spec)
        params = self.networks.init(params_key, zeros)
        # One key per world of the whole run, cut to this device's block: world b starts from
        # the same state on any number of devices.
        world_keys = _local_rows(jax.random.split(env_key, self.config.num_envs), self.axis_name)
        env_state = self.env.reset(world_keys)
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
        """One rollout + SGD update of this device's worlds. With a mesh it must run inside
        `shard_map` over WORLD_AXIS (as `run` does); its collectives reduce over that axis."""
        cfg, nets, hp = self.config, self.networks, state.hparams
        axis = self.axis_name
        dist = nets.action_distribution
        update_key = jax.random.fold_in(state.key, state.update_step)
        rollout_key, sgd_key = jax.random.split(update_key)
        del update_key
        # An env with a curriculum clock reads the run's progress (a run resumed past
        # num_updates stays at 1).
        progress = jnp.minimum(state.update_step.astype(jnp.float32) / cfg.num_updates, 1.0)
        state = state.replace(env_state=set_curriculum_progress(state.env_state, progress))

        # 1. Rollout: T steps of every world under the current (behaviour) policy.
        def env_step(env_state: State, step_key: Array):
            obs = env_state.obs
            dist_params = nets.distribution_params(state.params.actor, state.obs_stats, obs)
            raw_action = _rows_of_global_draw(
                lambda p: dist.sample_no_postprocessing(p, step_key), dist_params, axis)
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
            obs_stats = running_statistics.update(
                obs_stats, nets.normalizer_inputs(rollout["obs"]), pmap_axis_name=axis)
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
        # This device's rollout, flat: row t * worlds + b (all worlds on one device).
        flat = lambda x: jnp.reshape(x, (x.shape[0] * x.shape[1],) + x.shape[2:])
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
            normalize_advantages=cfg.normalize_advantages, value_clip_eps=cfg.value_clip_eps,
            axis_name=axis)
        grad_fn = jax.value_and_grad(loss_fn, has_aux=True)

        def minibatch_step(carry, inputs):
            params, opt_state = carry
            minibatch, key = inputs
            if axis is None:
                (_, metrics), grads = grad_fn(params, minibatch, key)
            else:
                # Differentiate this device's share against a device-varying copy of the
                # replicated params: shard_map would otherwise transpose the implicit broadcast
                # into a psum, handing back the sum of the shares' gradients. Their mean is the
                # gradient of the whole minibatch's loss, identical on every device.
                varying = jax.lax.pcast(params, axis, to="varying")
                (_, metrics), grads = grad_fn(varying, minibatch, key)
                grads = jax.lax.pmean(grads, axis)
            if cfg.lr_schedule == "adaptive_kl":
                # The KL of the params about to step, from this minibatch's forward pass
                # (already averaged over devices, so every replica adapts alike).
                opt_state = adapt_learning_rate(opt_state, metrics["policy/approx_kl"],
                                                hp.desired_kl, cfg)
            updates, opt_state = optimizer.update(grads, opt_state, params)
            params = optax.apply_updates(params, updates)
            metrics["optim/grad_norm"] = optax.tree.norm(grads)
            metrics["optim/actor_grad_norm"] = optax.tree.norm(grads.actor)
            metrics["optim/critic_grad_norm"] = optax.tree.norm(grads.critic)
            return (params, opt_state), metrics

        if axis is not None:
            # Minibatches mix every device's worlds: gather the flat training batch (not the
            # physics state) once per update, for all epochs.
            gathered = jax.tree.map(lambda x: jax.lax.all_gather(x, axis, tiled=True), batch)

        def epoch(carry, epoch_key):
            perm_key, loss_key = jax.random.split(epoch_key)
            order = jax.random.permutation(perm_key, cfg.batch_size)
            if axis is None:
                shuffled = jax.tree.map(
                    lambda x: jnp.reshape(x[order], (cfg.num_minibatches, cfg.minibatch_size)
                                          + x.shape[1:]),
                    batch)
            else:
                shuffled = _minibatch_shares(gathered, order, cfg, axis)
            loss_keys = jax.random.split(loss_key, cfg.num_minibatches)
            return jax.lax.scan(minibatch_step, carry, (shuffled, loss_keys))

        (params, opt_state), sgd_metrics = jax.lax.scan(
            epoch, (state.params, state.opt_state), jax.random.split(sgd_key, cfg.update_epochs))

        # 5. Metrics: SGD means, episodes that finished in this rollout, env term means.
        metrics = {name: jnp.mean(value) for name, value in sgd_metrics.items()}
        # (SGD metrics are already the whole minibatch's; the rest reduce over the worlds.)
        finished = rollout["done"]
        num_finished = _sum(finished, axis)
        per_episode = lambda x: jnp.where(
            num_finished > 0, _sum(x * finished, axis) / jnp.maximum(num_finished, 1.0), jnp.nan)
        metrics["episode/return"] = per_episode(rollout["episode_return"])  # NaN: none finished
        metrics["episode/length"] = per_episode(rollout["episode_length"])
        metrics["episode/count"] = num_finished
        metrics["episode/truncated_fraction"] = _sum(rollout["truncation"], axis) / jnp.maximum(
            num_finished, 1.0)
        metrics["value/explained_variance"] = explained_variance(batch.value, batch.target, axis)
        metrics["value/mean_target"] = _mean(batch.target, axis)
        metrics["rollout/reward"] = _mean(rollout["reward"], axis)
        # Pinned actions (|tanh| near 1) have vanishing gradients: a rising share flags targets
        # the action range cannot reach.
        squashed = jnp.abs(jnp.tanh(rollout["raw_action"]))
        metrics["policy/saturated_fraction"] = _mean((squashed > 0.95).astype(jnp.float32), axis)
        metrics["policy/mean_abs_action"] = _mean(squashed, axis)
        std = policy_std(nets, params)
        metrics["policy/std_mean"] = jnp.mean(std)
        metrics["policy/std_min"] = jnp.min(std)
        for index in range(std.shape[0]):
            metrics[f"policy/std/{index:02d}"] = std[index]
        for name, value in rollout["env_metrics"].items():
            metrics[name] = _mean(value, axis)
        metrics["optim/learning_rate"] = self.learning_rate_at(hp, state.update_step, opt_state)
        # float32: exact to 2**24 steps, then a relative error below 1e-7; for logging only.
        metrics["env_steps"] = ((state.update_step + 1).astype(jnp.float32)
                                * cfg.env_steps_per_update)

        new_state = state.replace(params=params, opt_state=opt_state, obs_stats=obs_stats,
                                  env_state=env_state, update_step=state.update_step + 1)
        return new_state, metrics

    def run(self, state: TrainState, num_updates: int) -> tuple[TrainState, Metrics]:
        """`num_updates` updates in one scan; metrics gain a leading [num_updates] axis."""
        def scan(state: TrainState) -> tuple[TrainState, Metrics]:
            return jax.lax.scan(lambda s, _: self.update(s), state, None, length=num_updates)

        if self.mesh is None:
            return scan(state)
        specs = self.state_specs()
        return jax.shard_map(scan, mesh=self.mesh, in_specs=(specs,),
                             out_specs=(specs, PartitionSpec()))(state)

    def policy_params(self, state: TrainState):
        """Deployment parameters (actor + its input statistics) from a train state."""
        return self.networks.policy_params(state.params, state.obs_stats)


def policy_std(networks: ActorCritic, params: ActorCriticParams) -> Float[Array, " A"]:
    """The policy's (pre-tanh) std per action dim: state-independent, so one forward pass of a
    zero observation reads it."""
    raw_scale = params.actor["params"]["raw_scale"]
    return jax.nn.softplus(raw_scale) + networks.actor.min_std


def clip_per_network(actor_max_norm: float, critic_max_norm: float
                     ) -> optax.GradientTransformation:
    """Global-norm clipping of the actor's and the critic's gradients apart (0: leave that one
    unclipped). Stateless, like `optax.clip_by_global_norm`, so optimiser states keep their
    layout."""
    def clip(tree, max_norm):
        if max_norm <= 0:
            return tree
        norm = optax.tree.norm(tree)
        factor = jnp.where(norm > max_norm, max_norm / jnp.maximum(norm, 1e-12), 1.0)
        return jax.tree.map(lambda g: g * factor.astype(g.dtype), tree)

    def update(grads, state, params=None):
        del params
        return grads.replace(actor=clip(grads.actor, actor_max_norm),
                             critic=clip(grads.critic, critic_max_norm)), state

    return optax.GradientTransformation(lambda params: optax.EmptyState(), update)


def adapt_learning_rate(opt_state: optax.OptState, approx_kl: Float[Array, ""],
                        desired_kl: Float[Array, ""], config: PPOConfig) -> optax.OptState:
    """One step of the KL-adaptive schedule: shrink the step size when the policy has moved too
    far from the behaviour policy, grow it when it barely moved, within the configured bounds.
    `opt_state` is an `optax.inject_hyperparams` state."""
    lr = opt_state.hyperparams["learning_rate"]
    factor = config.lr_adapt_factor
    lr = jnp.where(approx_kl > 2.0 * desired_kl,
                   jnp.maximum(lr / factor, config.min_learning_rate),
                   jnp.where(approx_kl < 0.5 * desired_kl,
                             jnp.minimum(lr * factor, config.max_learning_rate), lr))
    return opt_state._replace(hyperparams={**opt_state.hyperparams,
                                           "learning_rate": lr.astype(jnp.float32)})


def _raw_key(key: Array) -> Array:
    """brax's wrappers read batch shapes off `rng.shape[:-1]`, so keys travel as raw uint32."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        return jax.random.key_data(key)
    return key


def _minibatch_shares(gathered: Batch, order: Int[Array, " TB"], config: PPOConfig,
                      axis_name: str) -> Batch:
    """This device's share of every minibatch of the one-device shuffle, leaves
    [num_minibatches, minibatch_size / devices, ...].

    `order` permutes the one-device flat batch (row t * num_envs + b). Minibatch j is
    order[j*M : (j+1)*M]; device d takes its d-th contiguous piece, so the minibatch is the
    concatenation of the devices' shares. Those rows come from every device's worlds, so they
    are read from `gathered`: the devices' flat batches (row t * worlds + b each) stacked in
    device order by one all-gather per update.
    """
    num_shards = jax.lax.axis_size(axis_name)
    worlds = config.num_envs // num_shards
    share = config.minibatch_size // num_shards
    rows = jnp.reshape(order, (config.num_minibatches, num_shards, share))
    rows = jax.lax.dynamic_index_in_dim(rows, jax.lax.axis_index(axis_name), axis=1,
                                        keepdims=False)
    # One-device row t * num_envs + b: device b // worlds, its local row t * worlds + b % worlds.
    step, world = jnp.divmod(rows, config.num_envs)
    gathered_rows = ((world // worlds) * (config.unroll_length * worlds) + step * worlds
                     + world % worlds)
    return jax.tree.map(lambda x: x[gathered_rows], gathered)


def resolve_num_devices(config: PPOConfig) -> int:
    """`config.num_devices` with 0 read as every local device, checked against the devices
    this process sees and against the config's world and minibatch counts."""
    available = jax.local_device_count()
    count = available if config.num_devices == 0 else config.num_devices
    if count > available:
        raise ConfigError(f"config field 'num_devices': {count} devices requested, but this "
                          f"process sees {available} ({jax.default_backend()}); use at most "
                          f"{available}, or 0 for all of them")
    config.check_device_count(count)
    return count


def world_mesh(config: PPOConfig) -> Mesh | None:
    """The 1-D mesh the worlds are split over, or None for the one-device program."""
    count = resolve_num_devices(config)
    if count == 1:
        return None
    return Mesh(np.asarray(jax.local_devices()[:count]), (WORLD_AXIS,))


def make_program(
    env: Env, config: PPOConfig, randomization_fn: RandomizationFn | None = None
) -> PPOProgram:
    """Validate the config, wrap the env and build the networks (nothing is traced yet).
    `randomization_fn(sys, rng) -> (sys_batch, in_axes)` gives each world its own model
    (domain randomisation, brax's convention), drawn from the world's key when it is reset.
    With `config.num_devices` other than 1, the program splits the worlds over that many local
    devices (see the module docstring)."""
    config.validate()
    mesh = world_mesh(config)
    obs_spec = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs
    networks = make_actor_critic(obs_spec, env.action_size, config)
    # Per-world models ride in the worlds' state (`WorldModelWrapper`), drawn from the worlds'
    # keys in `init`: they shard with the worlds and differ between seeds and sweep members.
    wrapped = wrap_for_training(env, config.episode_length, config.action_repeat,
                                randomization_fn)
    return PPOProgram(env=wrapped, networks=networks, config=config, obs_spec=obs_spec,
                      mesh=mesh)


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
