"""MM-DiT action expert: shapes, numerics, adaLN-Zero, masking, RoPE, presets and FLOPs."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psi0_jax.configs.base import ConfigError
from psi0_jax.configs.system1 import FlowConfig
from psi0_jax.system1.action_expert import ActionExpert
from psi0_jax.system1.mmdit import (
    MMDiT,
    count_params,
    forward_flops_per_sample,
    get_model_preset,
    init_params,
    pair_stream_params,
    stack_block_params,
    token_modulations,
    unpair_stream_params,
    unstack_block_params,
)
from tests.system1.params import assert_remat_keeps_the_gradients, perturb

TINY = get_model_preset("tiny")
BATCH = 2
NUM_CONTEXT = 8
NUM_VALID_CONTEXT = 5  # the last NUM_CONTEXT - NUM_VALID_CONTEXT context tokens are padding
CHUNK = 16


@functools.cache
def jitted_apply(config):
    model = MMDiT(config)
    return jax.jit(lambda params, inputs: model.apply({"params": params}, **inputs))


def make_inputs(config, chunk_len=CHUNK, seed=0):
    keys = jax.random.split(jax.random.key(seed), 4)
    mask = jnp.arange(NUM_CONTEXT) < NUM_VALID_CONTEXT
    return {
        "context_tokens": jax.random.normal(keys[0], (BATCH, NUM_CONTEXT, config.context_dim)),
        "context_mask": jnp.broadcast_to(mask, (BATCH, NUM_CONTEXT)),
        "proprio": jax.random.normal(keys[1], (BATCH, config.proprio_dim)),
        "noisy_actions": jax.random.normal(keys[2], (BATCH, chunk_len, config.action_dim)),
        "flow_time": jax.random.uniform(keys[3], (BATCH,)),
    }


@pytest.fixture(scope="module")
def tiny_params():
    return init_params(TINY, jax.random.key(0), CHUNK, NUM_CONTEXT)


@pytest.fixture(scope="module")
def perturbed_params(tiny_params):
    """Init params plus noise, so that zero-initialised gates and outputs are live."""
    leaves, treedef = jax.tree_util.tree_flatten(tiny_params)
    keys = jax.random.split(jax.random.key(1), len(leaves))
    noisy = [leaf + 0.05 * jax.random.normal(k, leaf.shape, leaf.dtype)
             for leaf, k in zip(leaves, keys, strict=True)]
    return jax.tree_util.tree_unflatten(treedef, noisy)


@pytest.fixture(scope="module")
def inputs():
    return make_inputs(TINY)


@pytest.fixture(scope="module")
def perturbed_output(perturbed_params, inputs):
    return np.asarray(jitted_apply(TINY)(perturbed_params, inputs))


def test_output_shape_and_dtypes(tiny_params, perturbed_params, inputs, perturbed_output):
    assert perturbed_output.shape == (BATCH, CHUNK, TINY.action_dim)
    assert perturbed_output.dtype == np.float32
    assert np.isfinite(perturbed_output).all()
    assert {leaf.dtype for leaf in jax.tree_util.tree_leaves(tiny_params)} == {np.dtype("float32")}

    bf16 = dataclasses.replace(TINY, dtype="bfloat16")
    bf16_shapes = jax.eval_shape(lambda k: init_params(bf16, k, CHUNK, NUM_CONTEXT),
                                 jax.random.key(0))
    assert {leaf.dtype for leaf in jax.tree_util.tree_leaves(bf16_shapes)} == {np.dtype("float32")}
    assert jax.tree_util.tree_structure(bf16_shapes) == jax.tree_util.tree_structure(tiny_params)

    bf16_output = np.asarray(jitted_apply(bf16)(perturbed_params, inputs))
    assert bf16_output.shape == perturbed_output.shape
    assert bf16_output.dtype == np.float32
    # Same weights, lower-precision compute: close to the float32 answer, not identical.
    scale = np.abs(perturbed_output).max()
    assert np.abs(bf16_output - perturbed_output).max() < 0.05 * scale
    assert not np.array_equal(bf16_output, perturbed_output)


def test_zero_init_gives_zero_velocity(tiny_params, inputs, perturbed_output):
    velocity = np.asarray(jitted_apply(TINY)(tiny_params, inputs))
    assert np.all(velocity == 0.0)
    assert np.abs(perturbed_output).max() > 1e-3


def test_context_mask_hides_padding_tokens(perturbed_params, inputs, perturbed_output):
    apply = jitted_apply(TINY)
    tokens = inputs["context_tokens"]
    changed_padding = tokens.at[:, NUM_CONTEXT - 1].add(10.0)
    output = apply(perturbed_params, {**inputs, "context_tokens": changed_padding})
    np.testing.assert_allclose(output, perturbed_output, rtol=0, atol=1e-6)

    changed_real = tokens.at[:, 0].add(10.0)
    output = apply(perturbed_params, {**inputs, "context_tokens": changed_real})
    assert np.abs(np.asarray(output) - perturbed_output).max() > 1e-3

    # Proprio and action tokens stay valid keys, so a fully padded context is still finite.
    no_context = {**inputs, "context_mask": jnp.zeros_like(inputs["context_mask"])}
    assert np.isfinite(np.asarray(apply(perturbed_params, no_context))).all()


def test_rope_makes_action_order_matter(perturbed_params, inputs, perturbed_output):
    apply = jitted_apply(TINY)
    perm = np.random.default_rng(0).permutation(CHUNK)
    permuted = {**inputs, "noisy_actions": inputs["noisy_actions"][:, perm]}
    output = np.asarray(apply(perturbed_params, permuted))
    # Without positions, attention would be permutation-equivariant: output == old output[perm].
    assert np.abs(output - perturbed_output[:, perm]).max() > 1e-3


def test_context_order_does_not_matter(perturbed_params, inputs, perturbed_output):
    # Context tokens are unrotated (all at RoPE position 0): reordering them, mask included,
    # leaves the velocity unchanged up to float summation order.
    perm = np.random.default_rng(1).permutation(NUM_CONTEXT)
    permuted = {**inputs, "context_tokens": inputs["context_tokens"][:, perm],
                "context_mask": inputs["context_mask"][:, perm]}
    output = np.asarray(jitted_apply(TINY)(perturbed_params, permuted))
    np.testing.assert_allclose(output, perturbed_output, rtol=0, atol=1e-5)


def test_chunk_lengths(perturbed_params):
    short = make_inputs(TINY, chunk_len=5)
    output = np.asarray(jitted_apply(TINY)(perturbed_params, short))
    assert output.shape == (BATCH, 5, TINY.action_dim)
    assert np.isfinite(output).all()

    too_long = make_inputs(TINY, chunk_len=TINY.max_action_len + 1)
    with pytest.raises(ValueError, match="max_action_len"):
        MMDiT(TINY).apply({"params": perturbed_params}, **too_long)


def test_wrong_input_width_names_the_input(perturbed_params, inputs):
    bad = {**inputs, "proprio": jnp.zeros((BATCH, TINY.proprio_dim + 1))}
    with pytest.raises(ValueError, match="proprio"):
        MMDiT(TINY).apply({"params": perturbed_params}, **bad)


def test_remat_gives_the_same_gradients(perturbed_params, inputs):
    assert_remat_keeps_the_gradients(perturbed_params, TINY, inputs)


@pytest.mark.skipif(jax.default_backend() == "gpu", reason="checks the CPU error path")
def test_cudnn_off_gpu_is_a_clear_error(perturbed_params, inputs):
    cudnn = dataclasses.replace(TINY, attention_impl="cudnn", dtype="bfloat16")
    with pytest.raises(ConfigError, match="attention_impl='xla'"):
        MMDiT(cudnn).apply({"params": perturbed_params}, **inputs)


def test_psi0_preset_size():
    config = get_model_preset("psi0")
    config.validate()
    shapes = jax.eval_shape(lambda k: init_params(config, k, 30, 64), jax.random.key(0))
    num_params = count_params(shapes)
    print(f"psi0 preset: width={config.width} depth={config.depth} heads={config.num_heads} "
          f"params={num_params:,}")
    assert 450e6 <= num_params <= 550e6
    assert config.dtype == "bfloat16" and config.param_dtype == "float32"


def test_forward_flops(tiny_params, inputs):
    flops = forward_flops_per_sample(TINY, CHUNK, NUM_CONTEXT)
    num_tokens = NUM_CONTEXT + 1 + CHUNK
    # Each token passes only through its own stream's weights (about half of a block's), and a
    # third of those are adaLN modulation applied once per sample, so ~1/3 of 2 * params * tokens.
    ratio = flops / (2 * count_params(tiny_params) * num_tokens)
    assert 0.25 < ratio < 1.0, ratio

    # XLA's own count adds elementwise work (norms, GELU, softmax) on top of the matmuls.
    compiled = jax.jit(lambda p, x: MMDiT(TINY).apply({"params": p}, **x)).lower(
        tiny_params, inputs).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    if not cost or "flops" not in cost:
        pytest.skip("backend reports no cost analysis")
    assert 0.95 < cost["flops"] / (BATCH * flops) < 1.25


def test_unknown_preset_suggests_a_name():
    with pytest.raises(KeyError, match="psi0"):
        get_model_preset("psi")


def test_padded_joint_attention_equals_unpadded():
    # The padding cuDNN needs (odd lengths, as with 30 actions + 64 context + 1 proprio token)
    # must not change the result: padded keys are masked, padded queries dropped.
    from psi0_jax.system1.mmdit import joint_attention

    keys_rng = jax.random.split(jax.random.key(0), 3)
    q = jax.random.normal(keys_rng[0], (2, 31, 4, 16))
    k = jax.random.normal(keys_rng[1], (2, 95, 4, 16))
    v = jax.random.normal(keys_rng[2], (2, 95, 4, 16))
    mask = jnp.arange(95)[None, :] < jnp.array([[95], [70]])
    plain = joint_attention(q, k, v, mask, "xla", pad_multiple=1)
    padded = joint_attention(q, k, v, mask, "xla", pad_multiple=8)
    assert padded.shape == plain.shape == (2, 31, 4, 16)
    np.testing.assert_allclose(np.asarray(padded), np.asarray(plain), rtol=1e-5, atol=1e-6)


# ------------------------------------------------------------------ scanned blocks (scan_layers)
@functools.cache
def unrolled_and_scanned(depth):
    """(unrolled config, scanned config, perturbed unrolled params, the same stacked)."""
    unrolled = dataclasses.replace(TINY, depth=depth)
    scanned = dataclasses.replace(unrolled, scan_layers=True)
    params = perturb(init_params(unrolled, jax.random.key(0), CHUNK, NUM_CONTEXT))
    return unrolled, scanned, params, stack_block_params(params, depth)


@pytest.mark.parametrize("depth", [2, 3])
def test_scanned_blocks_compute_the_unrolled_velocity(depth, inputs):
    unrolled, scanned, params, stacked = unrolled_and_scanned(depth)
    assert not bool(inputs["context_mask"].all())  # some context tokens are padding
    expected = np.asarray(jitted_apply(unrolled)(params, inputs))
    got = np.asarray(jitted_apply(scanned)(stacked, inputs))
    assert np.abs(expected).max() > 1e-3
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("depth", [2, 3])
def test_stack_and_unstack_block_params_are_inverse(depth):
    _, scanned, params, stacked = unrolled_and_scanned(depth)
    round_trip = unstack_block_params(stacked, depth)
    assert jax.tree_util.tree_structure(round_trip) == jax.tree_util.tree_structure(params)
    for a, b in zip(jax.tree_util.tree_leaves(round_trip), jax.tree_util.tree_leaves(params),
                    strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

    # A fresh scanned init has the converted layout: one stacked block plus the last one.
    fresh = init_params(scanned, jax.random.key(0), CHUNK, NUM_CONTEXT)
    assert set(fresh) == {"blocks", f"block_{depth - 1}", "flow_time_embed", "context_in",
                          "proprio_in", "action_in", "final_layer"}
    assert jax.tree_util.tree_structure(fresh) == jax.tree_util.tree_structure(stacked)
    stacked_leaves = jax.tree_util.tree_leaves(fresh["blocks"])
    assert stacked_leaves and all(leaf.shape[0] == depth - 1 for leaf in stacked_leaves)
    assert jax.tree.map(lambda x: x.shape[1:], fresh["blocks"]["block"]) == jax.tree.map(
        lambda x: x.shape, params["block_0"])
    # The stacked layers were drawn from split keys, not as copies of one layer.
    if depth > 2:
        kernel = np.asarray(fresh["blocks"]["block"]["action"]["query_key_value"]["kernel"])
        assert not np.array_equal(kernel[0], kernel[1])

    assert count_params(fresh) == count_params(params) == count_params(stacked)
    # FLOPs depend on the config's shape only, not on how the weights are laid out.
    assert forward_flops_per_sample(scanned, CHUNK, NUM_CONTEXT) == forward_flops_per_sample(
        dataclasses.replace(scanned, scan_layers=False), CHUNK, NUM_CONTEXT)


@pytest.mark.parametrize(("depth", "remat", "unroll_stacked", "training_rtc"),
                         [(3, False, False, False),
                          # Remat, unrolled stacks and per-token time compile the same scan
                          # again; the plain case keeps the check in the fast suite.
                          pytest.param(3, True, False, False, marks=pytest.mark.slow),
                          pytest.param(3, False, True, False, marks=pytest.mark.slow),
                          pytest.param(3, True, False, True, marks=pytest.mark.slow)])
def test_scanned_blocks_give_the_unrolled_gradients(depth, remat, unroll_stacked, training_rtc):
    # unroll_stacked: the same stacked weights, run unrolled inside the loss; its gradient must
    # come back stacked, as the optimizer holds them. training_rtc: per-token time through
    # the scan and its remat.
    unrolled, scanned, params, stacked = unrolled_and_scanned(depth)
    scanned = dataclasses.replace(scanned, remat=remat, unroll_stacked=unroll_stacked)
    keys = jax.random.split(jax.random.key(7), 3)
    inputs = make_inputs(TINY, seed=3)
    batch = {"context_tokens": inputs["context_tokens"], "context_mask": inputs["context_mask"],
             "proprio": inputs["proprio"],
             "actions": jax.random.normal(keys[0], (BATCH, CHUNK, TINY.action_dim)),
             # A narrow layout in one row, so padded action dims are in play too.
             "action_mask": jnp.arange(TINY.action_dim)[None, :] < jnp.array(
                 [[30], [TINY.action_dim]])}

    def grads(config, p):
        expert = ActionExpert(config, FlowConfig(training_rtc=training_rtc, rtc_max_delay=8))
        return jax.jit(jax.grad(lambda q: expert.loss(q, batch, keys[1])[0]))(p)

    expected = stack_block_params(grads(unrolled, params), depth)
    got = grads(scanned, stacked)
    assert jax.tree_util.tree_structure(got) == jax.tree_util.tree_structure(expected)
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(got),
                            jax.tree_util.tree_leaves(expected), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5,
                                   err_msg=jax.tree_util.keystr(path))
    assert max(float(jnp.abs(g).max()) for g in jax.tree_util.tree_leaves(got["blocks"])) > 1e-4


def test_scan_layers_needs_two_blocks():
    config = dataclasses.replace(TINY, depth=1, scan_layers=True)
    with pytest.raises(ConfigError, match="model.scan_layers"):
        config.validate()
    with pytest.raises(ConfigError, match="model.scan_layers"):
        init_params(config, jax.random.key(0), CHUNK, NUM_CONTEXT)
    dataclasses.replace(config, scan_layers=False).validate()  # one unrolled block is fine


def test_unroll_stacked_needs_stacked_weights():
    with pytest.raises(ConfigError, match="model.unroll_stacked"):
        dataclasses.replace(TINY, unroll_stacked=True).validate()
    dataclasses.replace(TINY, depth=2, scan_layers=True, unroll_stacked=True).validate()


# ------------------------------------------------------------------ paired streams (sampling)
@functools.cache
def paired_apply(config):
    model = MMDiT(config)
    return jax.jit(lambda params, inputs: model.apply({"params": params}, **inputs,
                                                      paired_streams=True))


# Chunk 16 is longer than the 9 context tokens (context padded), chunk 4 shorter (actions padded).
@pytest.mark.parametrize("chunk_len", [16, 4])
def test_paired_streams_compute_the_unrolled_velocity(chunk_len):
    config = dataclasses.replace(TINY, depth=3)
    params = perturb(init_params(config, jax.random.key(0), CHUNK, NUM_CONTEXT))
    paired = pair_stream_params(params, config.depth)
    assert set(paired["block_0"]) == {"streams"} and set(paired["block_2"]) == {"context", "action"}
    inputs = make_inputs(config, chunk_len=chunk_len, seed=4)
    expected = np.asarray(jitted_apply(config)(params, inputs))
    got = np.asarray(paired_apply(config)(paired, inputs))
    assert np.abs(expected).max() > 1e-3
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)

    round_trip = unpair_stream_params(paired, config.depth)
    assert jax.tree_util.tree_structure(round_trip) == jax.tree_util.tree_structure(params)
    for a, b in zip(jax.tree_util.tree_leaves(round_trip), jax.tree_util.tree_leaves(params),
                    strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_paired_streams_refuse_unconverted_params(tiny_params, inputs):
    with pytest.raises(ConfigError, match="pair_stream_params"):
        MMDiT(TINY).apply({"params": tiny_params}, **inputs, paired_streams=True)
    with pytest.raises(KeyError, match="block_0 .. block_2"):
        pair_stream_params(tiny_params, depth=3)


# ------------------------------------------------------------------ per-token flow time
def _prefix_time(flow_time, prefix_len, chunk_len=CHUNK):
    """tau = 1 on each example's first prefix_len action tokens, its own tau elsewhere."""
    clean = jnp.arange(chunk_len)[None, :] < jnp.asarray(prefix_len)[:, None]
    return jnp.where(clean, 1.0, flow_time[:, None])


def _per_token(inputs):
    """The same inputs with the per-example time repeated for every action token."""
    chunk_len = inputs["noisy_actions"].shape[1]
    return {**inputs, "flow_time": jnp.broadcast_to(inputs["flow_time"][:, None],
                                                    (BATCH, chunk_len))}


@functools.cache
def jitted_table(config):
    model = MMDiT(config)
    return jax.jit(lambda params, flow_time: model.apply(
        {"params": params}, None, None, None, None, flow_time, modulations_only=True))


@functools.cache
def jitted_apply_given(config):
    model = MMDiT(config)
    return jax.jit(lambda params, inputs, modulations: model.apply(
        {"params": params}, **inputs, modulations=modulations))


def test_per_token_time_of_equal_entries_is_the_per_example_velocity(perturbed_params, inputs,
                                                                     perturbed_output):
    got = np.asarray(jitted_apply(TINY)(perturbed_params, _per_token(inputs)))
    np.testing.assert_allclose(got, perturbed_output, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("chunk_len", [pytest.param(16, marks=pytest.mark.slow), 4])
def test_per_token_time_through_scanned_and_paired_blocks(chunk_len):
    """Scanned blocks and paired streams (actions padded to the context, or the context to
    them) take per-token time too, and agree with the unrolled blocks on it."""
    unrolled, scanned, params, stacked = unrolled_and_scanned(2)
    inputs = make_inputs(unrolled, chunk_len=chunk_len, seed=5)
    equal = _per_token(inputs)
    prefixed = {**inputs, "flow_time": _prefix_time(inputs["flow_time"], [2, 0], chunk_len)}
    expected = np.asarray(jitted_apply(unrolled)(params, inputs))
    paired = pair_stream_params(params, unrolled.depth)
    for per_token, reference in ((equal, expected), (prefixed, None)):
        unrolled_out = np.asarray(jitted_apply(unrolled)(params, per_token))
        if reference is not None:
            np.testing.assert_allclose(unrolled_out, reference, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(np.asarray(jitted_apply(scanned)(stacked, per_token)),
                                   unrolled_out, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(np.asarray(paired_apply(unrolled)(paired, per_token)),
                                   unrolled_out, rtol=1e-5, atol=1e-5)


def test_per_token_time_modulates_each_action_token_by_its_own_time(perturbed_params, inputs,
                                                                    perturbed_output):
    """A clean prefix (tau = 1 on the first tokens) gives the network of per-token
    modulations built from the rows of the example's tau and of 1: every action token is
    modulated by its own time, the context by the free tokens' (the last token's)."""
    prefix_len = jnp.array([3, 0])
    time = _prefix_time(inputs["flow_time"], prefix_len)
    got = np.asarray(jitted_apply(TINY)(perturbed_params, {**inputs, "flow_time": time}))
    table = jitted_table(TINY)
    modulations = token_modulations(table(perturbed_params, inputs["flow_time"]),
                                    table(perturbed_params, jnp.ones((1,))), time >= 1.0)
    assert modulations["block_0"][1].shape == (BATCH, CHUNK, 6 * TINY.width)
    assert modulations["block_0"][0].shape == (BATCH, 6 * TINY.width)
    assert modulations["final"].shape == (BATCH, CHUNK, 2 * TINY.width)
    given = np.asarray(jitted_apply_given(TINY)(perturbed_params, inputs, modulations))
    np.testing.assert_allclose(given, got, rtol=1e-5, atol=1e-6)
    # Example 1 has no prefix: the per-example velocity; example 0's has moved.
    np.testing.assert_allclose(got[1], perturbed_output[1], rtol=1e-5, atol=1e-6)
    assert not np.allclose(got[0], perturbed_output[0], atol=1e-4)

    # The scanned layout's per-token table puts the token axis behind the layer axis.
    _, scanned, _, stacked = unrolled_and_scanned(3)
    scanned_table = token_modulations(jitted_table(scanned)(stacked, inputs["flow_time"]),
                                      jitted_table(scanned)(stacked, jnp.ones((1,))),
                                      time >= 1.0)
    assert scanned_table["blocks"][1].shape == (BATCH, 2, CHUNK, 6 * TINY.width)
    direct = jitted_apply(scanned)(stacked, {**inputs, "flow_time": time})
    np.testing.assert_allclose(np.asarray(jitted_apply_given(scanned)(stacked, inputs,
                                                                      scanned_table)),
                               np.asarray(direct), rtol=1e-5, atol=1e-5)


def test_flow_time_of_another_shape_names_the_input(perturbed_params, inputs):
    bad = {**inputs, "flow_time": jnp.zeros((BATCH, CHUNK + 1))}
    with pytest.raises(ValueError, match="flow_time.*per action token"):
        MMDiT(TINY).apply({"params": perturbed_params}, **bad)
    with pytest.raises(ValueError, match="modulations_only takes one flow time per table row"):
        jitted_table(TINY)(perturbed_params, jnp.zeros((3, CHUNK)))


def test_forward_flops_with_per_token_time(tiny_params, inputs):
    """The time MLP and the action stream's and final layer's modulations run per token."""
    width, depth = TINY.width, TINY.depth
    per_example = forward_flops_per_sample(TINY, CHUNK, NUM_CONTEXT)
    per_token = forward_flops_per_sample(TINY, CHUNK, NUM_CONTEXT, per_token_time=True)
    once = 2 * (TINY.time_embed_dim * width + width * width + depth * width * 6 * width
                + width * 2 * width)
    assert per_token - per_example == (CHUNK - 1) * once
    compiled = jax.jit(lambda p, x: MMDiT(TINY).apply({"params": p}, **x)).lower(
        tiny_params, _per_token(inputs)).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    if not cost or "flops" not in cost:
        pytest.skip("backend reports no cost analysis")
    assert 0.95 < cost["flops"] / (BATCH * per_token) < 1.25
