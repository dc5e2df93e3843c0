"""System-1 with `model.rope_3d` trained on points3d (data.feature_source points3d): the loader's
hand positions, System-2's context positions, a few train steps, and the checkpoint in the
closed loop, whose observation carries the same positions (the hands from the robot's state)."""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psi0_jax.configs.base import ConfigError
from psi0_jax.data.layouts import G1_36
from psi0_jax.data.loader import CONTEXT_POSITIONS_KEY, HAND_POSITIONS_KEY, IMAGES_KEY
from psi0_jax.data.normalize import unnormalize
from psi0_jax.envs.g1.hand_kinematics import default_hand_kinematics, hand_positions_of_g1_36
from psi0_jax.pipeline import context
from psi0_jax.pipeline.closed_loop import Pipeline, PipelineError, check_positions_source
from psi0_jax.pipeline.executors import SynchronousExecutor
from psi0_jax.runs import checkpoints
from psi0_jax.system1 import trainer
from psi0_jax.system1.inference import load_action_expert
from psi0_jax.system1.vision_context import build_frozen_system2, encode_batch
from tests.system1.test_points3d_context import points_config, write_dataset

NUM_WORDS = 4  # points_config's system2.num_tokens


def rope_config(path: str, run_dir: str, num_steps: int = 6):
    config = points_config(path, run_dir)
    return dataclasses.replace(
        config, name="posttrain_rope_3d_test", num_steps=num_steps, log_every=1,
        checkpoint_every=num_steps, model=dataclasses.replace(config.model, rope_3d=True),
        optim=dataclasses.replace(config.optim, learning_rate=3e-3))


@pytest.fixture(scope="module")
def rope_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rope_3d")
    config = rope_config(write_dataset(tmp / "data", depth=True), str(tmp / "run"))
    return config, trainer.train(config)


def test_batches_carry_hand_and_context_positions(rope_run):
    config, result = rope_run
    dataset = trainer.build_dataset(config, result.run_dir)
    batch = dataset.batch_at(0, 4, seed=0)
    # The hands of each window's proprio frame, from its raw arm joints (the statistics
    # undo the normalisation of the proprio the batch carries).
    hands = batch[HAND_POSITIONS_KEY]
    assert hands.shape == (4, 2, 3) and hands.dtype == np.float32
    raw = unnormalize(batch["proprio"][:, :G1_36.dim], dataset.state_stats,
                      config.data.normalization)
    np.testing.assert_allclose(hands, hand_positions_of_g1_36(default_hand_kinematics(), raw),
                               atol=1e-4)
    frozen = build_frozen_system2(config.system2, dataset.instruction_table)
    encoded = jax.jit(lambda p, t, b: encode_batch(frozen.source, p, t, b, positions=True))(
        frozen.params, frozen.token_ids, batch)
    positions = np.asarray(encoded[CONTEXT_POSITIONS_KEY])
    assert positions.shape == (4, 12, 3)
    np.testing.assert_array_equal(positions[:, :NUM_WORDS], 0.0)  # the words: torso origin
    assert np.abs(positions[:, NUM_WORDS:]).max() > 0.1
    assert HAND_POSITIONS_KEY in encoded and IMAGES_KEY not in encoded


def test_rope_3d_trains_and_its_checkpoint_records_it(rope_run):
    config, result = rope_run
    assert math.isfinite(result.final_loss)
    with open(result.metrics_path) as f:
        records = [json.loads(line) for line in f if line.strip()]
    assert len(records) == config.num_steps
    assert all(math.isfinite(r["grad_norm"]) and r["grad_norm"] > 0 for r in records)
    system1 = load_action_expert(result.run_dir)
    assert system1.expert.model_config.rope_3d
    assert context.trained_choice(system1) == "points3d"
    assets = checkpoints.Checkpointer(result.checkpoint_dir, read_only=True).restore_assets()
    assert assets["config"]["model"]["rope_3d"] is True


def test_without_points3d_the_run_is_refused(tmp_path):
    config = rope_config("data/x", str(tmp_path / "run"))
    config.validate()
    text = dataclasses.replace(config, data=dataclasses.replace(
        config.data, feature_source="text_projection", images=False, depth=False))
    with pytest.raises(ConfigError, match=r"model\.rope_3d.*data\.feature_source="
                                          r"'text_projection'.*points3d"):
        text.validate()


def test_the_closed_loop_observation_carries_the_positions(rope_run, reach_task):
    """The loop's System-1 observation: points3d's positions beside its tokens and the hands
    from the robot's raw g1_36 state; one chunk sampled from it, as a rollout samples."""
    config, result = rope_run
    system1 = load_action_expert(result.run_dir, expected_layout="g1_36")
    pipeline = Pipeline(reach_task, system1, SynchronousExecutor(replan_every=4))
    assert pipeline.system2.choice == "points3d"
    dataset = trainer.build_dataset(config, result.run_dir)
    batch = dataset.batch_at(0, 2, seed=0)
    token_ids = jnp.asarray(pipeline.system2.token_ids[[0, 1]])
    points = pipeline.system2.source.encode_points(pipeline.system2.params, batch[IMAGES_KEY],
                                                   token_ids, depth=batch["depth"])
    states = np.random.default_rng(0).normal(size=(2, G1_36.dim)).astype(np.float32)
    observation = pipeline.observation({"state": jnp.asarray(states)}, points)
    np.testing.assert_array_equal(observation[CONTEXT_POSITIONS_KEY], points.positions)
    np.testing.assert_allclose(
        observation[HAND_POSITIONS_KEY],
        hand_positions_of_g1_36(default_hand_kinematics(), states), atol=1e-6)
    chunks = pipeline._sample_chunks(system1.params, observation,
                                     jax.random.split(jax.random.key(0), 2))
    assert chunks.shape == (2, config.data.chunk_len, system1.expert.model_config.action_dim)
    assert np.isfinite(np.asarray(chunks)).all()
    # A System-2 without 3D positions is refused for this System-1.
    blind = dataclasses.replace(pipeline.system2, choice="qwen3_vl", source=object())
    with pytest.raises(PipelineError, match=r"model\.rope_3d.*--system2 points3d"):
        check_positions_source(system1, blind)


@pytest.mark.slow
def test_closed_loop_rollout_with_rope_3d(rope_run, reach_task):
    _, result = rope_run
    system1 = load_action_expert(result.run_dir, expected_layout="g1_36")
    pipeline = Pipeline(reach_task, system1, SynchronousExecutor(replan_every=4))
    records = jax.device_get(pipeline.rollout(jax.random.PRNGKey(1), 2, 6))
    assert np.isfinite(records["actions"]).all()


