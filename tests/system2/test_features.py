"""The jittable System-2 interface: the stand-ins give exactly their host classes' tokens, the
Qwen3-VL source gives the reference's hidden states through one jit per bucket, and the config
selects the source."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psi0_jax.configs.base import ConfigError
from psi0_jax.configs.system2 import SYSTEM2_SOURCES, System2Config
from psi0_jax.system2 import sources
from psi0_jax.system2.features import (
    ConcatFeatures,
    SceneTokenFeatures,
    System2Features,
    TextTokenFeatures,
    pad_to_bucket,
)
from psi0_jax.system2.qwen3_vl import model, positions, processing
from psi0_jax.system2.qwen3_vl_features import Qwen3VLFeatures, image_run_positions, patchify_batch
from psi0_jax.system2.scene_features import SceneProjection
from psi0_jax.system2.text_features import TextProjectionFeatures

FIXTURE = Path(__file__).parent / "fixtures" / "qwen3_vl_tiny"
TEXTS = ["Pick up the red cube.", "", "wave with the left hand and then the right hand please now"]


def blank(batch, hw=(64, 64)):
    return jnp.zeros((batch, *hw, 3), jnp.uint8)


def test_pad_to_bucket():
    ids = pad_to_bucket([[1, 2, 3], [4]], (2, 4, 8), pad_id=0)
    np.testing.assert_array_equal(ids, [[1, 2, 3, 0], [4, 0, 0, 0]])
    with pytest.raises(ValueError, match="'text_buckets'.*5 tokens.*largest bucket 4"):
        pad_to_bucket([[1] * 5], (2, 4), pad_id=0)


def test_text_tokens_equal_the_host_stand_in():
    host = TextProjectionFeatures(num_tokens=6, feature_dim=16, seed=3)
    source = TextTokenFeatures(host, TEXTS)
    assert isinstance(source, System2Features)
    params = source.init_params()
    ids = source.tokenize(TEXTS)
    tokens, mask = jax.jit(source.encode)(params, blank(3), jnp.asarray(ids))
    assert tokens.shape == (3, 6, 16) and mask.shape == (3, 6)
    for row, text in enumerate(TEXTS):  # empty text and truncation to num_tokens included
        want = host(text)
        np.testing.assert_array_equal(np.asarray(tokens[row]), want.tokens)
        np.testing.assert_array_equal(np.asarray(mask[row]), want.mask)
    with pytest.raises(KeyError, match="fixed vocabulary"):
        source.tokenize(["open the drawer"])


def test_scene_token_and_concat_follow_the_loader_layout():
    host = TextProjectionFeatures(num_tokens=4, feature_dim=8)
    projection = SceneProjection(scene_dim=3, feature_dim=8, seed=0)
    both = ConcatFeatures([TextTokenFeatures(host, TEXTS), SceneTokenFeatures(projection)])
    assert both.num_tokens == 5 and both.name == "text_projection+scene_projection"
    scene = np.random.default_rng(0).standard_normal((2, 3)).astype(np.float32)
    tokens, mask = both.encode(both.init_params(), blank(2), jnp.asarray(both.tokenize(TEXTS[:2])),
                               jnp.asarray(scene))
    np.testing.assert_array_equal(np.asarray(tokens[:, :4]), np.stack([host(t).tokens for t in TEXTS[:2]]))
    np.testing.assert_allclose(np.asarray(tokens[:, 4]), projection(scene), rtol=1e-6, atol=1e-6)
    assert bool(mask[:, 4].all())
    with pytest.raises(ValueError, match="needs scene"):
        SceneTokenFeatures(projection).encode({"matrix": projection.matrix}, blank(1), None)


@pytest.fixture(scope="module")
def tiny():
    source = Qwen3VLFeatures.from_preset("tiny", text_buckets=(48, 64), feature_dim=24)
    return source, source.init_params()


def test_qwen_patches_and_positions_match_the_host_processor(tiny):
    source, _ = tiny
    image = np.random.default_rng(1).integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
    patches = np.asarray(source.pixel_patches(jnp.asarray(image)))
    for row in range(2):
        want = processing.preprocess_image(image[row], source.image_config).pixel_values
        np.testing.assert_allclose(patches[row], want, atol=1e-6)
    np.testing.assert_array_equal(
        np.asarray(patchify_batch(jnp.asarray(image.transpose(0, 3, 1, 2).astype(np.float32)),
                                  source.image_config))[0],
        processing.patchify(image[0].transpose(2, 0, 1).astype(np.float32), source.image_config))
    ids = source.tokenize(TEXTS[:2])
    got = np.asarray(image_run_positions(jnp.asarray(ids), source.model_config.image_token_id,
                                         source.merged_hw))
    mask = ids != source.pad_id
    want, _ = positions.mrope_position_ids(ids, source.model_config.image_token_id,
                                           np.array([source.grid_thw] * 2), 2, mask)
    np.testing.assert_array_equal(got[:, mask], want[:, mask])


def test_qwen_tiny_shapes_buckets_and_one_compile_per_bucket(tiny):
    source, params = tiny
    assert isinstance(source, System2Features)
    short, long = source.tokenize(["pick"]), source.tokenize(["wave with the left hand now"])
    assert short.shape == (1, 48) and long.shape == (1, 64)
    out = source.jit_encode(params, blank(1), jnp.asarray(short))
    assert out.tokens.shape == (1, 64, 24) and out.mask.shape == (1, 64)
    real = int((short != source.pad_id).sum())
    assert int(out.mask.sum()) == real and not np.asarray(out.tokens[0, real:]).any()
    assert np.isfinite(np.asarray(out.tokens)).all()
    source.jit_encode(params, blank(1, (64, 64)) + 7, jnp.asarray(source.tokenize(["place"])))
    source.jit_encode(params, blank(1), jnp.asarray(long))
    assert source.jit_encode._cache_size() == 2  # new pixels and words reuse the bucket's program
    with pytest.raises(ValueError, match=r"images must be \[B, 64, 64, 3\]"):
        source.encode(params, blank(1, (32, 64)), jnp.asarray(short))
    with pytest.raises(ValueError, match="system2.text_buckets"):
        source.tokenize(["x" * 80])
    with pytest.raises(ValueError, match="system2.layer"):
        Qwen3VLFeatures.from_preset("tiny", layer=2)


def test_qwen_layer_tap_sees_the_image(tiny):
    source, params = tiny
    tapped = Qwen3VLFeatures.from_preset("tiny", text_buckets=(48, 64), layer=0, feature_dim=0)
    ids = jnp.asarray(tapped.tokenize(["pick up the red cube"]))
    image = jnp.asarray(np.random.default_rng(2).integers(0, 256, (1, 64, 64, 3), dtype=np.uint8))
    params = {"model": params["model"], "projection": None}
    a = tapped.jit_encode(params, image, ids)
    b = tapped.jit_encode(params, 255 - image, ids)
    assert a.tokens.shape[-1] == tapped.model_config.text.hidden_size  # no projection
    real = np.asarray(a.mask[0])
    rms = np.sqrt(np.mean(np.asarray(a.tokens[0, real]) ** 2, -1))
    np.testing.assert_allclose(rms, 1.0, rtol=1e-2)  # a tapped stream is RMS-normalised
    after_image = int(np.flatnonzero(np.asarray(ids[0]) == tapped.model_config.vision_end_token_id)[0])
    assert not np.allclose(a.tokens[0, after_image], b.tokens[0, after_image], atol=1e-4)


def test_qwen_from_dir_gives_the_reference_hidden_states():
    """The parity fixture through the jittable interface: same hidden states as transformers."""
    reference = dict(np.load(FIXTURE / "reference.npz"))
    source = Qwen3VLFeatures.from_dir(FIXTURE, image_hw=reference["image"].shape[:2],
                                      text_buckets=(40,))
    params = source.init_params()
    params["model"] = jax.tree.map(lambda x: x.astype(jnp.float32), params["model"])
    ids = source.tokenize(["pick up the red cube"])
    length = reference["input_ids"].shape[1]
    np.testing.assert_array_equal(ids[0, :length], reference["input_ids"][0])
    out = source.jit_encode(params, jnp.asarray(reference["image"][None]), jnp.asarray(ids))
    diff = np.max(np.abs(np.asarray(out.tokens[0, :length]) - reference["hidden_states"][0]))
    assert diff < 1e-4, diff
    assert int(out.mask.sum()) == length


def test_config_selects_the_source():
    assert tuple(sources.BUILDERS) == SYSTEM2_SOURCES
    text = sources.make_system2(System2Config(num_tokens=4, feature_dim=8), TEXTS)
    assert isinstance(text, TextTokenFeatures) and text.num_tokens == 4
    vlm = sources.make_system2(System2Config(source="qwen3_vl", feature_dim=16, layer=1))
    assert isinstance(vlm, Qwen3VLFeatures) and vlm.feature_dim == 16 and vlm.layer == 1
    assert vlm.num_tokens == 128
    with pytest.raises(ConfigError, match="did you mean 'qwen3_vl'"):
        sources.make_system2(System2Config(source="qwen3vl"))
    with pytest.raises(ConfigError, match="system2.text_buckets"):
        System2Config(text_buckets=(64, 32)).validate()


def test_apply_processed_agrees_with_encode_on_tiny(tiny):
    source, params = tiny
    full = Qwen3VLFeatures.from_preset("tiny", text_buckets=(48, 64), feature_dim=0)
    image = np.random.default_rng(3).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    processor = processing.Qwen3VLProcessor(full.tokenizer, full.image_config, full.chat_template,
                                            full.model_config)
    inputs = processor("pick up the red cube", image)
    want = model.apply_processed(params["model"], full.model_config, inputs, return_logits=False)
    out = full.encode({"model": params["model"], "projection": None}, jnp.asarray(image[None]),
                      jnp.asarray(full.tokenize(["pick up the red cube"])))
    length = inputs["input_ids"].shape[1]
    np.testing.assert_allclose(np.asarray(out.tokens[0, :length]), np.asarray(want.hidden_states[0]),
                               atol=1e-5)
