"""RTC's exact guided sampler (`flow.sample_actions_guided`) on hand-made fields: the guidance
weight at hand-computed times, one Euler step against a hand-written VJP, zero weights as the
plain sampler bit for bit, and the pull towards the executed prefix."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psi0_jax.system1 import flow

B, H, A = 3, 6, 2


def _key(seed: int) -> jax.Array:
    return jax.random.key(seed)


def _row_mixing_field(seed: int = 0):
    """Every row depends on every other (as attention makes the network), non-linearly."""
    mixing = jax.random.normal(_key(seed), (H, H)) * 0.4
    return lambda x, t: (jnp.einsum("ij,bja->bia", mixing, x) * (1.0 + t[:, None, None])
                         + jnp.sin(x))


@pytest.mark.parametrize("tau, beta, expected", [
    (0.0, 5.0, 5.0),  # (1 - tau) / tau is infinite: the cap
    (0.5, 5.0, 2.0),  # (0.25 + 0.25) / 0.25
    (0.25, 5.0, 10.0 / 3.0),  # (1/16 + 9/16) / (3/16)
    (0.1, 5.0, 5.0),  # 0.82 / 0.09 = 9.11 > 5
    (0.1, 100.0, 0.82 / 0.09),
    (0.9, 100.0, 0.82 / 0.09),  # symmetric in tau <-> 1 - tau
    (0.5, 1.0, 1.0),
    (1.0, 5.0, 5.0),  # never visited by the sampler, but finite
])
def test_guidance_weight_by_hand(tau, beta, expected):
    weight = flow.rtc_guidance_weight(jnp.float32(tau), beta)
    np.testing.assert_allclose(float(weight), expected, rtol=1e-6)
    if 0.0 < tau < 1.0:  # the paper's unsimplified form
        r2 = (1 - tau) ** 2 / (tau ** 2 + (1 - tau) ** 2)
        np.testing.assert_allclose(float(weight), min(beta, (1 - tau) / (tau * r2)), rtol=1e-6)


def test_guidance_weight_has_a_finite_gradient_at_the_ends():
    grad = jax.grad(lambda t: flow.rtc_guidance_weight(t, 5.0))(jnp.float32(0.0))
    assert np.isfinite(float(grad))


def test_one_step_equals_a_hand_written_vjp():
    """v(x) = M x over rows (M not symmetric) at N = 1, tau = 0: a_hat = (I + M) x, the
    correction is (I + M)^T W (y - a_hat) and the weight is beta."""
    mixing = jax.random.normal(_key(1), (H, H)) * 0.5
    field = lambda x, t: jnp.einsum("ij,bja->bia", mixing, x)
    noise, prefix = jax.random.normal(_key(2), (B, H, A)), jax.random.normal(_key(3), (B, H, A))
    weights = jnp.array([1.0, 1.0, 0.6, 0.2, 0.0, 0.0])
    beta = 5.0
    out = flow.sample_actions_guided(field, noise, prefix, weights, 1, 4, beta)
    jac = np.eye(H) + np.asarray(mixing)
    x, y, w = np.asarray(noise), np.asarray(prefix), np.asarray(weights)
    a_hat = np.einsum("ij,bja->bia", jac, x)
    correction = np.einsum("ji,bja->bia", jac, w[None, :, None] * (y - a_hat))
    expected = x + np.einsum("ij,bja->bia", np.asarray(mixing), x) + beta * correction
    np.testing.assert_allclose(np.asarray(out), expected, rtol=1e-5, atol=1e-5)


def test_zero_weights_are_the_plain_sampler_bit_for_bit():
    field = _row_mixing_field()
    prefix = jax.random.normal(_key(4), (B, H, A))
    plain = jax.jit(lambda n, key: flow.sample_actions_from_key(field, key, (B, H, A), n, 16))
    guided = jax.jit(lambda n, key: flow.sample_actions_from_key(
        field, key, (B, H, A), n, 16, prefix=prefix, prefix_weights=jnp.zeros((H,)),
        max_guidance_weight=5.0))
    for steps in (1, 4, 10):
        np.testing.assert_array_equal(np.asarray(guided(jnp.int32(steps), _key(5))),
                                      np.asarray(plain(jnp.int32(steps), _key(5))))


def test_a_zero_cap_is_the_plain_sampler():
    field = _row_mixing_field()
    noise, prefix = jax.random.normal(_key(6), (B, H, A)), jax.random.normal(_key(7), (B, H, A))
    out = flow.sample_actions_guided(field, noise, prefix, jnp.ones((H,)), 5, 16, 0.0)
    np.testing.assert_array_equal(np.asarray(out),
                                  np.asarray(flow.sample_actions(field, noise, 5, 16)))


@pytest.mark.parametrize("steps", [5, 10])
def test_guidance_pulls_the_executed_rows_towards_the_prefix(steps):
    field = _row_mixing_field(8)
    noise, prefix = jax.random.normal(_key(9), (B, H, A)), jax.random.normal(_key(10), (B, H, A))
    weights = jnp.array([1.0, 1.0, 0.7, 0.3, 0.0, 0.0])
    plain = flow.sample_actions(field, noise, steps, 16)
    guided = flow.sample_actions_guided(field, noise, prefix, weights, steps, 16)
    error = lambda chunk: float(jnp.mean(jnp.square(chunk[:, :2] - prefix[:, :2])))
    assert error(guided) < 0.25 * error(plain)
    # A small cap still pulls. (A larger one need not pull harder: with few steps, beta times
    # a large Jacobian overshoots, which is why the paper caps the weight at all.)
    weak = flow.sample_actions_guided(field, noise, prefix, weights, steps, 16, 0.5)
    assert error(weak) < 0.5 * error(plain)


def test_guidance_follows_the_jacobian_not_the_identity():
    """The field of a point mass at `a`, v = (a - x) / (1 - tau), has a clean estimate a that
    does not depend on x: its Jacobian is zero and exact guidance changes nothing, where the
    Jacobian-free inpainting (identity) pulls the rows to the prefix."""
    a = jax.random.normal(_key(11), (B, H, A))
    point_mass = lambda x, t: (a - x) / (1.0 - t[:, None, None])
    noise, prefix = jax.random.normal(_key(12), (B, H, A)), jax.random.normal(_key(13), (B, H, A))
    weights = jnp.array([1.0, 1.0, 0.5, 0.0, 0.0, 0.0])
    guided = flow.sample_actions_guided(point_mass, noise, prefix, weights, 5, 16)
    np.testing.assert_allclose(np.asarray(guided),
                               np.asarray(flow.sample_actions(point_mass, noise, 5, 16)),
                               atol=1e-5)
    inpainted = flow.sample_actions_inpainted(point_mass, noise, prefix, weights, 5, 16)
    np.testing.assert_array_equal(np.asarray(inpainted[:, :2]), np.asarray(prefix[:, :2]))


def test_compiles_once_for_any_step_count_and_weights():
    field = _row_mixing_field()
    noise, prefix = jax.random.normal(_key(14), (B, H, A)), jax.random.normal(_key(15), (B, H, A))
    sample = jax.jit(lambda n, w: flow.sample_actions_guided(field, noise, prefix, w, n, 16))
    for steps, weights in ((3, [1.0] + [0.0] * 5), (10, [1.0, 1.0, 0.3, 0, 0, 0]), (99, [0.0] * 6)):
        assert np.isfinite(np.asarray(sample(jnp.int32(steps), jnp.asarray(weights)))).all()
    assert sample._cache_size() == 1


def test_rejects_bad_arguments():
    field = lambda x, t: x
    noise = jnp.zeros((B, H, A))
    with pytest.raises(ValueError, match="prefix has shape"):
        flow.sample_actions_guided(field, noise, jnp.zeros((B, H + 1, A)), jnp.zeros(H), 2, 4)
    with pytest.raises(ValueError, match="prefix_weights has shape"):
        flow.sample_actions_guided(field, noise, noise, jnp.zeros(H + 1), 2, 4)
    with pytest.raises(ValueError, match="max_guidance_weight"):
        flow.sample_actions_guided(field, noise, noise, jnp.zeros(H), 2, 4, -1.0)
    with pytest.raises(ValueError, match="max_guidance_weight guides towards a prefix"):
        flow.sample_actions_from_key(field, _key(0), (B, H, A), 2, 4, max_guidance_weight=5.0)
