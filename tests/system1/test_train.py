"""The run loop on the `debug` config: train, checkpoint, resume, refuse, stop on NaN."""

import dataclasses
import json
import os
import shutil

import jax
import numpy as np
import pytest

from psi0_jax.configs.registry import get_train_config
from psi0_jax.runs import checkpoints
from psi0_jax.runs.metrics import read_metrics
from psi0_jax.runs.run_dir import NonFiniteError, RunDirExistsError
from psi0_jax.system1.inference import load_action_expert
from psi0_jax.system1.trainer import train


def debug_config(tmp_path, name, **overrides):
    base = get_train_config("debug")
    data = dataclasses.replace(base.data, path=str(tmp_path / "data"))
    return dataclasses.replace(base, run_dir=str(tmp_path / name), data=data,
                               tensorboard=False, **overrides)


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("train")
    config = debug_config(tmp_path, "full", num_steps=8, log_every=1, checkpoint_every=4)
    return tmp_path, config, train(config)


def test_run_writes_checkpoints_metrics_and_plot(full_run):
    _, _, result = full_run
    records = read_metrics(result.metrics_path)
    assert [r["step"] for r in records] == list(range(1, 9))
    assert all(np.isfinite(r["loss"]) for r in records)
    assert os.path.exists(result.plot_path)
    assert json.load(open(os.path.join(result.run_dir, "config.json")))["num_steps"] == 8
    ckpt = checkpoints.Checkpointer(result.checkpoint_dir, read_only=True)
    assert ckpt.all_steps() == [4, 8]
    assets = ckpt.restore_assets()
    assert assets["action_layout"] == "egodex48"
    assert assets["config"]["num_steps"] == 8
    assert len(assets["norm_stats"]["mean"]) == 48


def _killed_after_step_4(tmp_path, result, name):
    """A copy of the finished run as a kill after step 4 would leave it, including a save of
    step 8 cut off half-way (orbax's temporary folder, never renamed)."""
    copy = tmp_path / name
    shutil.copytree(result.run_dir, copy)
    ckpt_dir = copy / "checkpoints"
    shutil.move(ckpt_dir / "8", ckpt_dir / "8.orbax-checkpoint-tmp-1700000000")
    (ckpt_dir / "8.orbax-checkpoint-tmp-1700000000" / "params").mkdir(exist_ok=True)
    return copy


def test_a_half_written_save_leaves_the_last_complete_checkpoint(full_run):
    tmp_path, _, result = full_run
    copy = _killed_after_step_4(tmp_path, result, "killed")
    ckpt = checkpoints.Checkpointer(str(copy / "checkpoints"), read_only=True)
    assert ckpt.latest_step() == 4
    assert ckpt.restore_assets()["step"] == 4


def test_resume_continues_the_same_loss_curve(full_run):
    tmp_path, config, result = full_run
    copy = _killed_after_step_4(tmp_path, result, "resumed")
    resumed = train(dataclasses.replace(config, run_dir=str(copy), resume=True))
    uninterrupted = {r["step"]: r["loss"] for r in read_metrics(result.metrics_path)}
    continued = {r["step"]: r["loss"] for r in read_metrics(resumed.metrics_path)}
    assert sorted(continued) == list(range(1, 9))  # the curve continues, no repeated stretch
    for step in range(5, 9):
        np.testing.assert_allclose(continued[step], uninterrupted[step], rtol=1e-5)
    a = load_action_expert(result.run_dir).params
    b = load_action_expert(str(copy)).params
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)


def test_overwrite_is_refused_without_the_flag(full_run):
    _, config, result = full_run
    before = sorted(os.listdir(result.checkpoint_dir))
    with pytest.raises(RunDirExistsError, match="--overwrite"):
        train(config)
    assert sorted(os.listdir(result.checkpoint_dir)) == before


def test_eval_rebuilds_from_the_checkpoint_alone(full_run):
    _, _, result = full_run
    loaded = load_action_expert(result.run_dir)
    assert loaded.step == 8
    observation = loaded.observe(["pick up the cup", "open the drawer"],
                                 np.zeros((2, 48), np.float32))
    chunk = loaded.act(observation, jax.random.key(0))
    assert chunk.shape == (2, loaded.chunk_len, 48)
    assert np.all(np.isfinite(chunk))
    with pytest.raises(checkpoints.CheckpointError, match="g1_36"):
        load_action_expert(result.run_dir, expected_layout="g1_36")
    # Paired streams at load time: the weights converted once, the same chunks.
    paired = load_action_expert(result.run_dir, paired_streams=True)
    assert paired.expert.paired_streams and not loaded.expert.paired_streams
    np.testing.assert_allclose(paired.act(observation, jax.random.key(0)), chunk,
                               rtol=1e-4, atol=1e-4)


def test_nonfinite_loss_stops_and_keeps_the_last_good_checkpoint(full_run):
    tmp_path, _, _ = full_run
    # An absurd learning rate without clipping sends the weights to inf after the first update.
    config = debug_config(tmp_path, "nan", num_steps=6, log_every=1, checkpoint_every=1)
    config = dataclasses.replace(config, optim=dataclasses.replace(
        config.optim, learning_rate=1e36, warmup_steps=0, grad_clip_norm=0.0, schedule="constant"))
    with pytest.raises(NonFiniteError, match=r"at step \d+") as error:
        train(config)
    ckpt = checkpoints.Checkpointer(str(tmp_path / "nan" / "checkpoints"), read_only=True)
    last = ckpt.latest_step()
    assert last is not None and f"step {last}" in str(error.value)
    loaded = load_action_expert(str(tmp_path / "nan"))
    assert all(np.all(np.isfinite(np.asarray(p))) for p in jax.tree.leaves(loaded.params))
