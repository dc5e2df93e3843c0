"""Qwen3-VL shapes as frozen dataclasses, read from a Hugging Face `config.json`.

The field names follow the Hugging Face config so that a reader can hold the two side by side;
only what the forward pass or the loader needs is kept. Two generations of config spell the text
rotary settings differently (transformers 4.57 writes `rope_theta` beside a `rope_scaling` dict,
transformers 5 folds both into `rope_parameters`); `from_hf_dict` reads either.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
from pathlib import Path
from typing import Any

# The architectures whose tensors and forward pass this package implements.
SUPPORTED_ARCHITECTURES = ("Qwen3VLForConditionalGeneration",)
# Activation names in config.json that map onto a JAX function (see `model.activation`).
SUPPORTED_ACTIVATIONS = ("gelu_pytorch_tanh", "gelu", "silu")


class ConfigError(ValueError):
    """A config.json that this implementation cannot honour; the message names the field."""


@dataclasses.dataclass(frozen=True)
class VisionConfig:
    depth: int = 2  # number of ViT blocks
    hidden_size: int = 32  # ViT width
    intermediate_size: int = 64  # ViT MLP width
    num_heads: int = 2  # ViT attention heads; head dim = hidden_size // num_heads
    hidden_act: str = "gelu_pytorch_tanh"  # ViT MLP activation (tanh-approximated GELU in Qwen3-VL)
    in_channels: int = 3  # RGB
    patch_size: int = 16  # spatial side of one patch in pixels
    temporal_patch_size: int = 2  # frames per patch; a still image is duplicated to fill them
    spatial_merge_size: int = 2  # m: an m x m block of patches becomes one language-model token
    out_hidden_size: int = 32  # merger output width; must equal the text hidden size
    # Learned absolute position table, a square grid of sqrt(n) x sqrt(n) entries that is
    # bilinearly resampled to each image's patch grid.
    num_position_embeddings: int = 16
    # ViT block indices whose outputs feed a DeepStack merger; merger k's output is added to the
    # hidden states at the visual positions after decoder layer k.
    deepstack_visual_indexes: tuple[int, ...] = (0,)
    rope_theta: float = 10_000.0  # base of the 2-D (row, column) rotary frequencies
    layer_norm_eps: float = 1e-6  # every ViT and merger LayerNorm (fixed in the reference)

    @property
    def head_dim(self) -> int:
        return self.hidden_size // self.num_heads

    @property
    def patch_dim(self) -> int:
        """Length of one flattened patch: channels x frames x rows x columns."""
        return self.in_channels * self.temporal_patch_size * self.patch_size**2

    @property
    def num_grid_per_side(self) -> int:
        return int(self.num_position_embeddings**0.5)


@dataclasses.dataclass(frozen=True)
class TextConfig:
    vocab_size: int = 128  # rows of the embedding table (and of the LM head)
    hidden_size: int = 32  # residual stream width
    intermediate_size: int = 64  # SwiGLU width
    num_hidden_layers: int = 2  # decoder layers
    num_attention_heads: int = 4  # query heads
    num_key_value_heads: int = 2  # key/value heads (grouped-query attention)
    head_dim: int = 8  # per-head width; Qwen3 sets it apart from hidden_size // heads
    hidden_act: str = "silu"  # SwiGLU gate activation
    rms_norm_eps: float = 1e-6  # every RMSNorm, the per-head QK norms included
    rope_theta: float = 5_000_000.0  # base of the text rotary frequencies
    # Rotary frequency pairs given to (time, height, width); sums to head_dim // 2. Qwen3-VL
    # interleaves them (t h w t h w ...) rather than laying them out in three blocks.
    mrope_section: tuple[int, int, int] = (2, 1, 1)
    attention_bias: bool = False  # biases on q/k/v/o projections (False in every Qwen3-VL)
    max_position_embeddings: int = 4096  # longest context the presets claim; inputs are checked against it


@dataclasses.dataclass(frozen=True)
class Qwen3VLConfig:
    vision: VisionConfig = VisionConfig()  # the ViT and its mergers
    text: TextConfig = TextConfig()  # the Qwen3 decoder
    image_token_id: int = 120  # `<|image_pad|>`: one per merged visual token in input_ids
    video_token_id: int = 121  # `<|video_pad|>` (videos are not implemented; kept to reject them)
    vision_start_token_id: int = 122  # `<|vision_start|>` before an image's tokens
    vision_end_token_id: int = 123  # `<|vision_end|>` after them
    # The LM head reuses the embedding table (True for the 2B model, which then ships no lm_head).
    tie_word_embeddings: bool = False

    def validate(self) -> Qwen3VLConfig:
        v, t = self.vision, self.text
        checks = [
            (v.hidden_size % v.num_heads == 0, "vision_config.hidden_size must divide by num_heads"),
            (v.head_dim % 4 == 0, "vision head dim must divide by 4 (two axes, rotate-half pairs)"),
            (v.num_grid_per_side**2 == v.num_position_embeddings,
             "vision_config.num_position_embeddings must be a square"),
            (v.out_hidden_size == t.hidden_size,
             "vision_config.out_hidden_size must equal text_config.hidden_size"),
            (all(0 <= i < v.depth for i in v.deepstack_visual_indexes),
             "vision_config.deepstack_visual_indexes must index ViT blocks"),
            (len(v.deepstack_visual_indexes) <= t.num_hidden_layers,
             "more DeepStack mergers than decoder layers"),
            (t.num_attention_heads % t.num_key_value_heads == 0,
             "text_config.num_attention_heads must divide by num_key_value_heads"),
            (sum(t.mrope_section) == t.head_dim // 2,
             f"text mrope_section {t.mrope_section} must sum to head_dim // 2 = {t.head_dim // 2}"),
            (v.hidden_act in SUPPORTED_ACTIVATIONS, f"vision_config.hidden_act {v.hidden_act!r} unsupported"),
            (t.hidden_act in SUPPORTED_ACTIVATIONS, f"text_config.hidden_act {t.hidden_act!r} unsupported"),
        ]
        for ok, message in checks:
            if not ok:
                raise ConfigError(message)
        return self


def _text_rope(text: dict[str, Any]) -> tuple[float, tuple[int, int, int]]:
    """(rope_theta, mrope_section) from either config generation."""
    rope = text.get("rope_parameters") or text.get("rope_scaling") or {}
    rope_type = rope.get("rope_type", rope.get("type", "default"))
    if rope_type != "default":
        # Scaled variants (yarn, dynamic...) change the frequencies; refusing beats silently wrong.
        raise ConfigError(f"text_config rope_type {rope_type!r} is not supported (only 'default')")
    if rope.get("mrope_interleaved") is False:
        raise ConfigError("text_config mrope_interleaved=False (Qwen2.5-VL layout) is not supported")
    theta = rope.get("rope_theta", text.get("rope_theta", 500_000.0))
    section = tuple(int(s) for s in rope.get("mrope_section", (24, 20, 20)))
    if len(section) != 3:
        raise ConfigError(f"text_config mrope_section must have 3 entries, got {section}")
    return float(theta), section  # type: ignore[return-value]


def from_hf_dict(raw: dict[str, Any]) -> Qwen3VLConfig:
    """Build the config from a parsed config.json (nested text_config / vision_config)."""
    architectures = raw.get("architectures") or []
    if architectures and not set(architectures) & set(SUPPORTED_ARCHITECTURES):
        raise ConfigError(
            f"config.json architectures {architectures} not supported; "
            f"expected one of {SUPPORTED_ARCHITECTURES}"
        )
    if "text_config" not in raw or "vision_config" not in raw:
        raise ConfigError("config.json needs both text_config and vision_config")
    text, vision = raw["text_config"], raw["vision_config"]
    theta, section = _text_rope(text)
    vision_rope = vision.get("rope_parameters") or {}
    heads = text.get("num_attention_heads", 32)
    text_config = TextConfig(
        vocab_size=text["vocab_size"],
        hidden_size=text["hidden_size"],
        intermediate_size=text["intermediate_size"],
        num_hidden_layers=text["num_hidden_layers"],
        num_attention_heads=heads,
        num_key_value_heads=text.get("num_key_value_heads") or heads,
        head_dim=text.get("head_dim") or text["hidden_size"] // heads,
        hidden_act=text.get("hidden_act", "silu"),
        rms_norm_eps=text.get("rms_norm_eps", 1e-6),
        rope_theta=theta,
        mrope_section=section,
        attention_bias=text.get("attention_bias", False),
        max_position_embeddings=text.get("max_position_embeddings", 128_000),
    )
    vision_config = VisionConfig(
        depth=vision["depth"],
        hidden_size=vision["hidden_size"],
        intermediate_size=vision["intermediate_size"],
        num_heads=vision["num_heads"],
        hidden_act=vision.get("hidden_act", "gelu_pytorch_tanh"),
        in_channels=vision.get("in_channels", 3),
        patch_size=vision.get("patch_size", 16),
        temporal_patch_size=vision.get("temporal_patch_size", 2),
        spatial_merge_size=vision.get("spatial_merge_size", 2),
        out_hidden_size=vision["out_hidden_size"],
        num_position_embeddings=vision.get("num_position_embeddings", 2304),
        deepstack_visual_indexes=tuple(vision.get("deepstack_visual_indexes", (8, 16, 24))),
        rope_theta=float(vision_rope.get("rope_theta", 10_000.0)),
    )
    # tie_word_embeddings sits at the top level; some exports repeat (or only put) it in text_config.
    tie = raw.get("tie_word_embeddings", text.get("tie_word_embeddings", False))
    return Qwen3VLConfig(
        vision=vision_config,
        text=text_config,
        image_token_id=raw.get("image_token_id", 151655),
        video_token_id=raw.get("video_token_id", 151656),
        vision_start_token_id=raw.get("vision_start_token_id", 151652),
        vision_end_token_id=raw.get("vision_end_token_id", 151653),
        tie_word_embeddings=bool(tie),
    ).validate()


def load_hf_config(model_dir: str | Path) -> Qwen3VLConfig:
    path = Path(model_dir) / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found (a Hugging Face model directory needs config.json)")
    try:
        return from_hf_dict(json.loads(path.read_text()))
    except KeyError as missing:
        raise ConfigError(f"{path}: missing field {missing}") from None
    except ConfigError as error:
        raise ConfigError(f"{path}: {error}") from None


def to_hf_dict(config: Qwen3VLConfig) -> dict[str, Any]:
    """config.json in the transformers-5 style (`rope_parameters`), for tests and fixtures."""
    v, t = config.vision, config.text
    return {
        "architectures": list(SUPPORTED_ARCHITECTURES),
        "model_type": "qwen3_vl",
        "image_token_id": config.image_token_id,
        "video_token_id": config.video_token_id,
        "vision_start_token_id": config.vision_start_token_id,
        "vision_end_token_id": config.vision_end_token_id,
        "tie_word_embeddings": config.tie_word_embeddings,
        "text_config": {
            "vocab_size": t.vocab_size, "hidden_size": t.hidden_size,
            "intermediate_size": t.intermediate_size, "num_hidden_layers": t.num_hidden_layers,
            "num_attention_heads": t.num_attention_heads, "num_key_value_heads": t.num_key_value_heads,
            "head_dim": t.head_dim, "hidden_act": t.hidden_act, "rms_norm_eps": t.rms_norm_eps,
            "attention_bias": t.attention_bias, "max_position_embeddings": t.max_position_embeddings,
            "rope_parameters": {"rope_type": "default", "rope_theta": t.rope_theta,
                                "mrope_section": list(t.mrope_section), "mrope_interleaved": True},
        },
        "vision_config": {
            "depth": v.depth, "hidden_size": v.hidden_size, "intermediate_size": v.intermediate_size,
            "num_heads": v.num_heads, "hidden_act": v.hidden_act, "in_channels": v.in_channels,
            "patch_size": v.patch_size, "temporal_patch_size": v.temporal_patch_size,
            "spatial_merge_size": v.spatial_merge_size, "out_hidden_size": v.out_hidden_size,
            "num_position_embeddings": v.num_position_embeddings,
            "deepstack_visual_indexes": list(v.deepstack_visual_indexes),
        },
    }


# Presets. `qwen3_vl_2b` copies the shapes of Qwen/Qwen3-VL-2B-Instruct's config.json, for random
# weights of the real size (benchmarks) and as a check that a downloaded config reads the same.
PRESETS: dict[str, Qwen3VLConfig] = {
    "tiny": Qwen3VLConfig().validate(),
    "qwen3_vl_2b": Qwen3VLConfig(
        vision=VisionConfig(
            depth=24, hidden_size=1024, intermediate_size=4096, num_heads=16,
            hidden_act="gelu_pytorch_tanh", patch_size=16, temporal_patch_size=2,
            spatial_merge_size=2, out_hidden_size=2048, num_position_embeddings=2304,
            deepstack_visual_indexes=(5, 11, 17),
        ),
        text=TextConfig(
            vocab_size=151_936, hidden_size=2048, intermediate_size=6144, num_hidden_layers=28,
            num_attention_heads=16, num_key_value_heads=8, head_dim=128, rms_norm_eps=1e-6,
            rope_theta=5_000_000.0, mrope_section=(24, 20, 20), max_position_embeddings=262_144,
        ),
        image_token_id=151_655, video_token_id=151_656, vision_start_token_id=151_652,
        vision_end_token_id=151_653, tie_word_embeddings=True,
    ).validate(),
}


def get_preset(name: str) -> Qwen3VLConfig:
    if name not in PRESETS:
        close = difflib.get_close_matches(name, PRESETS, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise KeyError(f"unknown Qwen3-VL preset {name!r} (known: {sorted(PRESETS)}){hint}")
    return PRESETS[name]
