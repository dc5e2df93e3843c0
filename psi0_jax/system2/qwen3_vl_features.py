"""Qwen3-VL as a System-2 feature source: the hidden states of one decoder layer over the image
and instruction tokens are System-1's context, as in Psi-0.

Everything that depends on values runs inside `encode` (one jit per text bucket): resizing the
camera frame to the patch grid, normalising, patchifying, the multimodal rotary ids, the model.
Everything that depends only on shapes (the patch grid, the number of image tokens, where they sit
in the prompt) is fixed when the source is built. On the host `tokenize` renders the chat
template around each instruction, expands the image placeholder and pads to a bucket.

Which positions become tokens: every real prompt position (chat template, image, instruction),
padded to the largest bucket, masked where padding. Which layer: `layer` (System2Config). A
tapped residual stream is RMS-normalised without parameters (its scale grows with depth; the
final layer's stream is already normed), and a fixed random projection maps the hidden size to
System-1's context width when they differ; System-1's own context projection learns the rest.

Resizing inside the jit uses `jax.image.resize` (Keys cubic), not PIL's bicubic as the reference
processor does: pixel-identical to the reference only for frames already at the grid size, which
is what the parity test uses and what a camera rendered at that size gives.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Int
from tokenizers import Tokenizer

from psi0_jax.system2.features import ContextBatch, Params, check_images, pad_to_bucket, width_projection
from psi0_jax.system2.qwen3_vl import config as qconfig
from psi0_jax.system2.qwen3_vl import model, processing, weights
from psi0_jax.system2.qwen3_vl.tokenizer import PAD, tiny_tokenizer

# Image processing for presets without a preprocessor_config.json: the reference's patch rules
# with pixel bounds small enough that a 64 x 64 frame stays 64 x 64 (4 x 4 patches).
PRESET_IMAGE_CONFIG = processing.ImageProcessorConfig(min_pixels=32 * 32, max_pixels=256 * 256)


def patchify_batch(images: jax.Array, config: processing.ImageProcessorConfig) -> jax.Array:
    """[B, C, H, W] -> [B, grid_h * grid_w, C * T * p * p] in merge-block order, the batched jnp
    twin of `processing.patchify`."""
    b, c, h, w = images.shape
    p, m, t = config.patch_size, config.merge_size, config.temporal_patch_size
    gh, gw = h // p, w // p
    blocks = images.reshape(b, c, gh // m, m, p, gw // m, m, p).transpose(0, 2, 5, 3, 6, 1, 4, 7)
    frames = jnp.broadcast_to(blocks[:, :, :, :, :, :, None], (*blocks.shape[:6], t, p, p))
    return frames.reshape(b, gh * gw, c * t * p * p)


def image_run_positions(token_ids: Int[Array, "B L"], image_token_id: int, merged_hw: tuple[int, int]
                        ) -> Int[Array, "3 B L"]:
    """`positions.mrope_position_ids` for prompts with one still image (one run of h * w image
    tokens) and right padding, in jnp: text counts up on all axes, the image takes (start,
    start + row, start + column), text after it resumes at start + max(h, w)."""
    lh, lw = merged_hw
    count = lh * lw
    length = token_ids.shape[1]
    start = jnp.argmax(token_ids == image_token_id, axis=1)[:, None]
    index = jnp.arange(length)[None]
    offset = index - start
    in_image = (offset >= 0) & (offset < count)
    text = jnp.where(offset >= count, index - count + max(lh, lw), index)
    inside = jnp.clip(offset, 0, count - 1)
    rows, cols = inside // lw, inside % lw
    return jnp.stack([jnp.where(in_image, start, text), jnp.where(in_image, start + rows, text),
                      jnp.where(in_image, start + cols, text)])


class Qwen3VLFeatures:
    """System-2 = a (frozen) Qwen3-VL. Build with `from_dir` (a Hugging Face snapshot or a
    `pretrain_vlm` export) or `from_preset` (random weights, offline)."""

    name = "qwen3_vl"
    needs_images = True

    def __init__(self, model_config: qconfig.Qwen3VLConfig, tokenizer: Tokenizer, chat_template: str,
                 image_config: processing.ImageProcessorConfig, load_weights: Callable[[], Params],
                 image_hw: tuple[int, int] = (64, 64), text_buckets: tuple[int, ...] = (64, 128),
                 layer: int = -1, feature_dim: int = 0, seed: int = 0):
        self.model_config = model_config
        self.tokenizer = tokenizer
        self.chat_template = chat_template
        self.image_config = image_config
        self._load_weights = load_weights
        self.image_hw = tuple(int(s) for s in image_hw)
        self.text_buckets = tuple(sorted(text_buckets))
        layers = model_config.text.num_hidden_layers
        if not -1 <= layer < layers:
            raise ValueError(f"config field 'system2.layer': {layer} is not -1 or a layer index "
                             f"below {layers}")
        self.layer = layer
        hidden = model_config.text.hidden_size
        self.feature_dim = feature_dim or hidden
        self.projection = (None if self.feature_dim == hidden
                           else width_projection(hidden, self.feature_dim, seed, "qwen3_vl"))
        self.resized_hw = processing.smart_resize(*self.image_hw, image_config.factor,
                                                  image_config.min_pixels, image_config.max_pixels)
        p, m = image_config.patch_size, image_config.merge_size
        self.grid_thw = (1, self.resized_hw[0] // p, self.resized_hw[1] // p)
        self.merged_hw = (self.grid_thw[1] // m, self.grid_thw[2] // m)
        self.num_image_tokens = processing.num_image_tokens(self.grid_thw, m)
        self.num_tokens = self.text_buckets[-1]
        pad = tokenizer.token_to_id(PAD)
        if pad is None:
            raise ValueError(f"the tokenizer has no {PAD} token to pad with")
        self.pad_id = int(pad)
        if self.num_image_tokens >= self.text_buckets[-1]:
            raise ValueError(f"config field 'system2.text_buckets': {self.num_image_tokens} image "
                             f"tokens alone fill the largest bucket {self.text_buckets[-1]}")
        # Checks the tokenizer's special ids against the model config.
        processing.Qwen3VLProcessor(tokenizer, image_config, chat_template, model_config)
        self.jit_encode = jax.jit(self.encode)

    @classmethod
    def from_dir(cls, model_dir: str | Path, **options) -> Qwen3VLFeatures:
        model_dir = Path(model_dir)
        model_config = qconfig.load_hf_config(model_dir)
        processor = processing.Qwen3VLProcessor.from_dir(model_dir, model_config)
        return cls(model_config, processor.tokenizer, processor.chat_template, processor.image_config,
                   lambda: weights.load_params(model_dir, model_config)[1], **options)

    @classmethod
    def from_preset(cls, preset: str = "tiny", seed: int = 0, **options) -> Qwen3VLFeatures:
        """Random weights of a preset's shapes with the offline character tokenizer."""
        model_config = qconfig.get_preset(preset)
        return cls(model_config, tiny_tokenizer(model_config), processing.DEFAULT_CHAT_TEMPLATE,
                   PRESET_IMAGE_CONFIG,
                   lambda: weights.init_params(model_config, jax.random.key(seed)), seed=seed,
                   **options)

    # ------------------------------------------------------------------------------ host side

    def prompt_ids(self, instruction: str) -> list[int]:
        text = processing.render_chat(self.chat_template, processing.instruction_messages(instruction))
        if text.count(processing.IMAGE_PAD) != 1:
            raise ValueError(f"the chat template gave {text.count(processing.IMAGE_PAD)} image "
                             "placeholders, expected 1")
        text = text.replace(processing.IMAGE_PAD, processing.IMAGE_PAD * self.num_image_tokens)
        ids = self.tokenizer.encode(text, add_special_tokens=False).ids
        if self.pad_id in ids:
            raise ValueError(f"instruction {instruction!r} contains the padding token {PAD}")
        return ids

    def tokenize(self, instructions: Sequence[str]) -> Int[np.ndarray, "B L"]:
        return pad_to_bucket([self.prompt_ids(text) for text in instructions], self.text_buckets,
                             self.pad_id, field="system2.text_buckets")

    def init_params(self) -> Params:
        return {"model": self._load_weights(),
                "projection": None if self.projection is None else jnp.asarray(self.projection)}

    # ---------------------------------------------------------------------------- device side

    def pixel_patches(self, images) -> jax.Array:
        """uint8 [B, H, W, 3] -> normalised patches [B, n, C * T * p * p] (the processor's)."""
        config = self.image_config
        pixels = images.astype(jnp.float32)
        if self.resized_hw != self.image_hw:
            pixels = jax.image.resize(pixels, (pixels.shape[0], *self.resized_hw, 3), "cubic")
            pixels = jnp.clip(jnp.round(pixels), 0, 255)  # the reference resizes in uint8
        pixels = pixels * jnp.float32(config.rescale_factor)
        pixels = (pixels - jnp.asarray(config.image_mean, jnp.float32)) / jnp.asarray(
            config.image_std, jnp.float32)
        return patchify_batch(pixels.transpose(0, 3, 1, 2), config)

    def encode(self, params, images, token_ids, scene=None) -> ContextBatch:
        check_images(images, self.image_hw, self.name)
        config = self.model_config
        mask = token_ids != self.pad_id
        position_ids = image_run_positions(token_ids, config.image_token_id, self.merged_hw)
        out = model.forward(params["model"], config, token_ids, position_ids, mask,
                            self.pixel_patches(images), self.grid_thw, return_logits=False,
                            keep_layers=self.layer >= 0)
        if self.layer < 0:
            hidden = out.hidden_states.astype(jnp.float32)
        else:
            hidden = out.layer_hidden_states[self.layer].astype(jnp.float32)
            hidden = hidden * jax.lax.rsqrt(jnp.mean(jnp.square(hidden), -1, keepdims=True) + 1e-6)
        if params["projection"] is not None:
            hidden = hidden @ params["projection"]
        hidden = hidden * mask[..., None]
        extra = self.num_tokens - token_ids.shape[1]
        return ContextBatch(jnp.pad(hidden, ((0, 0), (0, extra), (0, 0))),
                            jnp.pad(mask, ((0, 0), (0, extra))))

