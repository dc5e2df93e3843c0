"""Qwen3-VL forward shapes, positions, configs and the loader, on the `tiny` preset."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest

from psi0_jax.system2.qwen3_vl import config as qconfig
from psi0_jax.system2.qwen3_vl import model, positions, weights

TINY = qconfig.get_preset("tiny")
GRID = (1, 4, 4)  # 64 x 64 pixels -> 16 patches -> 4 visual tokens


def image_prompt(config, before=2, after=3, tokens=4):
    return np.array([[1] * before + [config.vision_start_token_id] + [config.image_token_id] * tokens
                     + [config.vision_end_token_id] + [2] * after])


@pytest.fixture(scope="module")
def tiny_params():
    return weights.init_params(TINY, jax.random.key(0))


def run(params, config, ids, pixels, grid=GRID, **kw):
    pos, _ = positions.mrope_position_ids(ids, config.image_token_id, np.array([grid] * len(ids)),
                                          config.vision.spatial_merge_size)
    return model.jit_forward(params, config, jnp.asarray(ids), jnp.asarray(pos), None,
                             None if pixels is None else jnp.asarray(pixels), grid, **kw)


def test_forward_shapes_and_deepstack(tiny_params):
    ids = np.concatenate([image_prompt(TINY)] * 2)
    pixels = np.random.default_rng(0).standard_normal((2, 16, TINY.vision.patch_dim)).astype(np.float32)
    out = run(tiny_params, TINY, ids, pixels, keep_layers=True)
    b, length = ids.shape
    width = TINY.text.hidden_size
    assert out.hidden_states.shape == (b, length, width)
    assert out.logits.shape == (b, length, TINY.text.vocab_size)
    assert out.layer_hidden_states.shape == (TINY.text.num_hidden_layers, b, length, width)
    assert out.image_embeds.shape == (b, 4, width)
    assert out.deepstack_embeds.shape == (len(TINY.vision.deepstack_visual_indexes), b, 4, width)
    assert np.isfinite(np.asarray(out.logits)).all()
    # Text before the image cannot see it (causal); the tokens after it do.
    other = run(tiny_params, TINY, ids, pixels[::-1].copy())
    np.testing.assert_allclose(out.hidden_states[0, :3], other.hidden_states[0, :3], atol=1e-6)
    assert not np.allclose(out.hidden_states[0, -1], other.hidden_states[0, -1], atol=1e-4)


def test_text_only_forward(tiny_params):
    ids = np.array([[1, 2, 3, 4]])
    out = run(tiny_params, TINY, ids, None)
    assert out.hidden_states.shape == (1, 4, TINY.text.hidden_size) and out.image_embeds is None


def test_tie_word_embeddings_uses_embedding_table(tiny_params):
    tied = dataclasses.replace(TINY, tie_word_embeddings=True)
    params = weights.init_params(tied, jax.random.key(1))
    assert "lm_head" not in params
    out = run(params, tied, np.array([[1, 2, 3]]), None)
    table = params["language_model"]["embed_tokens"]["embedding"]
    np.testing.assert_allclose(out.logits, out.hidden_states @ table.T, rtol=1e-5, atol=1e-6)


# ----------------------------------------------------------------------------- positions


def test_mrope_position_ids_hand_built():
    # Two text tokens, a 1 x 4 x 6 patch grid (2 x 3 merged tokens), two more text tokens.
    ids = np.array([[7, 7, 9, 9, 9, 9, 9, 9, 7, 7]])
    pos, delta = positions.mrope_position_ids(ids, 9, np.array([[1, 4, 6]]), 2)
    np.testing.assert_array_equal(pos[:, 0], [
        [0, 1, 2, 2, 2, 2, 2, 2, 5, 6],  # time: the image sits at one instant
        [0, 1, 2, 2, 2, 3, 3, 3, 5, 6],  # height: two rows
        [0, 1, 2, 3, 4, 2, 3, 4, 5, 6],  # width: three columns; text resumes at 2 + max(2, 3)
    ])
    assert delta.tolist() == [7 - 10]


def test_mrope_position_ids_skip_padding_and_check_counts():
    ids = np.array([[0, 0, 7, 9, 7]])
    mask = np.array([[False, False, True, True, True]])
    pos, _ = positions.mrope_position_ids(ids, 9, np.array([[1, 2, 2]]), 2, mask)
    np.testing.assert_array_equal(pos[:, 0], [[0, 0, 0, 1, 2]] * 3)
    with pytest.raises(ValueError, match="does not match grid"):
        positions.mrope_position_ids(ids, 9, np.array([[1, 4, 4]]), 2)


def test_merge_order_and_bilinear_taps():
    np.testing.assert_array_equal(positions.merge_order_coords(2, 4, 2),
                                  [[0, 0], [0, 1], [1, 0], [1, 1], [0, 2], [0, 3], [1, 2], [1, 3]])
    # A grid the size of the table picks each entry exactly, with weight one.
    index, weight = positions.bilinear_taps((1, 2, 2), 2, 1)
    np.testing.assert_array_equal(index[:, 0], [0, 1, 2, 3])
    np.testing.assert_allclose(weight.sum(1), 1.0)
    np.testing.assert_allclose(weight[:, 0], 1.0)
    # A 3-wide grid on a 2-wide table: the middle column is the mean of the two.
    index, weight = positions.bilinear_taps((1, 1, 3), 2, 1)
    assert index[1].tolist()[:2] == [0, 1] and np.allclose(weight[1][:2], 0.5)


# -------------------------------------------------------------------------------- configs


def test_rope_config_styles_read_the_same():
    new_style = qconfig.to_hf_dict(TINY)
    old_style = json.loads(json.dumps(new_style))
    rope = old_style["text_config"].pop("rope_parameters")
    old_style["text_config"]["rope_theta"] = rope.pop("rope_theta")
    old_style["text_config"]["rope_scaling"] = rope
    assert qconfig.from_hf_dict(new_style) == qconfig.from_hf_dict(old_style) == TINY


def test_config_rejects_what_it_cannot_honour():
    raw = qconfig.to_hf_dict(TINY)
    raw["text_config"]["rope_parameters"]["rope_type"] = "yarn"
    with pytest.raises(qconfig.ConfigError, match="rope_type 'yarn'"):
        qconfig.from_hf_dict(raw)
    raw = qconfig.to_hf_dict(TINY)
    raw["architectures"] = ["LlamaForCausalLM"]
    with pytest.raises(qconfig.ConfigError, match="LlamaForCausalLM"):
        qconfig.from_hf_dict(raw)
    with pytest.raises(KeyError, match="did you mean 'qwen3_vl_2b'"):
        qconfig.get_preset("qwen3_vl_2")


def test_2b_preset_shapes():
    cfg = qconfig.get_preset("qwen3_vl_2b")
    count = sum(int(np.prod(spec.shape)) for spec in weights.tensor_specs(cfg))
    assert 2.0e9 < count < 2.3e9, count  # "2B": tied head, so the 151936 x 2048 table counts once
    assert qconfig.from_hf_dict(qconfig.to_hf_dict(cfg)) == cfg


# --------------------------------------------------------------------------------- loader


def leaves_equal(a, b):
    la, lb = jax.tree.leaves_with_path(a), jax.tree.leaves_with_path(b)
    assert [p for p, _ in la] == [p for p, _ in lb]
    for (path, x), (_, y) in zip(la, lb, strict=True):
        np.testing.assert_array_equal(np.asarray(x, np.float32), np.asarray(y, np.float32), err_msg=str(path))


@pytest.mark.parametrize("shards", [1, 3])
def test_loader_round_trip(tmp_path, tiny_params, shards):
    weights.save_params(tmp_path, TINY, tiny_params, shard_count=shards)
    assert (tmp_path / weights.INDEX_FILE).is_file() == (shards > 1)
    config, loaded = weights.load_params(tmp_path)
    assert config == TINY
    leaves_equal(tiny_params, loaded)


def test_loader_reads_bfloat16_and_ties(tmp_path):
    tied = dataclasses.replace(TINY, tie_word_embeddings=True)
    params = weights.init_params(tied, jax.random.key(2))
    weights.save_params(tmp_path, tied, params, convert=lambda a: a.astype(ml_dtypes.bfloat16))
    config, loaded = weights.load_params(tmp_path)
    assert config.tie_word_embeddings and "lm_head" not in loaded
    assert loaded["language_model"]["embed_tokens"]["embedding"].dtype == jnp.bfloat16
    leaves_equal(jax.tree.map(lambda a: a.astype(jnp.bfloat16), params), loaded)


def test_loader_names_missing_and_misshaped_tensors(tmp_path, tiny_params):
    from safetensors.numpy import load_file, save_file

    weights.save_params(tmp_path, TINY, tiny_params)
    file = tmp_path / weights.SINGLE_FILE
    tensors = load_file(file)
    name = "model.language_model.layers.1.self_attn.k_norm.weight"
    save_file({k: v for k, v in tensors.items() if k != name}, str(file))
    with pytest.raises(weights.WeightsError, match=name.replace(".", r"\.")):
        weights.load_params(tmp_path)
    tensors[name] = np.ones(3, np.float32)
    save_file(tensors, str(file))
    with pytest.raises(weights.WeightsError, match=r"k_norm\.weight has shape \(3,\), expected \(8,\)"):
        weights.load_params(tmp_path)


def test_loader_names_a_missing_shard(tmp_path, tiny_params):
    weights.save_params(tmp_path, TINY, tiny_params, shard_count=2)
    (tmp_path / "model-00002-of-00002.safetensors").unlink()
    with pytest.raises(weights.WeightsError, match="model-00002-of-00002"):
        weights.load_params(tmp_path)


def test_untied_checkpoint_without_lm_head_is_an_error(tmp_path, tiny_params):
    from safetensors.numpy import load_file, save_file

    weights.save_params(tmp_path, TINY, tiny_params)
    tensors = load_file(tmp_path / weights.SINGLE_FILE)
    del tensors["lm_head.weight"]
    save_file(tensors, str(tmp_path / weights.SINGLE_FILE))
    with pytest.raises(weights.WeightsError, match="lm_head.weight"):
        weights.load_params(tmp_path)
