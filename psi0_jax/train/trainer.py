"""The System-1 training run: data, model, sharded train step, metrics and checkpoints.

`train(config)` is what `make pretrain`, `make posttrain` and `make finetune` call; the stages
differ only in their configs (data source and layout, chunk length, schedule, `init_from`). The
jitted step is pure; this module is the thin host loop around it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Any

import jax
import numpy as np
from tqdm import tqdm

from psi0_jax.cli import config_from_cli
from psi0_jax.configs.base import to_dict, to_json
from psi0_jax.configs.registry import TRAIN_CONFIGS
from psi0_jax.configs.system1 import TrainConfig
from psi0_jax.data.loader import ChunkDataset, prefetch_to_device, resolve_data_root
from psi0_jax.data.normalize import NormStats
from psi0_jax.models.action_expert import ActionExpert
from psi0_jax.models.mmdit import count_params
from psi0_jax.system2.text_features import FeatureSource, make_feature_source
from psi0_jax.train import checkpoints, init_from, sharding
from psi0_jax.train.metrics import MetricsWriter, plot_loss
from psi0_jax.train.optimizer import make_optimizer, make_schedule
from psi0_jax.train.run_dir import NonFiniteError, prepare_run_dir
from psi0_jax.train.state import TrainState, create_train_state
from psi0_jax.train.step import jit_train_step, make_train_step

FEATURE_SEED = 0  # the built-in System-2 projection is fixed, so checkpoints stay portable


@dataclasses.dataclass(frozen=True)
class TrainResult:
    run_dir: str
    checkpoint_dir: str
    metrics_path: str
    plot_path: str
    final_step: int
    final_loss: float


def feature_source_for(config: TrainConfig) -> FeatureSource:
    return make_feature_source(
        config.data.feature_source, config.data.num_context_tokens, config.model.context_dim,
        seed=FEATURE_SEED,
    )


def build_dataset(config: TrainConfig, run_dir: str, stats: NormStats | None = None,
                  action_stats: NormStats | None = None) -> ChunkDataset:
    """`stats` normalises states (and task-space actions), `action_stats` joint-space actions."""
    root = resolve_data_root(config.data, run_dir, seed=config.seed)
    if not config.data.joint_space:
        action_stats = None  # task-space actions are future states: they share `stats`
    return ChunkDataset.from_config(config.data, root, feature_source_for(config), stats,
                                    action_stats)


def make_assets(config: TrainConfig, dataset: ChunkDataset, num_params: int,
                init_record: dict[str, Any] | None = None) -> dict[str, Any]:
    features = feature_source_for(config)
    return {
        "config": to_dict(config),
        "action_layout": config.data.action_layout,
        "norm_stats": dataset.state_stats.to_json_dict(),
        "action_norm_stats": dataset.action_stats.to_json_dict(),
        "feature_source": {"name": features.name, "num_tokens": features.num_tokens,
                           "feature_dim": features.feature_dim, "seed": FEATURE_SEED},
        "num_params": num_params,
        # Where the weights started (None: from scratch) and which params were re-initialised.
        "init": init_record,
    }


def _mean_metrics(records: list[dict[str, Any]]) -> dict[str, float]:
    host = jax.device_get(records)
    return {k: float(np.mean([r[k] for r in host])) for k in host[0]}


def train(config: TrainConfig, devices: list[jax.Device] | None = None) -> TrainResult:
    config.validate()  # before anything is allocated or written
    mesh = sharding.make_mesh(config.mesh, devices)
    sharding.check_batch_divisible(config.data.batch_size, mesh)
    # Checked before the run directory is touched, so a wrong path costs nothing.
    init_source = (init_from.open_init_source(config)
                   if config.init_from and not config.resume else None)
    run_dir = prepare_run_dir(config.resolved_run_dir, config.overwrite, config.resume)
    ckpt = checkpoints.Checkpointer(os.path.join(run_dir, "checkpoints"), config.keep_checkpoints)

    restored_assets = None
    init_record = None  # what the assets record about the starting weights
    if config.resume:
        restored_assets = ckpt.restore_assets()
        saved = checkpoints.config_from_assets(restored_assets, ckpt.directory)
        checkpoints.check_model_matches(saved.model, config.model, ckpt.directory)
        init_record = restored_assets.get("init")
    state_stats, action_stats = (checkpoints.stats_from_assets(restored_assets, ckpt.directory)
                                 if restored_assets else (None, None))
    dataset = build_dataset(config, run_dir, state_stats, action_stats)
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        f.write(to_json(config))

    expert = ActionExpert(config.model, config.flow)
    optimizer = make_optimizer(config.optim, config.num_steps)
    root_key = jax.random.key(config.seed)
    init_key, train_key = jax.random.split(root_key)
    del root_key

    def init_params(key):
        return expert.init(key, config.data.chunk_len, config.data.num_context_tokens)

    def init_state(key):
        return create_train_state(init_params(key), optimizer)

    abstract_state = jax.eval_shape(init_state, init_key)
    state_shardings = sharding.tree_shardings(mesh, abstract_state)
    if config.resume:
        target = jax.tree.map(
            lambda leaf, s: jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=s),
            abstract_state, state_shardings,
        )
        state: TrainState = ckpt.restore_train_state(target)
    elif init_source is None:
        state = jax.jit(init_state, out_shardings=state_shardings)(init_key)
    else:
        # Fresh params (the same draw as a from-scratch run) supply whatever the source lacks.
        fresh = jax.jit(init_params, out_shardings=state_shardings.params)(init_key)
        params, init_record = init_from.initial_params(init_source, config, fresh)
        state = jax.jit(lambda p: create_train_state(p, optimizer),
                        out_shardings=state_shardings)(params)
        print(f"[psi0_jax] init from {init_source.checkpoint_dir} step {init_source.step} "
              f"({init_source.action_layout}); re-initialised: "
              f"{', '.join(init_record['reinitialised']) or 'nothing'}")
    num_params = count_params(state.params)
    assets = make_assets(config, dataset, num_params, init_record)

    step_fn = jit_train_step(
        make_train_step(expert, optimizer, config.optim.ema_decay), mesh, abstract_state
    )
    schedule = make_schedule(config.optim, config.num_steps)
    start_step = int(state.step)
    writer = MetricsWriter(run_dir, resume_step=start_step if config.resume else None,
                           tensorboard=config.tensorboard)
    batches = prefetch_to_device(
        dataset.batches(config.data.batch_size, seed=config.seed, start_step=start_step),
        config.data.prefetch, sharding.batch_sharding(mesh),
    )
    print(f"[psi0_jax] {config.name}: {num_params:,} parameters, {len(dataset):,} chunks, "
          f"mesh {dict(mesh.shape)}, steps {start_step}->{config.num_steps}, run dir {run_dir}")

    def stop_if_nonfinite() -> None:
        bad_step = int(state.nonfinite_step)
        if bad_step >= 0:
            last = ckpt.latest_step()
            raise NonFiniteError(
                f"non-finite loss or gradient at step {bad_step}; stopped. Last good checkpoint: "
                f"{'none' if last is None else f'step {last}'} in {ckpt.directory}"
            )

    pending: list[dict[str, Any]] = []
    last_loss = float("nan")
    window_start = time.perf_counter()
    bar = tqdm(total=config.num_steps, initial=start_step, unit="step",
               disable=not config.progress_bar, dynamic_ncols=True)
    try:
        for step in range(start_step, config.num_steps):
            state, metrics = step_fn(state, next(batches), train_key)
            pending.append(metrics)
            done = step + 1
            if done % config.log_every == 0 or done == config.num_steps:
                averaged = _mean_metrics(pending)
                stop_if_nonfinite()
                elapsed = time.perf_counter() - window_start
                averaged["samples_per_second"] = len(pending) * config.data.batch_size / elapsed
                averaged["learning_rate"] = float(schedule(done))
                writer.write(done, averaged)
                last_loss = averaged["loss"]
                bar.set_postfix(loss=f"{last_loss:.4f}",
                                samples_s=f"{averaged['samples_per_second']:.0f}")
                pending, window_start = [], time.perf_counter()
            if done % config.checkpoint_every == 0 or done == config.num_steps:
                stop_if_nonfinite()
                ckpt.save(done, state, state.ema_params, {**assets, "step": done})
            bar.update(1)
    finally:
        bar.close()
        writer.close()
        ckpt.close()

    plot_path = plot_loss(writer.path, os.path.join(run_dir, "loss.png"))
    with open(os.path.join(run_dir, "summary.json"), "w") as f:
        json.dump({"final_step": config.num_steps, "final_loss": last_loss,
                   "num_params": num_params}, f, indent=2)
    return TrainResult(run_dir, ckpt.directory, writer.path, plot_path, config.num_steps, last_loss)


def train_from_cli(default_config: str, prog: str, argv: list[str] | None = None) -> TrainResult:
    """What every System-1 entry point does: pick a registry config, override fields, train."""
    config = config_from_cli(TRAIN_CONFIGS, default_config, argv, prog=prog)
    result = train(config)
    print(f"[psi0_jax] done: step {result.final_step}, loss {result.final_loss:.4f}")
    print(f"  checkpoints: {result.checkpoint_dir}")
    print(f"  metrics:     {result.metrics_path}")
    print(f"  loss plot:   {result.plot_path}")
    return result
