"""The System-2 feature source config, apart from the stage-1 configs in `configs.system2`:
System-1's `TrainConfig` holds one (`--system2.preset`, with `data.feature_source qwen3_vl`), and
`configs.system2` imports System-1's configs, so this module imports neither."""

from __future__ import annotations

import dataclasses

from psi0_jax.configs.base import check, check_choice

# Registered in psi0_jax.system2.sources; kept here so validation needs no model code.
SYSTEM2_SOURCES = ("text_projection", "qwen3_vl")


@dataclasses.dataclass(frozen=True)
class System2Config:
    """A System-2 feature source: the hashed-word stand-in or the Qwen3-VL model."""

    source: str = "text_projection"  # "text_projection" (blind stand-in) or "qwen3_vl" (the VLM)
    # Hugging Face snapshot (config.json, safetensors, tokenizer.json, preprocessor and chat
    # template) or a `pretrain_vlm` export; "" = the `preset` with random weights, offline.
    model_dir: str = ""
    preset: str = "tiny"  # Qwen3-VL shapes used when model_dir is "" (psi0_jax.system2.qwen3_vl.config)
    # Decoder layer whose residual stream becomes the context: k in [0, layers) taps the stream
    # after layer k, -1 the final RMS-normed hidden states (what the LM head reads).
    layer: int = -1
    image_height: int = 64  # the one camera height encode() takes; resized to the patch grid inside
    image_width: int = 64  # the one camera width
    # Padded prompt lengths (image tokens and chat template included); the VLM compiles once per
    # bucket, its output is always padded to the largest, so System-1 compiles once.
    text_buckets: tuple[int, ...] = (64, 128)
    # Width of the tokens handed to System-1; a fixed random projection maps the VLM's hidden
    # size onto it when they differ (0 = the hidden size, no projection).
    feature_dim: int = 64
    num_tokens: int = 8  # tokens of the text stand-in (the VLM gives max(text_buckets))
    seed: int = 0  # seeds the stand-in's word vectors, random preset weights and the projection

    def validate(self, prefix: str = "system2") -> None:
        check_choice(self.source, SYSTEM2_SOURCES, f"{prefix}.source")
        check(self.layer >= -1, f"{prefix}.layer", f"must be -1 or a layer index, got {self.layer}")
        check(self.image_height > 0 and self.image_width > 0, f"{prefix}.image_height",
              f"image of zero size: {self.image_height}x{self.image_width}")
        check(len(self.text_buckets) > 0 and all(b > 0 for b in self.text_buckets),
              f"{prefix}.text_buckets", f"must be positive lengths, got {self.text_buckets}")
        check(list(self.text_buckets) == sorted(set(self.text_buckets)), f"{prefix}.text_buckets",
              f"must be strictly ascending, got {self.text_buckets}")
        check(self.feature_dim >= 0, f"{prefix}.feature_dim", "must be >= 0")
        check(self.num_tokens > 0, f"{prefix}.num_tokens", "must be positive")
        check(self.source != "text_projection" or self.feature_dim > 0, f"{prefix}.feature_dim",
              "the text stand-in needs an explicit width")
