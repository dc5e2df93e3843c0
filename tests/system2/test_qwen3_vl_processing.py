"""Preprocessing: smart_resize and patch order on hand-computed cases, the chat template, and a
processor over a BPE tokenizer trained here and saved in the Hugging Face layout."""

import dataclasses
import json

import jax
import numpy as np
import pytest
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

from psi0_jax.system2.qwen3_vl import config as qconfig
from psi0_jax.system2.qwen3_vl import model, processing, weights

SPECIAL = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>",
           "<|image_pad|>", "<|video_pad|>"]


@pytest.mark.parametrize(("size", "bounds", "expected"), [
    ((64, 96), (1024, 262_144), (64, 96)),  # already on the grid
    ((240, 320), (65_536, 16_777_216), (256, 320)),  # the G1 camera: 7.5 rounds to 8 rows of 32
    ((50, 80), (65_536, 16_777_216), (224, 352)),  # below min_pixels: scaled up, ceil
    ((1000, 2000), (65_536, 262_144), (352, 704)),  # above max_pixels: scaled down, floor
])
def test_smart_resize_hand_cases(size, bounds, expected):
    # Expected values computed by hand and checked against transformers 5.23's smart_resize.
    assert processing.smart_resize(*size, 32, *bounds) == expected


def test_smart_resize_rejects_bad_images():
    with pytest.raises(ValueError, match="zero size"):
        processing.smart_resize(0, 10, 32, 1, 10**6)
    with pytest.raises(ValueError, match="aspect ratio"):
        processing.smart_resize(1, 500, 32, 1, 10**6)


def test_patch_order_merge_blocks_then_channels_frames():
    config = processing.ImageProcessorConfig(patch_size=1, merge_size=2, temporal_patch_size=2)
    image = np.arange(8, dtype=np.float32).reshape(1, 2, 4)  # one channel, 2 rows x 4 columns
    np.testing.assert_array_equal(processing.patchify(image, config)[:, 0],
                                  [0, 1, 4, 5, 2, 3, 6, 7])  # 2x2 block (0, 0), then block (0, 1)
    two_channels = np.stack([image[0], 100 + image[0]])
    # Inside a patch: channel-major, then the duplicated frames.
    np.testing.assert_array_equal(processing.patchify(two_channels, config)[1], [1, 1, 101, 101])


def test_preprocess_normalises_and_counts_patches():
    config = processing.ImageProcessorConfig(min_pixels=1024, max_pixels=262_144, image_mean=(0.5, 0.25, 0.0),
                                             image_std=(0.5, 0.25, 1.0))
    image = np.full((64, 96, 3), 255, np.uint8)
    out = processing.preprocess_image(image, config)
    assert out.grid_thw == (1, 4, 6) and out.pixel_values.shape == (24, 3 * 2 * 16 * 16)
    per_channel = out.pixel_values[0].reshape(3, -1)
    np.testing.assert_allclose(per_channel.mean(1), [1.0, 3.0, 1.0], rtol=1e-6)
    resized = processing.preprocess_image(np.zeros((50, 100, 3), np.uint8), config)
    assert resized.resized_hw == (64, 96) and resized.grid_thw == (1, 4, 6)
    # Python's round, as the reference: 80 / 32 = 2.5 rounds to even (64), not up (96).
    assert processing.preprocess_image(np.zeros((50, 80, 3), np.uint8), config).resized_hw == (64, 64)
    with pytest.raises(ValueError, match="zero size"):
        processing.preprocess_image(np.zeros((0, 5, 3), np.uint8), config)


def test_default_chat_template():
    text = processing.render_chat(processing.DEFAULT_CHAT_TEMPLATE, processing.instruction_messages("wave"))
    assert text == ("<|im_start|>user\n<|vision_start|><|image_pad|><|vision_end|>wave<|im_end|>\n"
                    "<|im_start|>assistant\n")


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    """A tiny model directory in the Hugging Face layout with a tokenizer trained on the spot."""
    directory = tmp_path_factory.mktemp("tiny_qwen3_vl")
    tokenizer = Tokenizer(models.BPE())
    tokenizer.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tokenizer.decoder = decoders.ByteLevel()
    tokenizer.train_from_iterator(
        ["pick up the red cube", "wave with the left hand", "user assistant"] * 10,
        trainers.BpeTrainer(vocab_size=120, special_tokens=SPECIAL, show_progress=False,
                            initial_alphabet=pre_tokenizers.ByteLevel.alphabet()),
    )
    tokenizer.save(str(directory / "tokenizer.json"))
    ids = {t: tokenizer.token_to_id(t) for t in SPECIAL}
    config = dataclasses.replace(
        qconfig.get_preset("tiny"), text=dataclasses.replace(qconfig.get_preset("tiny").text, vocab_size=320),
        image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"], vision_end_token_id=ids["<|vision_end|>"],
    ).validate()
    weights.save_params(directory, config, weights.init_params(config, jax.random.key(0)))
    (directory / "preprocessor_config.json").write_text(json.dumps(
        {"patch_size": 16, "merge_size": 2, "temporal_patch_size": 2,
         "size": {"shortest_edge": 1024, "longest_edge": 64 * 64},
         "image_mean": [0.5] * 3, "image_std": [0.5] * 3}))
    return directory


def test_processor_end_to_end(model_dir):
    config, params = weights.load_params(model_dir)
    processor = processing.Qwen3VLProcessor.from_dir(model_dir, config)
    image = np.random.default_rng(0).integers(0, 256, (60, 60, 3), dtype=np.uint8)
    inputs = processor("pick up the red cube", image)
    assert inputs["grid_thw"] == (1, 4, 4)  # 60 rounds to 64: 4 x 4 patches, 2 x 2 tokens
    ids = inputs["input_ids"][0]
    assert (ids == config.image_token_id).sum() == 4
    start = int(np.flatnonzero(ids == config.vision_start_token_id)[0])
    assert ids[start + 5] == config.vision_end_token_id
    assert "pick up the red cube" in processor.tokenizer.decode(ids.tolist(), skip_special_tokens=True)
    out = model.apply_processed(params, config, inputs)
    assert out.logits.shape == (1, len(ids), config.text.vocab_size)
    with pytest.raises(ValueError, match="longer than the context"):
        processor("pick up the red cube", image, max_length=8)


def test_processor_checks_token_ids_against_config(model_dir):
    config = qconfig.load_hf_config(model_dir)
    wrong = dataclasses.replace(config, image_token_id=config.image_token_id + 1)
    with pytest.raises(ValueError, match="<\\|image_pad\\|>"):
        processing.Qwen3VLProcessor.from_dir(model_dir, wrong)
