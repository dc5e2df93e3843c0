"""The scanned GAE against a plain Python loop written from the definitions."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psi0_jax.system0.gae import compute_gae


def reference_gae(rewards, values, dones, truncations, bootstrap, gamma, lam, trunc_values):
    """One world at a time, one step at a time, backwards."""
    T, B = rewards.shape
    advantages = np.zeros((T, B))
    for b in range(B):
        next_advantage = 0.0
        for t in reversed(range(T)):
            ended = dones[t, b] or truncations[t, b]
            if truncations[t, b]:
                next_value = trunc_values[t, b]  # the state the time limit cut off
            elif ended:
                next_value = 0.0  # terminal: nothing after it
            elif t == T - 1:
                next_value = bootstrap[b]
            else:
                next_value = values[t + 1, b]
            delta = rewards[t, b] + gamma * next_value - values[t, b]
            if ended:
                next_advantage = 0.0  # the next row belongs to another episode
            advantages[t, b] = delta + gamma * lam * next_advantage
            next_advantage = advantages[t, b]
    return advantages, advantages + values


def random_rollout(seed: int, T: int = 13, B: int = 5):
    rng = np.random.default_rng(seed)
    rewards = rng.normal(size=(T, B))
    values = rng.normal(size=(T, B))
    trunc_values = rng.normal(size=(T, B))
    bootstrap = rng.normal(size=B)
    terminated = rng.random((T, B)) < 0.15
    truncations = (rng.random((T, B)) < 0.15) & ~terminated
    dones = terminated | truncations
    # Force both kinds of end, and one at the last step, so every branch is exercised.
    dones[3, 0] = True
    truncations[3, 0] = False
    dones[5, 1] = truncations[5, 1] = True
    dones[T - 1, 2] = truncations[T - 1, 2] = True
    dones[T - 1, 3], truncations[T - 1, 3] = True, False
    return rewards, values, dones, truncations, bootstrap, trunc_values


def _as_jnp(*arrays):
    return [jnp.asarray(a, jnp.float32) for a in arrays]


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("gamma,lam", [(0.99, 0.95), (0.9, 1.0), (0.97, 0.0)])
def test_gae_matches_python_loop(seed, gamma, lam):
    rewards, values, dones, truncations, bootstrap, trunc_values = random_rollout(seed)
    expected_adv, expected_ret = reference_gae(rewards, values, dones, truncations, bootstrap,
                                               gamma, lam, trunc_values)
    r, v, d, tr, bs, tv = _as_jnp(rewards, values, dones, truncations, bootstrap, trunc_values)
    adv, ret = jax.jit(compute_gae)(r, v, d, tr, bs, gamma, lam, truncation_values=tv)
    np.testing.assert_allclose(adv, expected_adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, expected_ret, rtol=1e-5, atol=1e-5)


def test_truncation_bootstraps_instead_of_zeroing():
    # One world, episode cut by the time limit at t = 1, new episode from t = 2.
    rewards = jnp.array([[1.0], [1.0], [1.0]])
    values = jnp.array([[0.5], [0.5], [0.5]])
    dones = jnp.array([[0.0], [1.0], [0.0]])
    truncations = jnp.array([[0.0], [1.0], [0.0]])
    cut_off = jnp.array([[0.0], [10.0], [0.0]])
    bootstrap = jnp.array([2.0])
    adv, _ = compute_gae(rewards, values, dones, truncations, bootstrap, 0.5, 1.0,
                         truncation_values=cut_off)
    # t = 1: r + gamma * V(cut-off state) - V(s_1) = 1 + 5 - 0.5, and nothing from t = 2.
    assert adv[1, 0] == pytest.approx(5.5)
    # As a termination, the same step would not bootstrap at all.
    adv_term, _ = compute_gae(rewards, values, dones, jnp.zeros_like(dones), bootstrap, 0.5, 1.0,
                              truncation_values=cut_off)
    assert adv_term[1, 0] == pytest.approx(0.5)
    # t = 2 bootstraps from the value after the rollout.
    assert adv[2, 0] == pytest.approx(1.0 + 0.5 * 2.0 - 0.5)


def test_without_truncation_values_uses_current_value():
    rewards, values, dones, truncations, bootstrap, _ = random_rollout(4)
    expected, _ = reference_gae(rewards, values, dones, truncations, bootstrap, 0.99, 0.95,
                                trunc_values=values)
    r, v, d, tr, bs = _as_jnp(rewards, values, dones, truncations, bootstrap)
    adv, _ = compute_gae(r, v, d, tr, bs, 0.99, 0.95)
    np.testing.assert_allclose(adv, expected, rtol=1e-5, atol=1e-5)


def test_truncation_without_done_still_ends_episode():
    rewards, values, dones, truncations, bootstrap, trunc_values = random_rollout(5)
    r, v, d, tr, bs, tv = _as_jnp(rewards, values, dones, truncations, bootstrap, trunc_values)
    with_done, _ = compute_gae(r, v, d, tr, bs, 0.99, 0.95, truncation_values=tv)
    only_done_for_terminations = d * (1.0 - tr)
    without_done, _ = compute_gae(r, v, only_done_for_terminations, tr, bs, 0.99, 0.95,
                                  truncation_values=tv)
    np.testing.assert_allclose(with_done, without_done, rtol=1e-6)


def test_gamma_and_lambda_can_be_traced_and_vmapped():
    rewards, values, dones, truncations, bootstrap, trunc_values = random_rollout(6)
    r, v, d, tr, bs, tv = _as_jnp(rewards, values, dones, truncations, bootstrap, trunc_values)
    gammas = jnp.array([0.9, 0.99])
    sweep = jax.vmap(lambda g: compute_gae(r, v, d, tr, bs, g, 0.95, truncation_values=tv)[0])
    advantages = sweep(gammas)
    for i, gamma in enumerate([0.9, 0.99]):
        expected, _ = reference_gae(rewards, values, dones, truncations, bootstrap, gamma, 0.95,
                                    trunc_values)
        np.testing.assert_allclose(advantages[i], expected, rtol=1e-5, atol=1e-5)
