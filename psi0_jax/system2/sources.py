"""The named registry of System-2 feature sources: `make_system2(config)` builds what
`System2Config.source` names (`--system2.source qwen3_vl`)."""

from __future__ import annotations

from collections.abc import Callable, Sequence

from psi0_jax.configs.base import check_choice
from psi0_jax.configs.system2 import System2Config
from psi0_jax.system2.features import System2Features, TextTokenFeatures
from psi0_jax.system2.points3d import Points3DFeatures
from psi0_jax.system2.qwen3_vl_features import Qwen3VLFeatures
from psi0_jax.system2.text_features import TextProjectionFeatures


def _text_projection(config: System2Config, instructions: Sequence[str]) -> System2Features:
    host = TextProjectionFeatures(config.num_tokens, config.feature_dim, seed=config.seed)
    return TextTokenFeatures(host, instructions, (config.image_height, config.image_width))


def _qwen3_vl(config: System2Config, instructions: Sequence[str]) -> System2Features:
    options = dict(image_hw=(config.image_height, config.image_width),
                   text_buckets=config.text_buckets, layer=config.layer,
                   feature_dim=config.feature_dim)
    if config.model_dir:
        return Qwen3VLFeatures.from_dir(config.model_dir, seed=config.seed, **options)
    return Qwen3VLFeatures.from_preset(config.preset, seed=config.seed, **options)


def _points3d(config: System2Config, instructions: Sequence[str]) -> System2Features:
    del instructions  # words are hashed into a fixed table, whatever the instructions
    return Points3DFeatures(
        image_hw=(config.image_height, config.image_width), feature_dim=config.feature_dim,
        num_points=config.num_points, num_words=config.num_tokens, max_depth=config.max_depth,
        num_candidates=config.num_candidates, neighbours=config.density_neighbours,
        density_weight=config.density_weight, fourier_bands=config.fourier_bands,
        fourier_scale=config.fourier_scale, seed=config.seed)


# name -> builder(config, instructions); `instructions` fixes the stand-in's vocabulary (the VLM
# tokenizes anything and ignores it).
BUILDERS: dict[str, Callable[[System2Config, Sequence[str]], System2Features]] = {
    "text_projection": _text_projection,
    "qwen3_vl": _qwen3_vl,
    "points3d": _points3d,
}


def make_system2(config: System2Config, instructions: Sequence[str] = ()) -> System2Features:
    config.validate()
    check_choice(config.source, BUILDERS, "system2.source")
    return BUILDERS[config.source](config, instructions)
