"""MM-DiT with 3D relative rotary attention (`model.rope_3d`): the velocity depends on the
hand-to-point offsets only (a common translation of every position changes nothing), a scene
point's position matters, every execution path (unrolled, scanned, paired streams, per-token
time, hoisted modulations) computes the same function, and the inputs and config are checked."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psi0_jax.configs.base import ConfigError
from psi0_jax.configs.registry import get_train_config
from psi0_jax.configs.system1 import FlowConfig
from psi0_jax.system1.action_expert import ActionExpert
from psi0_jax.system1.mmdit import (
    MMDiT,
    get_model_preset,
    init_params,
    pair_stream_params,
    stack_block_params,
)
from tests.system1.params import assert_remat_keeps_the_gradients, perturb

TINY = get_model_preset("tiny")  # head dim 16: 12 dims for the 3D positions, 4 for the index
ROPE_3D = dataclasses.replace(TINY, rope_3d=True, depth=3)
BATCH, NUM_CONTEXT, NUM_WORDS, CHUNK = 2, 7, 2, 6
SHIFT = np.asarray([0.9, -1.7, 2.3], np.float32)


@pytest.fixture(scope="module")
def params():
    return perturb(init_params(ROPE_3D, jax.random.key(0), CHUNK, NUM_CONTEXT), scale=0.1)


def make_inputs(seed=0):
    rng = np.random.default_rng(seed)
    mask = np.ones((BATCH, NUM_CONTEXT), bool)
    mask[1, -1] = False  # a padded point
    positions = rng.uniform(-1.0, 1.0, size=(BATCH, NUM_CONTEXT, 3)).astype(np.float32)
    positions[:, :NUM_WORDS] = 0.0  # the instruction's words, as points3d places them
    return {
        "context_tokens": rng.normal(size=(BATCH, NUM_CONTEXT, TINY.context_dim)).astype(
            np.float32),
        "context_mask": mask,
        "proprio": rng.normal(size=(BATCH, TINY.proprio_dim)).astype(np.float32),
        "noisy_actions": rng.normal(size=(BATCH, CHUNK, TINY.action_dim)).astype(np.float32),
        "flow_time": np.asarray([0.3, 0.8], np.float32),
        "context_positions": positions,
        "hand_positions": rng.uniform(-0.5, 0.5, size=(BATCH, 2, 3)).astype(np.float32),
    }


def translated(inputs, shift=SHIFT, hands=True):
    """Every 3D position moved by `shift`: the context's (the zeros of the words included),
    the proprio token's (at the origin by default) and, with `hands`, both hands'."""
    out = {**inputs, "context_positions": inputs["context_positions"] + shift,
           "proprio_position": np.broadcast_to(
               inputs.get("proprio_position", np.zeros((BATCH, 3), np.float32)) + shift,
               (BATCH, 3))}
    if hands:
        out["hand_positions"] = inputs["hand_positions"] + shift
    return out


@functools.cache
def jitted_apply(config, paired=False):
    model = MMDiT(config)
    return jax.jit(lambda p, inputs: model.apply({"params": p}, **inputs, paired_streams=paired))


@functools.cache
def jitted_table(config):
    model = MMDiT(config)
    return jax.jit(lambda p, times: model.apply({"params": p}, None, None, None, None, times,
                                                modulations_only=True))


def prefix_time(inputs, prefix_len=2):
    """Per-token time: a clean prefix at tau 1, the rest at the example's tau."""
    tau = inputs["flow_time"][:, None]
    return np.where(np.arange(CHUNK)[None] < prefix_len, 1.0, tau).astype(np.float32)


def variants(params):
    """(name, apply(inputs)) for every path the model runs: all compute the same function."""
    unrolled = functools.partial(jitted_apply(ROPE_3D), params)
    scanned_config = dataclasses.replace(ROPE_3D, scan_layers=True)
    scanned = functools.partial(jitted_apply(scanned_config),
                                stack_block_params(params, ROPE_3D.depth))
    paired = functools.partial(jitted_apply(ROPE_3D, paired=True),
                               pair_stream_params(params, ROPE_3D.depth))

    def hoisted(inputs):
        table = jitted_table(ROPE_3D)(params, jnp.asarray(inputs["flow_time"]))
        return jitted_apply(ROPE_3D)(params, {**inputs, "modulations": table})

    return {"unrolled": unrolled, "scanned": scanned, "paired": paired, "hoisted": hoisted}


@pytest.mark.parametrize("per_token", [False, True])
def test_a_common_translation_leaves_the_velocity_unchanged(params, per_token):
    inputs = make_inputs()
    if per_token:
        inputs["flow_time"] = prefix_time(inputs)
    paths = variants(params)
    if per_token:
        del paths["hoisted"]  # the per-example table; per-token rows are tested elsewhere
    reference = np.asarray(paths["unrolled"](inputs))
    assert np.abs(reference).max() > 0.1
    for name, apply in paths.items():
        here = np.asarray(apply(inputs))
        np.testing.assert_allclose(here, reference, atol=2e-5, err_msg=name)
        moved = np.asarray(apply(translated(inputs)))
        np.testing.assert_allclose(moved, reference, atol=5e-5, err_msg=name)
    # The check could fail: moving the scene but not the hands (the offsets change), or
    # everything but the proprio token, changes the velocity well beyond that tolerance.
    scene_only = np.asarray(paths["unrolled"](translated(inputs, hands=False)))
    assert np.abs(scene_only - reference).max() > 1e-2
    no_proprio = translated(inputs)
    del no_proprio["proprio_position"]
    assert np.abs(np.asarray(paths["unrolled"](no_proprio)) - reference).max() > 1e-2


def test_moving_one_scene_point_changes_the_velocity(params):
    inputs = make_inputs()
    apply = variants(params)["unrolled"]
    reference = np.asarray(apply(inputs))
    moved = {**inputs, "context_positions": inputs["context_positions"].copy()}
    moved["context_positions"][0, NUM_WORDS + 1] += np.asarray([0.0, 0.1, 0.0], np.float32)
    change = np.abs(np.asarray(apply(moved)) - reference)
    assert change[0].max() > 1e-3  # the example whose point moved
    assert change[1].max() == 0.0  # the other example
    # A padded token is never attended to: its position does not matter.
    hidden = {**inputs, "context_positions": inputs["context_positions"].copy()}
    hidden["context_positions"][1, -1] += 5.0
    np.testing.assert_array_equal(np.asarray(apply(hidden)), reference)
    # Moving a hand moves its offsets to every point.
    hand = {**inputs, "hand_positions": inputs["hand_positions"].copy()}
    hand["hand_positions"][1, 1, 2] += 0.1
    assert np.abs(np.asarray(apply(hand)) - reference)[1].max() > 1e-3


def test_the_hoisted_sampler_reads_the_positions(params):
    """ActionExpert.sample (hoisted modulations) takes the positions from the observation."""
    expert = ActionExpert(ROPE_3D, FlowConfig(num_sample_steps=3, max_sample_steps=4))
    inputs = make_inputs()
    observation = {k: jnp.asarray(inputs[k]) for k in (
        "context_tokens", "context_mask", "proprio", "context_positions", "hand_positions")}
    sample = jax.jit(lambda p, obs: expert.sample(p, obs, jax.random.key(3), CHUNK))
    base = np.asarray(sample(params, observation))
    assert np.isfinite(base).all()
    moved = {**observation, "hand_positions": observation["hand_positions"] + 0.2}
    assert np.abs(np.asarray(sample(params, moved)) - base).max() > 1e-3
    with pytest.raises(ValueError, match="'hand_positions'.*required with model.rope_3d"):
        expert.sample(params, {k: v for k, v in observation.items() if k != "hand_positions"},
                      jax.random.key(3), CHUNK)


def test_position_inputs_are_checked(params):
    inputs = make_inputs()
    apply = MMDiT(ROPE_3D).apply
    for name in ("context_positions", "hand_positions"):
        missing = {k: v for k, v in inputs.items() if k != name}
        with pytest.raises(ValueError, match=rf"'{name}'.*required with model\.rope_3d"):
            apply({"params": params}, **missing)
    wrong = {**inputs, "hand_positions": inputs["hand_positions"][:, :1]}
    with pytest.raises(ValueError, match=r"'hand_positions'.*expected shape \[2, 2, 3\]"):
        apply({"params": params}, **wrong)
    wrong = {**inputs, "context_positions": inputs["context_positions"][:, 1:]}
    with pytest.raises(ValueError, match=r"'context_positions'.*\[2, 7, 3\]"):
        apply({"params": params}, **wrong)


def test_without_rope_3d_positions_are_refused_and_params_are_the_same(params):
    off = dataclasses.replace(ROPE_3D, rope_3d=False)
    off_params = init_params(off, jax.random.key(0), CHUNK, NUM_CONTEXT)
    # The option adds no parameter: the same tree, shapes and draw.
    jax.tree.map(np.testing.assert_array_equal, off_params,
                 init_params(ROPE_3D, jax.random.key(0), CHUNK, NUM_CONTEXT))
    inputs = make_inputs()
    with pytest.raises(ValueError, match="'context_positions'.*model.rope_3d is off"):
        MMDiT(off).apply({"params": off_params}, **inputs)


def test_config_fields_are_checked():
    ROPE_3D.validate()
    bad = {"model.rope_3d_dims": [dataclasses.replace(ROPE_3D, rope_3d_dims=10),
                                  dataclasses.replace(ROPE_3D, rope_3d_dims=0),
                                  dataclasses.replace(ROPE_3D, rope_3d_dims=24)],
           "model.rope_3d_min_wavelength": [dataclasses.replace(ROPE_3D,
                                                                rope_3d_min_wavelength=0.0)],
           "model.rope_3d_max_wavelength": [dataclasses.replace(
               ROPE_3D, rope_3d_min_wavelength=0.5, rope_3d_max_wavelength=0.1)]}
    for field, configs in bad.items():
        for config in configs:
            with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
                config.validate()
    # Heads too narrow for the default 12 dims are fine while the option is off.
    dataclasses.replace(TINY, num_heads=8).validate()


def test_a_run_without_3d_positions_is_refused():
    base = get_train_config("posttrain_debug")
    config = dataclasses.replace(base, model=dataclasses.replace(base.model, rope_3d=True))
    assert config.data.feature_source != "points3d"
    with pytest.raises(ConfigError, match=r"model\.rope_3d.*data\.feature_source="):
        config.validate()


# Slow: two gradient programs per layout. The fast suite checks remat without rope_3d
# (test_mmdit.py) and trains a rope_3d model without remat (test_rope_3d_training.py).
@pytest.mark.slow
@pytest.mark.parametrize("scan_layers", [False, True])
def test_remat_gives_the_same_gradients(params, scan_layers):
    inputs = make_inputs()
    weights = stack_block_params(params, ROPE_3D.depth) if scan_layers else params
    assert_remat_keeps_the_gradients(
        weights, dataclasses.replace(ROPE_3D, scan_layers=scan_layers), inputs)
