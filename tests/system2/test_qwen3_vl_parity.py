"""The port against transformers: a tiny random Qwen3-VL saved by transformers 5.23 (fixture
written by experiments/qwen3_vl_parity.py) is loaded by our loader, fed through our processor
and forward pass, and compared with the reference outputs stored beside it."""

from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from psi0_jax.system2.qwen3_vl import model, positions, processing, weights

FIXTURE = Path(__file__).parent / "fixtures" / "qwen3_vl_tiny"
INSTRUCTION = "pick up the red cube"  # as in experiments/qwen3_vl_parity.py
TOLERANCE = 1e-4  # float32 on both sides; measured max abs diffs are ~1e-6


@pytest.fixture(scope="module")
def reference():
    return dict(np.load(FIXTURE / "reference.npz"))


@pytest.fixture(scope="module")
def loaded():
    return weights.load_params(FIXTURE, dtype=jnp.float32)


@pytest.fixture(scope="module")
def ours(loaded, reference):
    config, params = loaded
    processor = processing.Qwen3VLProcessor.from_dir(FIXTURE, config)
    inputs = processor(INSTRUCTION, reference["image"])
    out = model.apply_processed(params, config, inputs)
    return processor, inputs, out


def test_preprocessing_matches(reference, ours):
    processor, inputs, _ = ours
    assert processor.prompt(INSTRUCTION) == str(reference["prompt"])
    np.testing.assert_array_equal(inputs["input_ids"], reference["input_ids"])
    assert inputs["grid_thw"] == tuple(reference["image_grid_thw"][0])
    np.testing.assert_allclose(inputs["pixel_values"][0], reference["pixel_values"], atol=1e-5, rtol=0)
    np.testing.assert_array_equal(inputs["position_ids"], reference["position_ids"])
    _, deltas = positions.mrope_position_ids(inputs["input_ids"], processor.model_config.image_token_id,
                                             reference["image_grid_thw"], 2)
    np.testing.assert_array_equal(deltas, reference["rope_deltas"].reshape(-1))


def test_forward_matches(reference, ours):
    _, _, out = ours
    pairs = {
        "image_embeds": (out.image_embeds[0], reference["image_embeds"]),
        "deepstack_embeds": (out.deepstack_embeds[:, 0], reference["deepstack_embeds"]),
        "hidden_states": (out.hidden_states, reference["hidden_states"]),
        "logits": (out.logits, reference["logits"]),
    }
    for name, (got, want) in pairs.items():
        diff = float(np.max(np.abs(np.asarray(got) - want)))
        assert diff < TOLERANCE, f"{name}: max abs diff {diff:.2e}"
