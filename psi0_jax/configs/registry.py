"""The named System-1 training configs. `get_train_config("debug")` is the tiny CPU entry.

Each factory starts from the dataclass defaults and names only what differs, so a reader sees
what makes a config special. Model shapes come from the MM-DiT presets.
"""

from __future__ import annotations

import dataclasses

from psi0_jax.configs.base import Registry
from psi0_jax.configs.system1 import (
    DataConfig,
    FlowConfig,
    OptimizerConfig,
    TrainConfig,
)

TRAIN_CONFIGS: Registry[TrainConfig] = Registry("train")


def _model(preset: str, **overrides):
    from psi0_jax.models.mmdit import get_model_preset

    return dataclasses.replace(get_model_preset(preset), **overrides)


@TRAIN_CONFIGS.register("debug")
def _debug() -> TrainConfig:
    # Seconds on a laptop CPU: tiny model, a handful of synthetic episodes.
    return TrainConfig(
        name="debug",
        model=_model("tiny"),
        data=DataConfig(num_synthetic_episodes=4, synthetic_episode_len=40, chunk_len=8,
                        batch_size=8, num_context_tokens=4),
        optim=OptimizerConfig(learning_rate=1e-3, warmup_steps=5, ema_decay=0.9),
        num_steps=20,
        log_every=5,
        checkpoint_every=10,
        progress_bar=False,
    )


@TRAIN_CONFIGS.register("demo")
def _demo() -> TrainConfig:
    # `make demo`: task-space pretraining on generated EgoDex-format data, a few minutes on CPU.
    return TrainConfig(
        name="demo",
        model=_model("tiny", width=96, depth=3, num_heads=4),
        data=DataConfig(num_synthetic_episodes=64, synthetic_episode_len=90, chunk_len=16,
                        batch_size=32, num_context_tokens=8),
        optim=OptimizerConfig(learning_rate=1e-3, warmup_steps=50, ema_decay=0.99),
        num_steps=1500,
        log_every=20,
        checkpoint_every=500,
    )


@TRAIN_CONFIGS.register("pretrain_egodex")
def _pretrain_egodex() -> TrainConfig:
    # Full-scale task-space pretraining of the ~500M action expert on real EgoDex files
    # (download them to data/egodex; the reader walks the folder recursively).
    return TrainConfig(
        name="pretrain_egodex",
        model=_model("psi0"),
        data=DataConfig(source="egodex", path="data/egodex", chunk_len=16, batch_size=128,
                        num_context_tokens=16, min_confidence=0.5, prefetch=4),
        flow=FlowConfig(time_sampler="uniform"),
        optim=OptimizerConfig(learning_rate=1e-4, schedule="cosine", warmup_steps=1000),
        num_steps=100_000,
        log_every=50,
        checkpoint_every=5_000,
    )


@TRAIN_CONFIGS.register("pretrain_synthetic")
def _pretrain_synthetic() -> TrainConfig:
    # The same ~500M model on generated EgoDex-format data: a GPU run that needs no download.
    return dataclasses.replace(
        _pretrain_egodex(),
        name="pretrain_synthetic",
        data=DataConfig(source="synthetic", num_synthetic_episodes=512, synthetic_episode_len=150,
                        chunk_len=16, batch_size=128, num_context_tokens=16, prefetch=4),
        num_steps=5_000,
        checkpoint_every=1_000,
    )


def get_train_config(name: str) -> TrainConfig:
    return TRAIN_CONFIGS.get(name)
