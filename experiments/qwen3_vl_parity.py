"""Reference fixture for the Qwen3-VL port: transformers builds a tiny random Qwen3-VL, saves it,
and runs it on one image + instruction; the outputs go beside the checkpoint for
`tests/system2/test_qwen3_vl_parity.py` to compare against our JAX implementation.

Runs in a virtualenv of its own (torch CPU + a pinned transformers), never the project's:
`make parity` builds it (`.venv-parity`), rewrites the fixture and runs the comparison. By hand:

    python3.11 -m venv .venv-parity
    .venv-parity/bin/pip install torch==2.13.0+cpu transformers==5.23.0 safetensors tokenizers pillow
    .venv-parity/bin/python experiments/qwen3_vl_parity.py --out tests/system2/fixtures/qwen3_vl_tiny

What it writes (well under 1 MB): config.json + model.safetensors (save_pretrained), tokenizer.json
(a small BPE trained here, since Qwen's own is not available offline, with Qwen's special tokens
given ids inside the tiny vocabulary), preprocessor_config.json, chat_template.jinja, and
reference.npz: the raw image, input_ids, mm_token_type_ids, pixel_values, image_grid_thw, the
reference 3-D position ids, the vision features, every DeepStack feature, the final hidden
states and the logits, all float32.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
from transformers import (
    PreTrainedTokenizerFast,
    Qwen2VLImageProcessor,
    Qwen3VLConfig,
    Qwen3VLForConditionalGeneration,
)

SPECIAL_TOKENS = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>",
                  "<|image_pad|>", "<|video_pad|>"]
CORPUS = [
    "pick up the red cube and place it in the bowl",
    "open the drawer with the left hand",
    "walk to the table and wave",
    "put the green bottle on the shelf",
    "user assistant system you are a helpful robot",
] * 20
INSTRUCTION = "pick up the red cube"
# The image is already on the 32-pixel grid, so no resampling enters the pixel comparison; its
# 4 x 6 patch grid is not the 4 x 4 position table, so the bilinear resampling is exercised.
IMAGE_HW = (64, 96)
CHAT_TEMPLATE = (
    "{% for message in messages %}<|im_start|>{{ message['role'] }}\n"
    "{% if message['content'] is string %}{{ message['content'] }}{% else %}"
    "{% for item in message['content'] %}{% if item['type'] == 'image' %}"
    "<|vision_start|><|image_pad|><|vision_end|>{% elif item['type'] == 'text' %}{{ item['text'] }}"
    "{% endif %}{% endfor %}{% endif %}<|im_end|>\n{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)


def train_tokenizer() -> Tokenizer:
    tokenizer = Tokenizer(models.BPE(unk_token=None))
    tokenizer.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tokenizer.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=300, special_tokens=SPECIAL_TOKENS,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False)
    tokenizer.train_from_iterator(CORPUS, trainer)
    return tokenizer


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(args.seed)

    tokenizer = train_tokenizer()
    tokenizer.save(str(out / "tokenizer.json"))
    ids = {t: tokenizer.token_to_id(t) for t in SPECIAL_TOKENS}
    vocab = tokenizer.get_vocab_size()

    config = Qwen3VLConfig(
        text_config=dict(
            vocab_size=vocab, hidden_size=32, intermediate_size=64, num_hidden_layers=3,
            num_attention_heads=4, num_key_value_heads=2, head_dim=8, hidden_act="silu",
            rms_norm_eps=1e-6, max_position_embeddings=1024,
            rope_parameters={"rope_type": "default", "rope_theta": 10_000.0, "mrope_section": [2, 1, 1],
                             "mrope_interleaved": True},
        ),
        vision_config=dict(
            depth=3, hidden_size=32, intermediate_size=64, num_heads=2, hidden_act="gelu_pytorch_tanh",
            patch_size=16, temporal_patch_size=2, spatial_merge_size=2, out_hidden_size=32,
            num_position_embeddings=16, deepstack_visual_indexes=[0, 2],
        ),
        image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"], vision_end_token_id=ids["<|vision_end|>"],
        tie_word_embeddings=False,
    )
    config._attn_implementation = "eager"
    model = Qwen3VLForConditionalGeneration(config).eval()
    with torch.no_grad():  # the default init leaves norms at one; perturb them so they are tested
        for name, param in model.named_parameters():
            if "norm" in name:
                param.add_(0.1 * torch.randn_like(param))
            elif name.endswith("bias"):
                param.add_(0.02 * torch.randn_like(param))
    model.save_pretrained(out, safe_serialization=True)

    image_processor = Qwen2VLImageProcessor(
        patch_size=16, temporal_patch_size=2, merge_size=2, image_mean=[0.48, 0.46, 0.41],
        image_std=[0.27, 0.26, 0.28], size={"shortest_edge": 32 * 32, "longest_edge": 512 * 512},
    )
    image_processor.save_pretrained(out)
    (out / "chat_template.jinja").write_text(CHAT_TEMPLATE)
    hf_tokenizer = PreTrainedTokenizerFast(tokenizer_object=tokenizer, eos_token="<|im_end|>",
                                           pad_token="<|endoftext|>")
    rng = np.random.default_rng(args.seed)
    image = rng.integers(0, 256, (*IMAGE_HW, 3), dtype=np.uint8)
    messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": INSTRUCTION}]}]
    # Qwen3VLProcessor itself needs a video processor (torchvision); what it does for one image is
    # done here with the same parts: the tokenizer's chat templating, the image processor, and
    # the expansion of <|image_pad|> to grid_t * grid_h * grid_w / merge^2 copies.
    prompt = hf_tokenizer.apply_chat_template(messages, chat_template=CHAT_TEMPLATE,
                                              add_generation_prompt=True, tokenize=False)
    pixels = image_processor(images=[image], return_tensors="pt")
    count = int(pixels["image_grid_thw"][0].prod()) // image_processor.merge_size**2
    expanded = prompt.replace("<|image_pad|>", "<|image_pad|>" * count)
    encoded = hf_tokenizer([expanded], return_tensors="pt", add_special_tokens=False)
    inputs = {
        "input_ids": encoded["input_ids"],
        "attention_mask": encoded["attention_mask"],
        "mm_token_type_ids": (encoded["input_ids"] == config.image_token_id).int(),
        "pixel_values": pixels["pixel_values"],
        "image_grid_thw": pixels["image_grid_thw"],
    }

    with torch.no_grad():
        features = model.model.get_image_features(inputs["pixel_values"], inputs["image_grid_thw"])
        position_ids, deltas = model.model.get_rope_index(
            inputs["input_ids"], mm_token_type_ids=inputs["mm_token_type_ids"],
            image_grid_thw=inputs["image_grid_thw"], attention_mask=inputs["attention_mask"])
        base = model.model(**inputs)
        logits = model.lm_head(base.last_hidden_state)

    np.savez_compressed(
        out / "reference.npz",
        image=image,
        prompt=np.asarray(prompt),
        input_ids=inputs["input_ids"].numpy(),
        mm_token_type_ids=inputs["mm_token_type_ids"].numpy(),
        attention_mask=inputs["attention_mask"].numpy(),
        pixel_values=inputs["pixel_values"].numpy().astype(np.float32),
        image_grid_thw=inputs["image_grid_thw"].numpy(),
        position_ids=position_ids.numpy(),
        rope_deltas=deltas.numpy(),
        image_embeds=torch.cat(features.pooler_output).numpy(),
        deepstack_embeds=np.stack([torch.cat(f).numpy() for f in features.deepstack_features]),
        hidden_states=base.last_hidden_state.numpy(),
        logits=logits.numpy(),
    )
    import transformers

    (out / "reference_versions.json").write_text(json.dumps(
        {"torch": torch.__version__, "transformers": transformers.__version__}, indent=2))
    grid = inputs["image_grid_thw"].tolist()
    print(f"{type(image_processor).__name__}; wrote {out}: vocab {vocab}, "
          f"{inputs['input_ids'].shape[1]} tokens, grid {grid}")


if __name__ == "__main__":
    main()  # the reference venv has no psi0_jax (nor jax): nothing of ours imported here
