"""Flow-matching convention, samplers, loss masking and the Euler sampler (no neural network)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psi0_jax.configs.system1 import FlowConfig
from psi0_jax.system1 import flow
from tests.xla_flags import exact_jit

B, H, A = 16, 4, 6


def _key(seed: int = 0) -> jax.Array:
    return jax.random.key(seed)


def _actions_and_mask(seed: int = 0, real_dims: int = 4):
    actions = jax.random.normal(_key(seed), (B, H, A)) * 2.0 + 0.5
    mask = jnp.broadcast_to(jnp.arange(A) < real_dims, (B, A))
    return actions, mask


# ---------------------------------------------------------------- time samplers


@pytest.mark.parametrize("sampler", ["uniform", "logit_normal", "beta"])
def test_sample_flow_time_shape_dtype_range(sampler):
    config = FlowConfig(time_sampler=sampler)
    tau = flow.sample_flow_time(_key(1), 4096, config)
    assert tau.shape == (4096,)
    assert tau.dtype == jnp.float32
    assert bool(jnp.all((tau >= 0.0) & (tau <= 1.0)))


def test_uniform_sampler_moments():
    tau = np.asarray(flow.sample_flow_time(_key(2), 50_000, FlowConfig(time_sampler="uniform")))
    assert tau.max() < 1.0
    assert abs(tau.mean() - 0.5) < 0.01
    assert abs(tau.var() - 1.0 / 12.0) < 0.003


def test_logit_normal_sampler_moments():
    config = FlowConfig(time_sampler="logit_normal", logit_normal_mean=0.0, logit_normal_std=1.5)
    tau = np.asarray(flow.sample_flow_time(_key(3), 50_000, config), dtype=np.float64)
    assert abs(np.median(tau) - 0.5) < 0.01
    logits = np.log(tau) - np.log1p(-tau)
    assert abs(logits.mean() - 0.0) < 0.03
    assert abs(logits.std() - 1.5) < 0.03
    # A shifted mean moves the median to sigmoid(mean).
    shifted = dataclasses.replace(config, logit_normal_mean=1.0)
    tau_shifted = np.asarray(flow.sample_flow_time(_key(3), 50_000, shifted))
    assert abs(np.median(tau_shifted) - 1.0 / (1.0 + np.exp(-1.0))) < 0.01


def test_beta_sampler_is_pi0_noise_level_mirrored():
    config = FlowConfig(time_sampler="beta")  # Beta(1.5, 1), min noise level 0.001
    tau = np.asarray(flow.sample_flow_time(_key(4), 100_000, config), dtype=np.float64)
    noise_level = 1.0 - tau  # pi0's t: 1 is noise
    alpha, beta, m = config.beta_alpha, config.beta_beta, config.beta_min_time
    # t = m + (1 - m) * Beta(alpha, beta): mean and variance follow from the Beta's.
    beta_mean = alpha / (alpha + beta)
    beta_var = alpha * beta / ((alpha + beta) ** 2 * (alpha + beta + 1))
    expected_tau_mean = 1.0 - (m + (1.0 - m) * beta_mean)  # = 0.4006
    assert abs(tau.mean() - expected_tau_mean) < 0.005
    assert abs(tau.var() - (1.0 - m) ** 2 * beta_var) < 0.003
    # Never exactly clean: pi0 keeps t >= 0.001, i.e. tau <= 0.999.
    assert noise_level.min() >= m - 1e-6
    # It leans towards noise (small tau): density of t ~ sqrt(t), so P(tau < 0.5) = 1 - 0.5^1.5.
    assert abs((tau < 0.5).mean() - (1.0 - 0.5**1.5)) < 0.01


def test_unknown_sampler_is_named_in_error():
    config = FlowConfig(time_sampler="cosine_warp")
    with pytest.raises(ValueError, match="cosine_warp"):
        flow.sample_flow_time(_key(), 8, config)


# ---------------------------------------------------------------- path and target


def test_interpolate_endpoints_and_target():
    actions, _ = _actions_and_mask()
    noise = jax.random.normal(_key(5), actions.shape)
    x0 = flow.interpolate(noise, actions, jnp.zeros((B,)))
    x1 = flow.interpolate(noise, actions, jnp.ones((B,)))
    assert x0.shape == actions.shape and x0.dtype == actions.dtype
    np.testing.assert_array_equal(np.asarray(x0), np.asarray(noise))
    np.testing.assert_array_equal(np.asarray(x1), np.asarray(actions))
    # Each sample uses its own tau.
    tau = jnp.linspace(0.0, 1.0, B)
    x = flow.interpolate(noise, actions, tau)
    expected = (1 - tau[:, None, None]) * noise + tau[:, None, None] * actions
    np.testing.assert_allclose(np.asarray(x), np.asarray(expected), rtol=1e-6, atol=1e-6)
    v = flow.target_velocity(noise, actions)
    assert v.shape == actions.shape
    np.testing.assert_allclose(np.asarray(v), np.asarray(actions - noise), rtol=0, atol=0)
    # The target is the derivative of the path: a finite difference in tau reproduces it.
    delta = 1e-2
    tau_mid = jnp.full((B,), 0.3)
    finite_diff = (flow.interpolate(noise, actions, tau_mid + delta)
                   - flow.interpolate(noise, actions, tau_mid)) / delta
    np.testing.assert_allclose(np.asarray(finite_diff), np.asarray(v), atol=1e-3)


# ---------------------------------------------------------------- loss


def test_loss_shapes_and_metrics():
    actions, mask = _actions_and_mask()
    loss, metrics = flow.flow_matching_loss(lambda x, t: jnp.zeros_like(x), actions, mask,
                                            _key(6), FlowConfig())
    assert loss.shape == () and loss.dtype == jnp.float32
    assert {"loss", "velocity_norm", "target_norm"} <= set(metrics)
    assert float(metrics["velocity_norm"]) == 0.0
    assert float(metrics["target_norm"]) > 0.0
    np.testing.assert_allclose(float(metrics["loss"]), float(loss))


def test_loss_sees_the_convention():
    """The velocity_fn is fed x(tau) = (1 - tau) eps + tau a with the drawn tau and noise."""
    actions, mask = _actions_and_mask()
    config = FlowConfig(time_sampler="logit_normal")
    key = _key(7)
    noise, tau = flow.draw_flow_inputs(key, actions, config)
    seen = {}

    def velocity_fn(x, t):
        seen["x"], seen["tau"] = x, t
        return actions - noise  # exact conditional velocity a - eps

    loss, _ = flow.flow_matching_loss(velocity_fn, actions, mask, key, config)
    assert float(loss) < 1e-8
    np.testing.assert_array_equal(np.asarray(seen["tau"]), np.asarray(tau))
    expected_x = (1 - tau[:, None, None]) * noise + tau[:, None, None] * actions
    np.testing.assert_allclose(np.asarray(seen["x"]), np.asarray(expected_x), atol=1e-6)
    assert seen["tau"].shape == (B,)


def test_exact_conditional_field_from_state_has_zero_loss():
    """v(x, tau) = (a - x) / (1 - tau) recovers a - eps from the state alone; the beta sampler
    keeps 1 - tau >= 0.001, so the division stays well conditioned in float32."""
    actions, mask = _actions_and_mask()
    config = FlowConfig(time_sampler="beta")
    velocity_fn = lambda x, t: (actions - x) / (1.0 - t)[:, None, None]
    loss_fn = jax.jit(lambda k: flow.flow_matching_loss(velocity_fn, actions, mask, k, config))
    loss, _ = loss_fn(_key(8))
    assert float(loss) < 1e-8


def test_loss_value_matches_hand_computation():
    actions, mask = _actions_and_mask(real_dims=3)
    config = FlowConfig()
    key = _key(9)
    noise, _ = flow.draw_flow_inputs(key, actions, config)
    offset = jax.random.normal(_key(10), actions.shape)
    loss, _ = flow.flow_matching_loss(lambda x, t: actions - noise + offset, actions, mask, key,
                                      config)
    # Mean over real elements only: padding does not dilute the loss.
    expected = np.mean(np.square(np.asarray(offset)[..., :3]))
    np.testing.assert_allclose(float(loss), expected, rtol=1e-5)


def test_masked_dims_do_not_affect_loss():
    actions, mask = _actions_and_mask(real_dims=4)
    config = FlowConfig()
    key = _key(11)
    base = lambda x, t: 0.5 * x
    real = jnp.arange(A) < 4

    def perturbed(values):
        return lambda x, t: base(x, t) + values

    loss_base, metrics_base = flow.flow_matching_loss(base, actions, mask, key, config)
    # Anything on padded dims, even inf or NaN, leaves the loss and its gradient untouched.
    junk = jnp.where(real, 0.0, 1e6)
    for pad_value in (junk, jnp.where(real, 0.0, jnp.inf), jnp.where(real, 0.0, jnp.nan)):
        loss, metrics = flow.flow_matching_loss(perturbed(pad_value), actions, mask, key, config)
        assert float(loss) == float(loss_base)
        assert float(metrics["velocity_norm"]) == float(metrics_base["velocity_norm"])
    grad_fn = jax.grad(lambda s: flow.flow_matching_loss(
        lambda x, t: s * x + jnp.where(real, 0.0, jnp.nan), actions, mask, key, config)[0])
    assert bool(jnp.isfinite(grad_fn(0.5)))
    # On real dims it does change.
    loss_real, _ = flow.flow_matching_loss(perturbed(jnp.where(real, 0.1, 0.0)), actions, mask,
                                           key, config)
    assert abs(float(loss_real) - float(loss_base)) > 1e-4


def test_per_sample_mask_normalises_by_real_count():
    """Two embodiments in one batch: each real element weighs the same regardless of padding."""
    actions = jnp.zeros((2, H, A))
    mask = jnp.array([[True] * A, [True, True] + [False] * (A - 2)])
    config = FlowConfig()
    key = _key(12)
    noise, _ = flow.draw_flow_inputs(key, actions, config)
    offset = jnp.ones((2, H, A))
    loss, _ = flow.flow_matching_loss(lambda x, t: -noise + offset, actions, mask, key, config)
    np.testing.assert_allclose(float(loss), 1.0, rtol=1e-6)
    # All padding: defined as zero rather than NaN.
    loss_empty, _ = flow.flow_matching_loss(lambda x, t: x, actions, jnp.zeros((2, A), bool),
                                            key, config)
    assert float(loss_empty) == 0.0


def test_loss_rejects_bad_shapes():
    actions, mask = _actions_and_mask()
    with pytest.raises(ValueError, match="velocity_fn returned shape"):
        flow.flow_matching_loss(lambda x, t: x[..., :2], actions, mask, _key(), FlowConfig())
    with pytest.raises(ValueError, match="action_mask"):
        flow.flow_matching_loss(lambda x, t: x, actions, mask[:, :2], _key(), FlowConfig())


# ---------------------------------------------------------------- Euler sampler


def test_sample_actions_shape_dtype_and_constant_field():
    noise = jax.random.normal(_key(13), (B, H, A))
    drift = jnp.linspace(-1.0, 1.0, A)
    constant = lambda x, t: jnp.broadcast_to(drift, x.shape)
    for steps in (1, 3, 10):
        out = flow.sample_actions(constant, noise, steps, max_steps=16)
        assert out.shape == noise.shape and out.dtype == noise.dtype
        # x(1) = eps + c for a constant field, whatever the step count.
        np.testing.assert_allclose(np.asarray(out), np.asarray(noise + drift), atol=1e-5)


def test_sample_actions_visits_expected_times():
    """Euler from tau = 0: the field is evaluated at 0, 1/N, ..., (N-1)/N; for v = tau that sums
    to (N - 1) / (2N)."""
    noise = jnp.zeros((2, 1, 1))
    for steps in (1, 4, 10):
        out = flow.sample_actions(lambda x, t: jnp.broadcast_to(t[:, None, None], x.shape),
                                  noise, steps, max_steps=10)
        np.testing.assert_allclose(np.asarray(out), (steps - 1) / (2 * steps), atol=1e-6)


def test_sample_actions_rejects_bad_step_counts():
    noise = jnp.zeros((1, 2, 2))
    field = lambda x, t: x
    for bad in (0, -1, 11):
        with pytest.raises(ValueError, match="num_steps"):
            flow.sample_actions(field, noise, bad, max_steps=10)
    with pytest.raises(ValueError, match="num_steps"):
        flow.sample_actions_from_key(field, _key(), (1, 2, 2), 11, max_steps=10)
    with pytest.raises(ValueError, match="max_steps"):
        flow.sample_actions(field, noise, 1, max_steps=0)


def test_sample_actions_compiles_once_for_any_step_count():
    """One program for every step count: the count is a traced value, not a static argument."""
    noise = jax.random.normal(_key(14), (B, H, A))
    linear = lambda x, t: -x  # Euler gives x0 * (1 - 1/N)^N: depends on N
    constant = lambda x, t: jnp.full_like(x, 0.25)
    sample_linear = jax.jit(lambda n, eps: flow.sample_actions(linear, eps, n, max_steps=16))
    sample_constant = jax.jit(lambda n, eps: flow.sample_actions(constant, eps, n, max_steps=16))
    outs_linear, outs_constant = {}, {}
    for steps in (3, 5, 10):
        outs_linear[steps] = np.asarray(sample_linear(jnp.int32(steps), noise))
        outs_constant[steps] = np.asarray(sample_constant(jnp.int32(steps), noise))
        np.testing.assert_allclose(outs_linear[steps], np.asarray(noise) * (1 - 1 / steps) ** steps,
                                   rtol=1e-5, atol=1e-6)
    assert sample_linear._cache_size() == 1
    assert sample_constant._cache_size() == 1
    assert not np.allclose(outs_linear[3], outs_linear[10])
    np.testing.assert_allclose(outs_constant[3], outs_constant[10], atol=1e-6)
    np.testing.assert_allclose(outs_constant[5], np.asarray(noise) + 0.25, atol=1e-6)
    # A traced count beyond max_steps is clipped, not run unbounded.
    np.testing.assert_allclose(np.asarray(sample_linear(jnp.int32(99), noise)),
                               np.asarray(noise) * (1 - 1 / 16) ** 16, rtol=1e-5, atol=1e-6)
    assert sample_linear._cache_size() == 1


def test_sample_actions_from_key():
    field = lambda x, t: jnp.zeros_like(x)
    out = flow.sample_actions_from_key(field, _key(15), (4096, 2, 3), 2, max_steps=4)
    assert out.shape == (4096, 2, 3) and out.dtype == jnp.float32
    values = np.asarray(out)
    assert abs(values.mean()) < 0.02 and abs(values.std() - 1.0) < 0.02
    out_bf16 = flow.sample_actions_from_key(field, _key(15), (2, 2, 3), 2, max_steps=4,
                                            dtype=jnp.bfloat16)
    assert out_bf16.dtype == jnp.bfloat16


# ---------------------------------------------------------------- inpainted sampler (RTC)


def _row_mixing_field(seed: int = 16):
    """A field whose every row depends on every other row (as attention makes the network)."""
    mixing = jax.random.normal(_key(seed), (H, H)) * 0.4
    return lambda x, t: jnp.einsum("ij,bja->bia", mixing, x) * (1.0 + t[:, None, None]) + jnp.sin(x)


def test_inpainted_sampler_reproduces_prefix_rows_exactly():
    noise, prefix = jax.random.normal(_key(17), (B, H, A)), jax.random.normal(_key(18), (B, H, A))
    weights = jnp.array([1.0, 1.0, 0.5, 0.0])
    field = _row_mixing_field()
    for steps in (1, 4, 10):
        out = flow.sample_actions_inpainted(field, noise, prefix, weights, steps, max_steps=16)
        assert out.shape == noise.shape and out.dtype == noise.dtype
        np.testing.assert_array_equal(np.asarray(out[:, :2]), np.asarray(prefix[:, :2]))
        plain = flow.sample_actions(field, noise, steps, max_steps=16)
        # From the second step on, the free rows see the known ones through the field and leave
        # the plain sample (one step evaluates the field at the noise alone).
        assert np.allclose(np.asarray(out[:, 3]), np.asarray(plain[:, 3]), atol=1e-3) == (
            steps == 1)


def test_inpainted_rows_follow_the_flow_interpolant_of_the_prefix():
    """The field sees a known row at (1 - tau) eps + tau y at every Euler time tau_i = i / N,
    exactly as if the row were replaced by the prefix's interpolant before each call. Row 1
    integrates row 0 (v_1 = x_0), so it ends at eps_1 + (1 - m) eps_0 + m y_0 with m the mean
    of the tau_i, (N - 1) / (2N)."""
    def copy_row0_into_row1(x, t):
        return jnp.zeros_like(x).at[:, 1].set(x[:, 0])

    noise, prefix = jax.random.normal(_key(19), (B, H, A)), jax.random.normal(_key(20), (B, H, A))
    weights = jnp.array([1.0, 0.0, 0.0, 0.0])
    for steps in (1, 3, 10):
        out = flow.sample_actions_inpainted(copy_row0_into_row1, noise, prefix, weights, steps,
                                            max_steps=16)
        m = (steps - 1) / (2 * steps)
        expected = noise[:, 1] + (1 - m) * noise[:, 0] + m * prefix[:, 0]
        np.testing.assert_allclose(np.asarray(out[:, 1]), np.asarray(expected), atol=1e-5)
        np.testing.assert_array_equal(np.asarray(out[:, 2:]), np.asarray(noise[:, 2:]))


def test_soft_weights_blend_the_prefix_with_the_models_clean_estimate():
    """For the field of a point mass at `a`, v = (a - x) / (1 - tau), the model's clean
    estimate is always a, and a row of weight w ends at w y + (1 - w) a, whatever N."""
    a = jax.random.normal(_key(21), (B, H, A))
    point_mass = lambda x, t: (a - x) / (1.0 - t[:, None, None])
    noise, prefix = jax.random.normal(_key(22), (B, H, A)), jax.random.normal(_key(23), (B, H, A))
    weights = jnp.array([1.0, 0.75, 0.2, 0.0])
    expected = weights[None, :, None] * prefix + (1 - weights[None, :, None]) * a
    for steps in (1, 5, 10):
        out = flow.sample_actions_inpainted(point_mass, noise, prefix, weights, steps,
                                            max_steps=16)
        np.testing.assert_allclose(np.asarray(out), np.asarray(expected), atol=1e-5)
    # Per-sample weights [b, h] are accepted as well.
    per_sample = jnp.broadcast_to(weights, (B, H))
    out = flow.sample_actions_inpainted(point_mass, noise, prefix, per_sample, 5, max_steps=16)
    np.testing.assert_allclose(np.asarray(out), np.asarray(expected), atol=1e-5)


def test_zero_weights_are_the_plain_sampler_bit_for_bit():
    field = _row_mixing_field()
    prefix = jax.random.normal(_key(24), (B, H, A))
    plain = exact_jit(lambda n, key: flow.sample_actions_from_key(field, key, (B, H, A), n, 16))
    inpainted = exact_jit(lambda n, key: flow.sample_actions_from_key(
        field, key, (B, H, A), n, 16, prefix=prefix, prefix_weights=jnp.zeros((H,))))
    for steps in (1, 4, 10):
        np.testing.assert_array_equal(np.asarray(inpainted(jnp.int32(steps), _key(25))),
                                      np.asarray(plain(jnp.int32(steps), _key(25))))


def test_inpainted_sampler_compiles_once_for_any_step_count_and_weights():
    field = _row_mixing_field()
    noise, prefix = jax.random.normal(_key(26), (B, H, A)), jax.random.normal(_key(27), (B, H, A))
    sample = jax.jit(lambda n, w: flow.sample_actions_inpainted(field, noise, prefix, w, n,
                                                                max_steps=16))
    for steps, weights in ((3, [1.0, 0.0, 0.0, 0.0]), (10, [1.0, 1.0, 0.3, 0.0]),
                           (99, [0.0, 0.0, 0.0, 0.0])):
        out = sample(jnp.int32(steps), jnp.asarray(weights))
        assert np.isfinite(np.asarray(out)).all()
    assert sample._cache_size() == 1


def test_inpainted_sampler_rejects_bad_shapes():
    field = lambda x, t: x
    noise = jnp.zeros((B, H, A))
    with pytest.raises(ValueError, match="prefix has shape"):
        flow.sample_actions_inpainted(field, noise, jnp.zeros((B, H + 1, A)), jnp.zeros(H), 2, 4)
    with pytest.raises(ValueError, match="prefix_weights has shape"):
        flow.sample_actions_inpainted(field, noise, noise, jnp.zeros(H + 1), 2, 4)
    with pytest.raises(ValueError, match="prefix_weights has shape"):
        flow.sample_actions_inpainted(field, noise, noise, jnp.zeros((B + 1, H)), 2, 4)
    with pytest.raises(ValueError, match="num_steps"):
        flow.sample_actions_inpainted(field, noise, noise, jnp.zeros(H), 5, 4)
    with pytest.raises(ValueError, match="prefix goes with prefix_weights"):
        flow.sample_actions_from_key(field, _key(), (B, H, A), 2, 4, prefix=noise)


# ---------------------------------------------------------------- training-time RTC (loss)

RTC = FlowConfig(training_rtc=True, rtc_max_delay=H - 1)


def _token_time(t):
    """Per-example [b] or per-token [b, h] flow time as [b, h or 1, 1], to scale a chunk."""
    return t[:, None, None] if t.ndim == 1 else t[:, :, None]


def _seen_by_the_model(actions, mask, key, config=RTC):
    """The (x, t) the RTC loss hands its velocity_fn, and the prefix read back from t (the
    uniform sampler's tau < 1, so tau = 1 marks exactly the clean prefix tokens)."""
    seen = {}

    def velocity_fn(x, t):
        seen["x"], seen["t"] = np.asarray(x), np.asarray(t)
        return jnp.zeros_like(x)

    flow.flow_matching_loss(velocity_fn, actions, mask, key, config)
    return seen["x"], seen["t"], seen["t"] == 1.0


def test_rtc_delays_are_uniform_up_to_the_max_and_clipped_below_the_chunk():
    delays = np.asarray(flow.draw_rtc_delays(_key(40), 36_000, 30, 8))
    assert delays.dtype == np.int32 and delays.min() == 0 and delays.max() == 8
    np.testing.assert_allclose(np.bincount(delays) / len(delays), 1 / 9, atol=0.01)
    # A chunk of 4 keeps one action to learn, whatever the max.
    assert np.asarray(flow.draw_rtc_delays(_key(41), 1000, 4, 8)).max() == 3
    assert not np.asarray(flow.draw_rtc_delays(_key(42), 100, 4, 0)).any()
    with pytest.raises(ValueError, match="max_delay"):
        flow.draw_rtc_delays(_key(), 4, 4, -1)


def test_rtc_loss_feeds_the_prefix_clean_at_time_one_and_the_rest_as_before():
    actions, mask = _actions_and_mask()
    key = _key(43)
    noise, tau = (np.asarray(v) for v in flow.draw_flow_inputs(key, actions, RTC))
    x, t, prefix = _seen_by_the_model(actions, mask, key)
    assert t.shape == (B, H) and t.dtype == np.float32
    delays = prefix.sum(axis=1)
    # A leading run of d tokens per example, d over its whole range [0, H - 1].
    np.testing.assert_array_equal(prefix, np.arange(H)[None, :] < delays[:, None])
    assert set(delays) == set(range(H))
    # The other tokens are at the example's own tau, from the same draw as without RTC.
    np.testing.assert_array_equal(t[~prefix], np.broadcast_to(tau[:, None], (B, H))[~prefix])
    np.testing.assert_array_equal(x[prefix], np.asarray(actions)[prefix])  # bit for bit
    path = (1 - tau[:, None, None]) * noise + tau[:, None, None] * np.asarray(actions)
    np.testing.assert_allclose(x[~prefix], path[~prefix], atol=1e-6)


def test_rtc_loss_masks_exactly_the_prefix_tokens():
    """Changing a prefix token's target leaves the loss as it is, changing any other token's
    moves it; the loss is the mean over the real elements of the tokens kept."""
    actions, mask = _actions_and_mask(real_dims=3)
    key = _key(44)
    noise, _ = flow.draw_flow_inputs(key, actions, RTC)
    _, _, prefix = _seen_by_the_model(actions, mask, key)
    zero_field = lambda x, t: jnp.zeros_like(x)
    loss = lambda a: float(flow.flow_matching_loss(zero_field, a, mask, key, RTC)[0])
    base = loss(actions)
    kept = ~prefix[:, :, None] & np.asarray(mask)[:, None, :]
    error = np.asarray(actions - noise)  # target a - eps, prediction 0
    np.testing.assert_allclose(base, np.sum(np.square(error) * kept) / kept.sum(), rtol=1e-5)
    example = int(np.argmax(prefix.sum(axis=1)))  # the longest prefix, H - 1 tokens
    d = int(prefix[example].sum())
    for token in range(H):
        moved = loss(actions.at[example, token, 0].add(3.0))
        if token < d:
            assert moved == base, token
        else:
            assert abs(moved - base) > 1e-4, token
    # Whatever the model predicts on the prefix, even NaN, reaches neither loss nor gradient.
    junk = jnp.where(jnp.asarray(prefix)[:, :, None], jnp.nan, jnp.zeros_like(actions))
    assert float(flow.flow_matching_loss(lambda x, t: junk, actions, mask, key, RTC)[0]) == base
    grad = jax.grad(lambda s: flow.flow_matching_loss(lambda x, t: s * x + junk, actions, mask,
                                                      key, RTC)[0])(0.5)
    assert bool(jnp.isfinite(grad))


def test_rtc_loss_with_zero_delay_is_the_plain_loss():
    actions, mask = _actions_and_mask()
    key = _key(45)
    field = lambda x, t: 0.5 * x + _token_time(t)
    plain, plain_metrics = flow.flow_matching_loss(field, actions, mask, key, FlowConfig())
    zero, metrics = flow.flow_matching_loss(field, actions, mask, key,
                                            dataclasses.replace(RTC, rtc_max_delay=0))
    assert float(zero) == float(plain)
    assert float(metrics["rtc_delay_mean"]) == 0.0 and "rtc_delay_mean" not in plain_metrics
    np.testing.assert_allclose(float(metrics["velocity_norm"]),
                               float(plain_metrics["velocity_norm"]), rtol=1e-6)


def test_interpolate_with_per_token_time():
    actions, _ = _actions_and_mask()
    noise = jax.random.normal(_key(46), actions.shape)
    tau = jax.random.uniform(_key(47), (B, H))
    x = flow.interpolate(noise, actions, tau)
    expected = (1 - tau[:, :, None]) * noise + tau[:, :, None] * actions
    np.testing.assert_allclose(np.asarray(x), np.asarray(expected), rtol=1e-6, atol=1e-6)
    prefix_time = flow.prefix_flow_time(jnp.full((B,), 0.3), jnp.arange(B) % H, H)
    np.testing.assert_array_equal(np.asarray(prefix_time == 1.0),
                                  np.arange(H)[None, :] < (np.arange(B) % H)[:, None])


# ---------------------------------------------------------------- clean-prefix sampler


def _per_token_mixing_field(seed: int = 48):
    """`_row_mixing_field` for per-token time: every row depends on every other row."""
    mixing = jax.random.normal(_key(seed), (H, H)) * 0.4
    return lambda x, t: jnp.einsum("ij,bja->bia", mixing, x) * (1.0 + _token_time(t)) + jnp.sin(x)


def test_prefix_sampler_keeps_the_prefix_exactly_and_integrates_the_rest():
    noise, prefix = jax.random.normal(_key(49), (B, H, A)), jax.random.normal(_key(50), (B, H, A))
    prefix_len = jnp.arange(B, dtype=jnp.int32) % H
    field = _per_token_mixing_field()
    out = np.asarray(flow.sample_actions_with_prefix(field, noise, prefix, prefix_len, 4, 8))
    clean = np.arange(H)[None, :] < np.asarray(prefix_len)[:, None]
    np.testing.assert_array_equal(out[clean], np.asarray(prefix)[clean])
    assert np.isfinite(out).all()
    # The field sees the prefix at tau = 1 and the rest at the step's tau_i = i / N: with v =
    # the mean time over the chunk's rows, a free row moves by sum_i (d + (H - d) tau_i) / (H N).
    mean_time = lambda x, t: jnp.broadcast_to(jnp.mean(t, axis=1)[:, None, None], x.shape)
    moved = np.asarray(flow.sample_actions_with_prefix(mean_time, noise, prefix, prefix_len, 4,
                                                       8) - noise)
    d = np.asarray(prefix_len, np.float64)[:, None, None]
    expected = np.broadcast_to((d + (H - d) * 3 / 8) / H, moved.shape)
    np.testing.assert_allclose(moved[~clean], expected[~clean], rtol=1e-5)
    # The free rows follow the prefix: another prefix moves them, the same prefix does not.
    other = np.asarray(flow.sample_actions_with_prefix(_per_token_mixing_field(), noise,
                                                       prefix + 1.0, prefix_len, 4, 8))
    free = ~clean & (np.asarray(prefix_len) > 0)[:, None]
    assert not np.allclose(out[free], other[free], atol=1e-3)
    no_prefix = np.asarray(prefix_len) == 0
    np.testing.assert_array_equal(out[no_prefix], other[no_prefix])


def test_prefix_sampler_without_a_prefix_is_the_plain_sampler_bit_for_bit():
    noise, prefix = jax.random.normal(_key(51), (B, H, A)), jax.random.normal(_key(52), (B, H, A))
    field = lambda x, t: jnp.sin(x) - 0.5 * x  # reads no time: the same field either way
    plain = flow.sample_actions(field, noise, 5, max_steps=8)
    empty = flow.sample_actions_with_prefix(field, noise, prefix, jnp.zeros((B,), jnp.int32), 5,
                                            max_steps=8)
    np.testing.assert_array_equal(np.asarray(empty), np.asarray(plain))
    # A prefix as long as the chunk is clipped: the last row is still sampled.
    full = np.asarray(flow.sample_actions_with_prefix(field, noise, prefix,
                                                      jnp.full((B,), H, jnp.int32), 5, 8))
    np.testing.assert_array_equal(full[:, :-1], np.asarray(prefix)[:, :-1])
    assert not np.allclose(full[:, -1], np.asarray(prefix)[:, -1])


def test_prefix_sampler_compiles_once_for_any_step_count_and_prefix_lengths():
    noise, prefix = jax.random.normal(_key(53), (B, H, A)), jax.random.normal(_key(54), (B, H, A))
    sample = jax.jit(lambda n, d: flow.sample_actions_with_prefix(
        _per_token_mixing_field(), noise, prefix, d, n, max_steps=8))
    for steps, offset in ((2, 0), (5, 1), (8, 3)):
        d = (jnp.arange(B, dtype=jnp.int32) + offset) % H
        out = np.asarray(sample(jnp.int32(steps), d))
        clean = np.arange(H)[None, :] < np.asarray(d)[:, None]
        np.testing.assert_array_equal(out[clean], np.asarray(prefix)[clean])
    assert sample._cache_size() == 1


def test_prefix_sampler_from_key_and_its_refusals():
    field = _per_token_mixing_field()
    prefix = jax.random.normal(_key(55), (B, H, A))
    d = jnp.ones((B,), jnp.int32)
    out = flow.sample_actions_from_key(field, _key(56), (B, H, A), 3, 8, prefix=prefix,
                                       prefix_len=d)
    noise = jax.random.normal(_key(56), (B, H, A))
    np.testing.assert_array_equal(np.asarray(out), np.asarray(
        flow.sample_actions_with_prefix(field, noise, prefix, d, 3, 8)))
    with pytest.raises(ValueError, match="prefix_len"):
        flow.sample_actions_from_key(field, _key(), (B, H, A), 3, 8, prefix_len=d)
    with pytest.raises(ValueError, match="prefix_len"):
        flow.sample_actions_from_key(field, _key(), (B, H, A), 3, 8, prefix=prefix,
                                     prefix_weights=jnp.ones((H,)), prefix_len=d)
    with pytest.raises(ValueError, match="prefix goes with"):
        flow.sample_actions_from_key(field, _key(), (B, H, A), 3, 8, prefix=prefix)
    with pytest.raises(ValueError, match="prefix has shape"):
        flow.sample_actions_with_prefix(field, noise, prefix[:, :2], d, 3, 8)
    with pytest.raises(ValueError, match="prefix_len has shape"):
        flow.sample_actions_with_prefix(field, noise, prefix, d[:2], 3, 8)
    with pytest.raises(ValueError, match="prefix_len has shape"):
        flow.sample_actions_with_prefix(field, noise, prefix, d.astype(jnp.float32), 3, 8)


# ---------------------------------------------------------------- Gaussian mixture end to end

MIX_WEIGHTS = np.array([0.5, 0.3, 0.2])
MIX_MEANS = np.array([  # [K, h=2, a=2], far apart relative to their spread
    [[2.0, 0.0], [0.0, 1.0]],
    [[-1.5, 1.5], [1.0, -1.0]],
    [[0.0, -2.0], [-1.5, 0.5]],
])
MIX_STDS = np.array([0.20, 0.30, 0.15])


def _mixture_velocity(x, tau):
    """The marginal field E[a - eps | x(tau) = x] for a Gaussian-mixture data distribution.

    Given component k, a ~ N(mu_k, s_k^2 I) and x = (1 - tau) eps + tau a is Gaussian with mean
    tau mu_k and variance var_k = (1 - tau)^2 + tau^2 s_k^2 per element, so the posterior over k
    is a softmax of log w_k + N(x; tau mu_k, var_k I), and by Gaussian conditioning
        E[a | x, k]   = mu_k + (tau s_k^2 / var_k) (x - tau mu_k)
        E[eps | x, k] = ((1 - tau) / var_k) (x - tau mu_k).
    """
    weights, means, stds = (jnp.asarray(v, jnp.float32) for v in (MIX_WEIGHTS, MIX_MEANS, MIX_STDS))
    dim = means[0].size
    tau_b = tau[:, None, None, None]  # [b, 1, 1, 1] against [b, K, h, a]
    var = (1.0 - tau)[:, None] ** 2 + tau[:, None] ** 2 * stds[None, :] ** 2  # [b, K]
    centred = x[:, None] - tau_b * means[None]  # [b, K, h, a]
    log_post = (jnp.log(weights)[None] - 0.5 * dim * jnp.log(var)
                - 0.5 * jnp.sum(centred**2, axis=(-2, -1)) / var)
    post = jax.nn.softmax(log_post, axis=-1)[..., None, None]  # [b, K, 1, 1]
    var_b = var[..., None, None]
    mean_a = means[None] + tau_b * stds[None, :, None, None] ** 2 / var_b * centred
    mean_eps = (1.0 - tau_b) / var_b * centred
    return jnp.sum(post * (mean_a - mean_eps), axis=1)


def _mixture_moments():
    flat_means = MIX_MEANS.reshape(len(MIX_WEIGHTS), -1)
    mean = MIX_WEIGHTS @ flat_means
    second = sum(w * (s**2 * np.eye(flat_means.shape[1]) + np.outer(m, m))
                 for w, m, s in zip(MIX_WEIGHTS, flat_means, MIX_STDS, strict=True))
    return mean, second - np.outer(mean, mean)


def _assign(samples):
    flat_means = MIX_MEANS.reshape(len(MIX_WEIGHTS), -1)
    distances = np.sum((samples[:, None, :] - flat_means[None]) ** 2, axis=-1)
    return np.argmin(distances, axis=1)


def test_gaussian_mixture_field_is_the_loss_minimiser():
    """The closed-form field beats a perturbed one under the flow-matching loss (sanity check of
    the derivation the sampling test relies on)."""
    key_comp, key_data, key_loss = jax.random.split(_key(16), 3)
    n = 8192
    comps = jax.random.choice(key_comp, 3, (n,), p=jnp.asarray(MIX_WEIGHTS))
    data = (jnp.asarray(MIX_MEANS, jnp.float32)[comps]
            + jnp.asarray(MIX_STDS, jnp.float32)[comps][:, None, None]
            * jax.random.normal(key_data, (n, 2, 2)))
    mask = jnp.ones((n, 2), bool)
    config = FlowConfig()
    exact, _ = flow.flow_matching_loss(_mixture_velocity, data, mask, key_loss, config)
    for scale in (0.9, 1.1):
        worse, _ = flow.flow_matching_loss(lambda x, t, s=scale: s * _mixture_velocity(x, t),
                                           data, mask, key_loss, config)
        assert float(worse) > float(exact)


def _mixture_sample_errors(samples):
    """Distances of a sample set from the mixture: overall moments, weights, per-cluster stats."""
    mean, cov = _mixture_moments()
    labels = _assign(samples)
    weights = np.bincount(labels, minlength=3) / len(samples)
    members = [samples[labels == k] for k in range(3)]
    return {
        "mean": np.abs(samples.mean(axis=0) - mean).max(),
        "cov": np.abs(np.cov(samples, rowvar=False) - cov).max(),
        "weights": np.abs(weights - MIX_WEIGHTS).max(),
        "cluster_mean": max(np.abs(m.mean(axis=0) - MIX_MEANS[k].ravel()).max()
                            for k, m in enumerate(members)),
        # Ratio of each cluster's spread to its data std: 1 is exact, < 1 a contraction.
        "spread": np.array([m.std(axis=0).mean() / MIX_STDS[k] for k, m in enumerate(members)]),
    }


def test_gaussian_mixture_sampling_recovers_data_distribution():
    num_samples = 20_000
    sample = jax.jit(lambda n, k: flow.sample_actions_from_key(
        _mixture_velocity, k, (num_samples, 2, 2), n, max_steps=100))
    errors = {}
    for steps in (100, 10):
        samples = np.asarray(sample(jnp.int32(steps), _key(17))).reshape(num_samples, -1)
        assert np.all(np.isfinite(samples))
        errors[steps] = _mixture_sample_errors(samples)
    assert sample._cache_size() == 1

    fine = errors[100]
    assert fine["mean"] < 0.05, fine
    assert fine["cov"] < 0.06, fine
    assert fine["weights"] < 0.015, fine
    assert fine["cluster_mean"] < 0.03, fine
    assert np.all(np.abs(fine["spread"] - 1.0) < 0.05), fine

    # Ten steps land in the right clusters with the right weights. Euler is first order, and on
    # clusters this tight (std 0.15-0.3) its bias shows as a contraction of each cluster by
    # roughly 10-20%; it shrinks in proportion to the step size, as the 100-step run shows.
    coarse = errors[10]
    assert coarse["mean"] < 0.1, coarse
    assert coarse["cov"] < 0.3, coarse
    assert coarse["weights"] < 0.03, coarse
    assert coarse["cluster_mean"] < 0.15, coarse
    assert np.all((coarse["spread"] > 0.7) & (coarse["spread"] < 1.0)), coarse
    assert np.all(np.abs(fine["spread"] - 1.0) < np.abs(coarse["spread"] - 1.0))
