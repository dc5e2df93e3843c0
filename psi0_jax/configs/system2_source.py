"""The System-2 feature source config, apart from the stage-1 configs in `configs.system2`:
System-1's `TrainConfig` holds one (`--system2.preset`, with `data.feature_source qwen3_vl`), and
`configs.system2` imports System-1's configs, so this module imports neither."""

from __future__ import annotations

import dataclasses

from psi0_jax.configs.base import check, check_choice

# Registered in psi0_jax.system2.sources; kept here so validation needs no model code.
SYSTEM2_SOURCES = ("text_projection", "qwen3_vl", "points3d")


@dataclasses.dataclass(frozen=True)
class System2Config:
    """A System-2 feature source: the hashed-word stand-in, the Qwen3-VL model, or 3D scene
    tokens from the head camera's depth (`points3d`, psi0_jax.system2.points3d)."""

    # "text_projection" (blind stand-in), "qwen3_vl" (the VLM) or "points3d" (depth -> points)
    source: str = "text_projection"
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
    # Tokens of the text stand-in; points3d's leading word tokens (0: none) before its points;
    # the VLM gives max(text_buckets).
    num_tokens: int = 8
    seed: int = 0  # seeds the stand-in's word vectors, random preset weights and the projection
    # --- points3d: K scene tokens from the depth (psi0_jax.system2.points3d) ---
    num_points: int = 64  # K points sampled per frame, one token each
    max_depth: float = 3.0  # metres; depths beyond it are dropped (as no-hit pixels are)
    # Pixels (a regular strided subset) the neighbour search and the sampling run over.
    num_candidates: int = 1024
    density_neighbours: int = 8  # nearest neighbours whose mean distance is a point's spacing
    # Exponent of the relative spacing multiplying the FPS distance (0: plain FPS; higher
    # favours sparse regions: thin or distant structures, object boundaries).
    density_weight: float = 1.0
    fourier_bands: int = 4  # octaves of sin/cos of xyz in each point's features (0: none)
    fourier_scale: float = 2.0  # metres: the period of the coarsest Fourier band

    @property
    def context_tokens(self) -> int:
        """Tokens this source gives System-1 per frame."""
        if self.source == "qwen3_vl":
            return self.text_buckets[-1]
        if self.source == "points3d":
            return self.num_tokens + self.num_points
        return self.num_tokens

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
        check(self.num_tokens > 0 or (self.source == "points3d" and self.num_tokens == 0),
              f"{prefix}.num_tokens", f"must be positive (0 only for points3d: no word tokens), "
              f"got {self.num_tokens}")
        check(self.source != "text_projection" or self.feature_dim > 0, f"{prefix}.feature_dim",
              "the text stand-in needs an explicit width")
        if self.source == "points3d":
            self.validate_points3d(prefix)

    def validate_points3d(self, prefix: str) -> None:
        check(self.feature_dim > 0, f"{prefix}.feature_dim",
              "points3d needs an explicit token width (> 0)")
        check(self.num_points > 0, f"{prefix}.num_points",
              f"must be a positive number of points, got {self.num_points}")
        check(self.max_depth > 0, f"{prefix}.max_depth",
              f"must be a range > 0 in metres, got {self.max_depth}")
        check(self.num_candidates >= self.num_points, f"{prefix}.num_candidates",
              f"{self.num_candidates} candidates cannot give num_points={self.num_points} points")
        check(self.density_neighbours >= 1, f"{prefix}.density_neighbours",
              f"must be >= 1, got {self.density_neighbours}")
        check(self.density_weight >= 0, f"{prefix}.density_weight",
              f"must be >= 0 (0: plain farthest-point sampling), got {self.density_weight}")
        check(self.fourier_bands >= 0, f"{prefix}.fourier_bands",
              f"must be >= 0, got {self.fourier_bands}")
        check(self.fourier_scale > 0, f"{prefix}.fourier_scale",
              f"must be a period > 0 in metres, got {self.fourier_scale}")
