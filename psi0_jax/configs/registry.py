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
from psi0_jax.system1.mmdit import get_model_preset

TRAIN_CONFIGS: Registry[TrainConfig] = Registry("train")


def _model(preset: str, **overrides):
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


@TRAIN_CONFIGS.register("demo_posttrain")
def _demo_posttrain() -> TrainConfig:
    # `make demo`, stage 4: the demo's task-space checkpoint post-trained in joint space (g1_36)
    # on the scripted expert's MJX reach demonstrations (stage 3 writes them as LeRobot data).
    # Psi-0's recipe shape (chunk 16, constant lr) at the demo's scale and learning rate.
    demo = _demo()
    return dataclasses.replace(
        demo,
        name="demo_posttrain",
        # The scene token carries where the target is (the demos record it): without it the
        # text-only System-2 stand-in leaves System-1 blind to the target.
        data=dataclasses.replace(demo.data, source="lerobot", path="runs/demo_data/demo",
                                 action_layout="g1_36", chunk_len=16, scene_token=True),
        optim=dataclasses.replace(demo.optim, schedule="constant", warmup_steps=20),
        num_steps=600,
        checkpoint_every=300,
        init_from="runs/demo",
    )


@TRAIN_CONFIGS.register("demo_finetune")
def _demo_finetune() -> TrainConfig:
    # `make demo`, stage 5: fine-tuning (chunk 30, cosine) from the post-trained checkpoint.
    posttrain = _demo_posttrain()
    return dataclasses.replace(
        posttrain,
        name="demo_finetune",
        data=dataclasses.replace(posttrain.data, chunk_len=30),
        optim=dataclasses.replace(posttrain.optim, schedule="cosine"),
        num_steps=400,
        checkpoint_every=200,
        init_from="runs/demo_posttrain",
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


# Post-training and fine-tuning in the 36-D g1_36 joint space (Psi-0's stages 2 and 3). Each
# starts from the previous stage's run directory; `--init-from ''` trains from scratch instead
# (the ablation). Their data are LeRobot datasets of G1 demonstrations at `data.path`.


@TRAIN_CONFIGS.register("posttrain_g1")
def _posttrain_g1() -> TrainConfig:
    # Psi-0's post-training recipe: chunk 16, lr 1e-4 constant. Batch and warmup follow our
    # pretraining (the recipe fixes only chunk and schedule for this stage).
    return TrainConfig(
        name="posttrain_g1",
        model=_model("psi0"),
        data=DataConfig(source="lerobot", path="data/g1_posttrain", action_layout="g1_36",
                        chunk_len=16, batch_size=128, num_context_tokens=16, prefetch=4),
        flow=FlowConfig(time_sampler="uniform"),
        optim=OptimizerConfig(learning_rate=1e-4, schedule="constant", warmup_steps=1000),
        num_steps=30_000,
        log_every=50,
        checkpoint_every=5_000,
        init_from="runs/pretrain_egodex",
    )


@TRAIN_CONFIGS.register("finetune_g1")
def _finetune_g1() -> TrainConfig:
    # Psi-0's fine-tuning recipe: chunk 30, global batch 128, lr 1e-4 cosine, 40k steps, bf16
    # compute (fp32 master weights), training-time real-time chunking with max delay 8. Same
    # layout as post-training, so every weight carries over.
    return TrainConfig(
        name="finetune_g1",
        model=_model("psi0", dtype="bfloat16"),
        # Target-task demonstrations from `make demos` record the scene state for the token.
        data=DataConfig(source="lerobot", path="data/g1_finetune", action_layout="g1_36",
                        chunk_len=30, batch_size=128, num_context_tokens=16, prefetch=4,
                        scene_token=True),
        flow=FlowConfig(time_sampler="uniform", training_rtc=True, rtc_max_delay=8),
        optim=OptimizerConfig(learning_rate=1e-4, schedule="cosine", warmup_steps=1000),
        num_steps=40_000,
        log_every=50,
        checkpoint_every=5_000,
        init_from="runs/posttrain_g1",
    )


# The reach task at full scale on one GPU, on `make demos TASK=reach` data (scene state
# included): Psi-0's recipe shapes (chunk 16 constant, then chunk 30 cosine, batch 128, lr 1e-4,
# bf16) on the Psi-0-sized expert, with step counts that fit a few minutes of an H100.
# `python -m psi0_jax.pipeline.demo --task reach --posttrain-config reach_posttrain --finetune-config
# reach_finetune ...` chains them (docs/benchmarks.md has the command and the results).


@TRAIN_CONFIGS.register("reach_posttrain")
def _reach_posttrain() -> TrainConfig:
    posttrain = _posttrain_g1()
    return dataclasses.replace(
        posttrain,
        name="reach_posttrain",
        model=_model("psi0", dtype="bfloat16"),
        data=dataclasses.replace(posttrain.data, path="runs/demo_data/reach", scene_token=True),
        optim=dataclasses.replace(posttrain.optim, warmup_steps=100),
        num_steps=1_500,
        checkpoint_every=1_500,
        init_from="",
    )


@TRAIN_CONFIGS.register("reach_finetune")
def _reach_finetune() -> TrainConfig:
    finetune = _finetune_g1()
    return dataclasses.replace(
        finetune,
        name="reach_finetune",
        data=dataclasses.replace(finetune.data, path="runs/demo_data/reach"),
        optim=dataclasses.replace(finetune.optim, warmup_steps=100),
        num_steps=1_500,
        checkpoint_every=1_500,
        init_from="runs/reach_posttrain",
    )


@TRAIN_CONFIGS.register("posttrain_debug")
def _posttrain_debug() -> TrainConfig:
    # `debug` -> posttrain_debug -> finetune_debug: the same chain at tiny scale on CPU, on a
    # generated g1_36 LeRobot dataset (psi0_jax.data.synthetic_g1) written into the run dir.
    debug = _debug()
    return dataclasses.replace(
        debug,
        name="posttrain_debug",
        data=dataclasses.replace(debug.data, source="synthetic_g1", action_layout="g1_36",
                                 num_synthetic_episodes=5, synthetic_episode_len=48,
                                 chunk_len=16),
        optim=dataclasses.replace(debug.optim, schedule="constant"),
        init_from="runs/debug",
    )


@TRAIN_CONFIGS.register("finetune_debug")
def _finetune_debug() -> TrainConfig:
    posttrain = _posttrain_debug()
    return dataclasses.replace(
        posttrain,
        name="finetune_debug",
        data=dataclasses.replace(posttrain.data, chunk_len=30),
        # As finetune_g1: training-time real-time chunking.
        flow=dataclasses.replace(posttrain.flow, training_rtc=True, rtc_max_delay=8),
        optim=dataclasses.replace(posttrain.optim, schedule="cosine"),
        init_from="runs/posttrain_debug",
    )


def get_train_config(name: str) -> TrainConfig:
    return TRAIN_CONFIGS.get(name)
