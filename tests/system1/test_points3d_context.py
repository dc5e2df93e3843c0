"""System-1 trained on points3d's scene tokens (data.feature_source points3d): a few train steps
on a tiny LeRobot dataset with RGB and depth columns, the checkpoint's System-2 round trip, the
training features equal to the closed loop's source for the same frame, and the refusals."""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np
import pytest

from psi0_jax.configs.base import ConfigError
from psi0_jax.configs.registry import get_train_config
from psi0_jax.configs.system2 import System2Config
from psi0_jax.data.episodes import JointEpisode
from psi0_jax.data.layouts import G1_36
from psi0_jax.data.lerobot import write_lerobot_dataset
from psi0_jax.data.loader import DEPTH_KEY, IMAGES_KEY, INSTRUCTION_IDS_KEY
from psi0_jax.pipeline import context
from psi0_jax.runs import checkpoints
from psi0_jax.system1 import trainer
from psi0_jax.system1.inference import load_action_expert
from psi0_jax.system1.vision_context import build_frozen_system2, encode_batch

SIZE = 16
INSTRUCTIONS = ("touch the red target", "reach the target")
LENGTHS = (12, 10)


def frames(num_frames: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """RGB and a floor's depth, with a box drifting through the view."""
    rows, cols = np.mgrid[0:SIZE, 0:SIZE]
    rgb, depth = [], []
    for k in range(num_frames):
        box = (np.abs(cols - (4 + k % 8)) < 3) & (np.abs(rows - 9) < 3)
        rgb.append(np.stack([np.where(box, 220, 60 + 3 * rows), np.full_like(rows, 40 + seed),
                             np.full_like(rows, 90)], -1))
        depth.append(np.where(box, 0.6, 0.5 + 2.0 * (1 - rows / SIZE)))
    return np.asarray(rgb, np.uint8), np.asarray(depth, np.float32)


def write_dataset(root, depth: bool) -> str:
    rng = np.random.default_rng(0)
    episodes = []
    for i, (n, text) in enumerate(zip(LENGTHS, INSTRUCTIONS, strict=True)):
        rgb, z = frames(n, i)
        episodes.append(JointEpisode(path=f"demo_{i}", states=rng.normal(size=(n, G1_36.dim)),
                                     actions=rng.normal(size=(n, G1_36.dim)), instruction=text,
                                     layout="g1_36", fps=30.0, images=rgb,
                                     depth=z if depth else None))
    return str(write_lerobot_dataset(root, episodes, "v3.0"))


def points_config(path: str, run_dir: str):
    base = get_train_config("posttrain_debug")
    system2 = System2Config(source="points3d", image_height=SIZE, image_width=SIZE,
                            feature_dim=base.model.context_dim, num_tokens=4, num_points=8,
                            num_candidates=64, seed=2)
    return dataclasses.replace(
        base, name="posttrain_points3d_test", run_dir=run_dir, init_from="", num_steps=2,
        log_every=1, checkpoint_every=2, tensorboard=False, progress_bar=False, system2=system2,
        optim=dataclasses.replace(base.optim, warmup_steps=1),
        data=dataclasses.replace(base.data, source="lerobot", path=path, chunk_len=8,
                                 batch_size=2, prefetch=0, images=True, depth=True,
                                 image_height=SIZE, image_width=SIZE,
                                 feature_source="points3d", num_context_tokens=12))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("points3d")
    config = points_config(write_dataset(tmp / "data", depth=True), str(tmp / "run"))
    return config, trainer.train(config)


def test_train_steps_record_the_points3d_system2_and_round_trip(run):
    config, result = run
    assert math.isfinite(result.final_loss)
    assets = checkpoints.Checkpointer(result.checkpoint_dir, read_only=True).restore_assets()
    recorded = assets["feature_source"]
    assert recorded["name"] == "points3d" and recorded["num_tokens"] == 12
    rebuilt = build_frozen_system2(config.system2, INSTRUCTIONS)
    assert recorded["fingerprint"] == rebuilt.fingerprint
    system1 = load_action_expert(result.run_dir)
    assert context.trained_choice(system1) == "points3d"
    assert system1.system2 == config.system2 and system1.features is None


def test_training_features_equal_the_closed_loops(run):
    """The same frame, depth and instruction through the training path and through the closed
    loop's System-2 rebuilt from the checkpoint: bit-identical tokens and mask."""
    config, result = run
    dataset = trainer.build_dataset(config, result.run_dir)
    batch = dataset.batch_at(0, 4, seed=0)
    assert batch[DEPTH_KEY].shape == (4, SIZE, SIZE)
    frozen = build_frozen_system2(config.system2, dataset.instruction_table)
    trained = jax.jit(lambda p, t, b: encode_batch(frozen.source, p, t, b))(
        frozen.params, frozen.token_ids, batch)
    assert set(trained) == {"context_tokens", "context_mask", "proprio", "actions", "action_mask",
                            "action_weight"}
    system1 = load_action_expert(result.run_dir)
    loop = context.make_loop_system2("points3d", system1, INSTRUCTIONS)
    assert loop.needs_depth and (loop.camera.height, loop.camera.width) == (SIZE, SIZE)
    rows = [INSTRUCTIONS.index(dataset.instruction_table[i]) for i in batch[INSTRUCTION_IDS_KEY]]
    tokens, mask = jax.jit(loop.source.encode)(loop.params, batch[IMAGES_KEY],
                                               loop.token_ids[np.asarray(rows)],
                                               depth=batch[DEPTH_KEY])
    np.testing.assert_array_equal(np.asarray(trained["context_mask"]), np.asarray(mask))
    np.testing.assert_array_equal(np.asarray(trained["context_tokens"]), np.asarray(tokens))
    assert np.asarray(mask)[:, 4:].all()
    # Another System-2 config than the recorded one is refused, naming the field.
    other = dataclasses.replace(config.system2, num_points=6)
    with pytest.raises(context.System2Error, match=r"'system2\.num_points'.*trained on"):
        context.make_loop_system2("points3d", system1, INSTRUCTIONS, other)
    with pytest.raises(context.System2Error, match="points3d System-2.*fingerprint"):
        context.make_loop_system2("points3d", dataclasses.replace(
            system1, system2_fingerprint="0" * 32), INSTRUCTIONS)


def test_a_dataset_without_depth_is_refused(tmp_path):
    path = write_dataset(tmp_path / "flat", depth=False)
    config = points_config(path, str(tmp_path / "run"))
    with pytest.raises(ConfigError, match=rf"'data\.depth'.*{path}.*head_depth.*"
                                          r"make demos ARGS=\"--camera --depth\""):
        trainer.train(config)


def test_config_checks_name_the_field(tmp_path):
    config = points_config("data/x", str(tmp_path / "run"))
    config.validate()
    bad = {"data.depth": dataclasses.replace(config, data=dataclasses.replace(
               config.data, depth=False)),
           "data.num_context_tokens": dataclasses.replace(config, data=dataclasses.replace(
               config.data, num_context_tokens=8)),
           "system2.source": dataclasses.replace(config, system2=dataclasses.replace(
               config.system2, source="qwen3_vl"))}
    for field, wrong in bad.items():
        with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
            wrong.validate()
