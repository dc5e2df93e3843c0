"""PPO: hand-computed losses, config errors, learning on the toy env, seeds and sweeps by vmap,
chunked driving, deployment policy."""

from __future__ import annotations

import dataclasses
import math

import flax.traverse_util
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psi0_jax.configs.base import ConfigError
from psi0_jax.configs.ppo import PPO_CONFIGS, PPOConfig
from psi0_jax.envs.wrappers import WORLD_MODEL
from psi0_jax.system0 import ppo
from psi0_jax.system0.networks import make_actor_critic
from psi0_jax.system0.toy_envs import PointMassReach, WorldParameterPointMass, randomize_max_accel

LEARN_UPDATES = 120  # ~96k env steps: well past the point where the toy task is solved


# ----------------------------------------------------------------------------------------------
# Losses against hand computation
# ----------------------------------------------------------------------------------------------


def test_clipped_surrogate_hand_computed():
    ratio = np.array([1.0, 1.5, 0.5, 1.1])
    advantage = jnp.array([1.0, 1.0, -1.0, -2.0])
    old = jnp.zeros(4)
    loss, metrics = ppo.clipped_surrogate_loss(jnp.log(ratio), old, advantage, 0.2)
    # min(r * A, clip(r, 0.8, 1.2) * A): [1, 1.2, -0.8, -2.2]
    assert float(loss) == pytest.approx(-(1.0 + 1.2 - 0.8 - 2.2) / 4, abs=1e-6)
    assert float(metrics["clip_fraction"]) == pytest.approx(0.5)
    expected_kl = np.mean((ratio - 1.0) - np.log(ratio))
    assert float(metrics["approx_kl"]) == pytest.approx(expected_kl, rel=1e-5)


def test_value_loss_hand_computed():
    value = jnp.array([1.0, 2.0, -1.0])
    old_value = jnp.array([0.0, 2.0, 0.0])
    target = jnp.array([2.0, 0.0, 1.0])
    plain, _ = ppo.value_loss(value, old_value, target)
    assert float(plain) == pytest.approx(0.5 * (1.0 + 4.0 + 4.0) / 3)
    clipped, _ = ppo.value_loss(value, old_value, target, clip_eps=0.5)
    # clipped values [0.5, 2, -0.5]; errors^2 [2.25, 4, 2.25]; max with plain [2.25, 4, 4]
    assert float(clipped) == pytest.approx(0.5 * (2.25 + 4.0 + 4.0) / 3)


def test_ppo_loss_hand_computed():
    """Zeroed weights make the actor output loc = 0 with std = exp(init_log_std) and the critic
    output 0, so every term can be written out in numpy."""
    std = 0.6
    config = PPOConfig(init_log_std=math.log(std), entropy_coef=0.1, value_coef=0.7,
                       clip_eps=0.2, normalize_advantages=False)
    obs = {"state": jnp.ones((4,)), "privileged_state": jnp.ones((6,))}
    nets = make_actor_critic(obs, 2, config)
    params = nets.init(jax.random.PRNGKey(0), obs)
    zero_weights = lambda tree: flax.traverse_util.unflatten_dict({
        path: (leaf if path[-1] == "raw_scale" else jnp.zeros_like(leaf))
        for path, leaf in flax.traverse_util.flatten_dict(tree).items()})
    params = params.replace(actor=zero_weights(params.actor), critic=zero_weights(params.critic))

    n = 3
    raw_action = np.array([[0.1, -0.3], [0.5, 0.2], [-0.7, 0.0]])
    gauss = -0.5 * (raw_action / std) ** 2 - 0.5 * np.log(2 * np.pi) - np.log(std)
    new_log_prob = np.sum(gauss - np.log(1 - np.tanh(raw_action) ** 2), axis=-1)
    ratio = np.array([1.0, 1.5, 0.5])
    advantage = np.array([1.0, 1.0, -1.0])
    target = np.array([1.0, -2.0, 0.5])
    batch = ppo.Batch(
        obs=jax.tree.map(lambda x: jnp.broadcast_to(x * 0.1, (n,) + x.shape), obs),
        raw_action=jnp.asarray(raw_action, jnp.float32),
        log_prob=jnp.asarray(new_log_prob - np.log(ratio), jnp.float32),
        value=jnp.zeros(n), advantage=jnp.asarray(advantage, jnp.float32),
        target=jnp.asarray(target, jnp.float32))
    stats = ppo.running_statistics.init_state(obs)
    key = jax.random.PRNGKey(3)
    loss, metrics = ppo.ppo_loss(params, nets, stats, batch, ppo.PPOHParams.from_config(config),
                                 key, normalize_advantages=False)

    policy_loss = -np.mean(np.minimum(ratio * advantage, np.clip(ratio, 0.8, 1.2) * advantage))
    value_loss = 0.5 * np.mean(target**2)
    # brax estimates the squashed entropy with one sample x = loc + std * normal(key).
    x = std * np.asarray(jax.random.normal(key, (n, 2)))
    entropy = np.mean(np.sum(0.5 + 0.5 * np.log(2 * np.pi) + np.log(std)
                             + np.log(1 - np.tanh(x) ** 2), axis=-1))
    assert float(metrics["loss/policy"]) == pytest.approx(policy_loss, abs=1e-5)
    assert float(metrics["loss/value"]) == pytest.approx(value_loss, abs=1e-5)
    assert float(metrics["policy/entropy"]) == pytest.approx(entropy, abs=1e-4)
    expected = policy_loss + 0.7 * value_loss - 0.1 * entropy
    assert float(loss) == pytest.approx(expected, abs=1e-4)


# ----------------------------------------------------------------------------------------------
# Config validation
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("overrides,field", [
    (dict(num_envs=64, unroll_length=16, num_minibatches=7), "num_minibatches"),
    (dict(num_envs=0), "num_envs"),
    (dict(gamma=1.5), "gamma"),
    (dict(gae_lambda=-0.1), "gae_lambda"),
    (dict(learning_rate=0.0), "learning_rate"),
    (dict(lr_schedule="linaer"), "lr_schedule"),
    (dict(activation="swish"), "activation"),
    (dict(actor_hidden_sizes=(64, 0)), "actor_hidden_sizes"),
    (dict(init_log_std=-10.0), "init_log_std"),
    (dict(clip_eps=0.0), "clip_eps"),
    (dict(value_clip_eps=-1.0), "value_clip_eps"),
    (dict(lr_schedule="adaptive_kl", desired_kl=0.0), "desired_kl"),
    (dict(lr_schedule="adaptive_kl", lr_adapt_factor=1.0), "lr_adapt_factor"),
    (dict(lr_schedule="adaptive_kl", learning_rate=0.1), "learning_rate"),
])
def test_config_validation_names_field(overrides, field):
    with pytest.raises(ConfigError, match=repr(field)):
        PPOConfig(**overrides).validate()


def test_config_errors_reach_callers():
    env = PointMassReach()
    with pytest.raises(ConfigError, match="'lr_schedule'.*did you mean 'linear'"):
        ppo.make_train(env, PPOConfig(lr_schedule="linaer"))
    with pytest.raises(ConfigError, match="'critic_obs_key'.*'privileged_state'"):
        ppo.make_train(env, PPOConfig(critic_obs_key="privileged"))
    with pytest.raises(ConfigError, match="'learning_rate'"):
        ppo.sweep_hparams(PPOConfig(), learning_rate=[1e-3, -1.0])
    with pytest.raises(ValueError, match="num_envs"):
        ppo.sweep_hparams(PPOConfig(), num_envs=[8, 16])
    for name in PPO_CONFIGS.names():
        PPO_CONFIGS.get(name).validate()


# ----------------------------------------------------------------------------------------------
# Learning on the toy env
# ----------------------------------------------------------------------------------------------


def random_policy_return(env, config: PPOConfig, num_worlds: int = 256) -> float:
    """Mean return of episodes run with uniform random actions, through the training wrappers."""
    wrapped = ppo.wrap_for_training(env, config.episode_length, config.action_repeat)

    @jax.jit
    def run(key):
        reset_key, action_key = jax.random.split(key)
        state = wrapped.reset(jax.random.split(reset_key, num_worlds))

        def step(state, key):
            action = jax.random.uniform(key, (num_worlds, env.action_size), minval=-1, maxval=1)
            state = wrapped.step(state, action)
            return state, (state.done, state.info["episode_metrics"]["sum_reward"])

        _, (done, returns) = jax.lax.scan(
            step, state, jax.random.split(action_key, config.episode_length))
        return jnp.sum(done * returns) / jnp.sum(done)

    return float(run(jax.random.PRNGKey(123)))


def learned_return(metrics, last: int = 20) -> np.ndarray:
    """Mean episode return over the last `last` updates (per seed if metrics are vmapped)."""
    returns = np.asarray(metrics["episode/return"])[..., -last:]
    return np.nanmean(returns, axis=-1)


@pytest.fixture(scope="module")
def toy_setup():
    env = PointMassReach()
    config = dataclasses.replace(PPO_CONFIGS.get("point_mass"), num_updates=LEARN_UPDATES)
    baseline = random_policy_return(env, config)
    # Proximity reward is at most 1 per step and the control term is never positive, so an
    # episode returns at most episode_length. Demand half of the gap above random.
    threshold = baseline + 0.5 * (config.episode_length - baseline)
    return env, config, baseline, threshold


def test_ppo_beats_random_policy(toy_setup):
    env, config, baseline, threshold = toy_setup
    train = ppo.make_train(env, config)
    state, metrics = train(jax.random.PRNGKey(0))
    final = float(learned_return(metrics))
    print(f"random-policy return {baseline:.2f}, threshold {threshold:.2f}, learned {final:.2f}")
    assert final > threshold, (baseline, threshold, final)
    assert int(state.update_step) == config.num_updates
    assert metrics["env_steps"][-1] == config.total_env_steps
    # Every metric is finite except episode averages of updates where no episode ended.
    for name, values in metrics.items():
        if not name.startswith("episode/"):
            assert np.all(np.isfinite(values)), name
    for name in ("reward/proximity", "reward/control", "distance", "policy/approx_kl",
                 "policy/clip_fraction", "value/explained_variance", "loss/value"):
        assert name in metrics
    assert float(np.mean(metrics["value/explained_variance"][-20:])) > 0.5


@pytest.mark.slow
def test_vmap_over_two_seeds_both_learn(toy_setup):
    env, config, _, threshold = toy_setup
    train = ppo.make_train(env, config)
    keys = jax.random.split(jax.random.PRNGKey(7), 2)
    state, metrics = jax.jit(jax.vmap(train))(keys)
    final = learned_return(metrics)
    print(f"threshold {threshold:.2f}, learned per seed {np.round(final, 2)}")
    assert final.shape == (2,)
    assert np.all(final > threshold), (threshold, final)
    # Two genuinely different runs, not one run twice.
    first_layer = jax.tree.leaves(state.params.actor)[0]
    assert not np.allclose(first_layer[0], first_layer[1])


def test_each_seed_trains_on_worlds_of_its_own():
    """Per-world models are drawn from the run's key inside the program, so seeds (and members
    of a vmapped sweep) get their own, and one key always the same."""
    config = dataclasses.replace(PPO_CONFIGS.get("point_mass"), num_envs=8)
    program = ppo.make_program(WorldParameterPointMass(), config, randomize_max_accel)
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    models = jax.jit(jax.vmap(program.init))(keys).env_state.info[WORLD_MODEL]["max_accel"]
    assert models.shape == (2, 8)
    assert not np.any(np.isclose(models[0], models[1]))
    alone = jax.jit(program.init)(keys[1]).env_state.info[WORLD_MODEL]["max_accel"]
    np.testing.assert_array_equal(alone, models[1])


def test_adaptive_learning_rate_rule_hand_computed():
    config = PPOConfig(lr_schedule="adaptive_kl", learning_rate=1e-3, desired_kl=0.01,
                       lr_adapt_factor=1.5, min_learning_rate=5e-4, max_learning_rate=2e-3)
    program = ppo.make_program(PointMassReach(), dataclasses.replace(config, num_envs=4,
                               unroll_length=4, num_minibatches=2))
    params = {"w": jnp.zeros(3)}
    opt_state = program.optimizer(ppo.PPOHParams.from_config(config)).init(params)
    target = ppo.PPOHParams.from_config(config).desired_kl

    def lr_after(kl, state=opt_state):
        return float(ppo.adapt_learning_rate(state, jnp.float32(kl), target, config)
                     .hyperparams["learning_rate"])

    assert lr_after(0.03) == pytest.approx(1e-3 / 1.5)  # KL above 2x the target: shrink
    assert lr_after(0.004) == pytest.approx(1.5e-3)  # below half the target: grow
    assert lr_after(0.01) == pytest.approx(1e-3)  # within the band: keep
    assert lr_after(0.019) == pytest.approx(1e-3) and lr_after(0.0051) == pytest.approx(1e-3)
    low = ppo.adapt_learning_rate(opt_state, jnp.float32(1.0), target, config)
    assert lr_after(1.0, low) == pytest.approx(5e-4)  # clamped at the floor
    high = ppo.adapt_learning_rate(opt_state, jnp.float32(0.0), target, config)
    assert lr_after(0.0, high) == pytest.approx(2e-3)  # and at the ceiling
    # The adapted step size is the one Adam applies.
    grads = {"w": jnp.ones(3)}
    for state, lr in ((opt_state, 1e-3), (low, 1e-3 / 1.5)):
        updates, _ = program.optimizer(ppo.PPOHParams.from_config(config)).update(
            grads, state, params)
        np.testing.assert_allclose(updates["w"], -lr, rtol=1e-3)  # Adam's first step: -lr*sign


def test_adaptive_kl_schedule_learns_and_steers_the_kl(toy_setup):
    env, config, _, threshold = toy_setup
    config = dataclasses.replace(config, lr_schedule="adaptive_kl", desired_kl=0.01)
    state, metrics = ppo.make_train(env, config)(jax.random.PRNGKey(0))
    final = float(learned_return(metrics))
    lr = np.asarray(metrics["optim/learning_rate"])
    kl = np.asarray(metrics["policy/approx_kl"])
    print(f"threshold {threshold:.2f}, learned {final:.2f}, lr {lr[0]:.2e}->{lr[-1]:.2e}, "
          f"kl last 20 {kl[-20:].mean():.4f}")
    assert final > threshold, (threshold, final)
    assert not np.allclose(lr, config.learning_rate)  # the step size moved
    assert np.all((lr >= config.min_learning_rate) & (lr <= config.max_learning_rate))
    assert float(state.opt_state.hyperparams["learning_rate"]) == pytest.approx(lr[-1])


# ----------------------------------------------------------------------------------------------
# Sweeps, chunked driving, deployment (a tiny config: compile-bound, so keep it small)
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_run():
    env = PointMassReach()
    config = dataclasses.replace(PPO_CONFIGS.get("debug"), num_updates=3, learning_rate=3e-3,
                                 lr_schedule="linear", value_clip_eps=0.2)
    key = jax.random.PRNGKey(11)
    state, metrics = ppo.make_train(env, config)(key)
    return env, config, key, state, metrics


@pytest.mark.slow
def test_hparam_sweep_member_equals_standalone_run(small_run):
    env, config, key, state, metrics = small_run
    hparams = ppo.sweep_hparams(config, learning_rate=[1e-3, 3e-3])
    train = ppo.make_train(env, config)
    swept_state, swept_metrics = jax.vmap(train)(jnp.stack([key, key]), hparams)
    lr = np.asarray(swept_metrics["optim/learning_rate"])
    np.testing.assert_allclose(lr[:, 0], [1e-3, 3e-3], rtol=1e-6)
    assert lr[1, -1] < lr[1, 0]  # the linear schedule decays from the swept value
    member = jax.tree.map(lambda x: x[1], swept_state.params)
    for got, want in zip(jax.tree.leaves(member), jax.tree.leaves(state.params), strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    other = jax.tree.leaves(jax.tree.map(lambda x: x[0], swept_state.params))
    assert not all(np.allclose(a, b) for a, b in zip(other, jax.tree.leaves(state.params),
                                                     strict=True))


@pytest.mark.slow
def test_desired_kl_sweep_steers_each_members_step_size(small_run):
    """The adaptive schedule reads its target KL from the traced hyperparameters: a member
    aiming at a tiny KL shrinks its step size, one aiming at a huge KL grows it, and each is the
    standalone run with that target."""
    env, config, key, _, _ = small_run
    config = dataclasses.replace(config, lr_schedule="adaptive_kl", learning_rate=1e-3,
                                 min_learning_rate=1e-5, max_learning_rate=1e-1)
    train = ppo.make_train(env, config)
    targets = [1e-7, 10.0]
    _, swept = jax.vmap(train)(jnp.stack([key, key]),
                               ppo.sweep_hparams(config, desired_kl=targets))
    lr = np.asarray(swept["optim/learning_rate"])
    assert lr[0, -1] < 1e-3 < lr[1, -1], lr[:, -1]
    _, alone = train(key, ppo.PPOHParams.from_config(dataclasses.replace(config,
                                                                         desired_kl=targets[0])))
    np.testing.assert_allclose(lr[0], np.asarray(alone["optim/learning_rate"]), rtol=1e-5)


def test_update_step_chunks_match_train(small_run):
    env, config, key, state, metrics = small_run
    init = ppo.make_init(env, config)
    step = ppo.make_update_step(env, config, updates_per_call=1)
    chunked = init(key)
    chunk_metrics = []
    for _ in range(config.num_updates):
        chunked, m = step(chunked)
        chunk_metrics.append(ppo.metrics_to_numpy(m))
    assert step._cache_size() == 1  # the donated state round-trips without recompiling
    for got, want in zip(jax.tree.leaves(chunked.params), jax.tree.leaves(state.params),
                         strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    losses = np.concatenate([m["loss/total"] for m in chunk_metrics])
    np.testing.assert_allclose(losses, metrics["loss/total"], rtol=1e-4, atol=1e-5)


def test_deployment_policy_needs_only_actor_inputs(small_run):
    env, config, _, state, _ = small_run
    nets = ppo.make_program(env, config).networks
    policy_params = nets.policy_params(state.params, state.obs_stats)
    obs = {"state": jax.random.normal(jax.random.PRNGKey(0), (5, 4))}  # no privileged_state
    policy = jax.jit(nets.policy, static_argnames="deterministic")
    mode = policy(policy_params, obs, None, deterministic=True)
    sample = policy(policy_params, obs, jax.random.PRNGKey(1))
    assert mode.shape == sample.shape == (5, 2)
    assert np.all(np.abs(sample) <= 1.0)
    np.testing.assert_allclose(policy(policy_params, obs["state"], None, deterministic=True), mode)
    with pytest.raises(ValueError, match="PRNG key"):
        nets.policy(policy_params, obs)


def test_array_observations_feed_both_networks():
    env = PointMassReach(dict_obs=False)
    config = PPO_CONFIGS.get("debug")
    program = ppo.make_program(env, config)
    assert program.networks.actor_obs_key is None
    state, metrics = ppo.make_train(env, config)(jax.random.key(0))  # typed keys work too
    assert np.all(np.isfinite(metrics["loss/total"]))
    assert int(state.update_step) == config.num_updates


def test_clip_per_network_clips_actor_and_critic_apart():
    from psi0_jax.system0.networks import ActorCriticParams
    from psi0_jax.system0.ppo import clip_per_network

    # Actor gradient norm 5 clipped to 1; critic norm 0.5 under its clip of 2 is untouched.
    grads = ActorCriticParams(actor={"w": jnp.array([3.0, 4.0])},
                              critic={"w": jnp.array([0.3, 0.4])})
    clip = clip_per_network(1.0, 2.0)
    clipped, _ = clip.update(grads, clip.init(grads))
    np.testing.assert_allclose(clipped.actor["w"], [0.6, 0.8], rtol=1e-6)
    np.testing.assert_allclose(clipped.critic["w"], [0.3, 0.4], rtol=1e-6)
    # 0 leaves that network unclipped.
    unclipped, _ = clip_per_network(0.0, 0.1).update(grads, None)
    np.testing.assert_allclose(unclipped.actor["w"], [3.0, 4.0])
    np.testing.assert_allclose(unclipped.critic["w"], [0.06, 0.08], rtol=1e-5)


def test_run_logs_std_saturation_and_per_network_grad_norms():
    config = dataclasses.replace(PPO_CONFIGS.get("debug"), actor_max_grad_norm=1.0,
                                 critic_max_grad_norm=5.0, min_std=0.1)
    _, metrics = ppo.make_train(PointMassReach(), config)(jax.random.PRNGKey(0))
    for name in ("policy/saturated_fraction", "policy/mean_abs_action", "policy/std_mean",
                 "policy/std_min", "policy/std/00", "policy/std/01",
                 "optim/actor_grad_norm", "optim/critic_grad_norm"):
        assert name in metrics and np.all(np.isfinite(np.asarray(metrics[name]))), name
    assert np.all(np.asarray(metrics["policy/std_min"]) >= 0.1)
    assert np.all((0 <= np.asarray(metrics["policy/saturated_fraction"]))
                  & (np.asarray(metrics["policy/saturated_fraction"]) <= 1))
