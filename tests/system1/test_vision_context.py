"""System-1 trained on Qwen3-VL features of the demonstrations' frames (data.feature_source
qwen3_vl): a few train steps on a tiny LeRobot dataset with a camera column, the features equal
to the closed loop's for the same frame and instruction, the checkpoint's System-2 round trip,
and the refusals."""

from __future__ import annotations

import dataclasses
import json
import math
import os

import jax
import numpy as np
import pytest

from psi0_jax.configs.base import ConfigError
from psi0_jax.configs.registry import get_train_config
from psi0_jax.configs.system2 import System2Config
from psi0_jax.data.episodes import JointEpisode
from psi0_jax.data.layouts import G1_36
from psi0_jax.data.lerobot import write_lerobot_dataset
from psi0_jax.data.loader import IMAGES_KEY, INSTRUCTION_IDS_KEY
from psi0_jax.pipeline import context
from psi0_jax.runs import checkpoints
from psi0_jax.system1 import trainer
from psi0_jax.system1.inference import load_action_expert
from psi0_jax.system1.vision_context import build_frozen_system2, encode_batch
from psi0_jax.system2.features import params_fingerprint

SIZE = 32  # the tiny preset's smallest frame: one merged image token
INSTRUCTIONS = ("touch the red target", "reach the target")
LENGTHS = (14, 12)


def frames(num_frames: int, seed: int) -> np.ndarray:
    rows, cols = np.mgrid[0:SIZE, 0:SIZE]
    return np.asarray([np.stack([(cols * 4 + 7 * k + 40 * seed) % 200 + 20,
                                 rows * 4 + 30 + 10 * seed,
                                 np.full_like(rows, 50 + 5 * k)], -1)
                       for k in range(num_frames)], np.uint8)


def write_dataset(root, images: bool) -> str:
    rng = np.random.default_rng(0)
    episodes = [JointEpisode(path=f"demo_{i}", states=rng.normal(size=(n, G1_36.dim)),
                             actions=rng.normal(size=(n, G1_36.dim)), instruction=text,
                             layout="g1_36", fps=30.0, images=frames(n, i) if images else None)
                for i, (n, text) in enumerate(zip(LENGTHS, INSTRUCTIONS, strict=True))]
    return str(write_lerobot_dataset(root, episodes, "v3.0"))


def vlm_config(path: str, run_dir: str):
    base = get_train_config("posttrain_debug")
    system2 = System2Config(source="qwen3_vl", image_height=SIZE, image_width=SIZE,
                            text_buckets=(96,), feature_dim=base.model.context_dim, seed=3)
    return dataclasses.replace(
        base, name="posttrain_vlm_test", run_dir=run_dir, init_from="", num_steps=2,
        log_every=1, checkpoint_every=2, tensorboard=False, progress_bar=False, system2=system2,
        optim=dataclasses.replace(base.optim, warmup_steps=1),
        data=dataclasses.replace(base.data, source="lerobot", path=path, chunk_len=8,
                                 batch_size=2, prefetch=0, images=True, image_height=SIZE,
                                 image_width=SIZE, feature_source="qwen3_vl",
                                 num_context_tokens=96))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("vlm")
    config = vlm_config(write_dataset(tmp / "data", images=True), str(tmp / "run"))
    return config, trainer.train(config)


def test_train_steps_give_a_finite_loss_and_record_the_frozen_system2(run):
    config, result = run
    assert math.isfinite(result.final_loss)
    assets = checkpoints.Checkpointer(result.checkpoint_dir, read_only=True).restore_assets()
    recorded = assets["feature_source"]
    assert recorded["name"] == "qwen3_vl" and recorded["num_tokens"] == 96
    assert recorded["system2"]["seed"] == 3 and recorded["system2"]["preset"] == "tiny"
    # System-2 rebuilt from the config alone has the weights the run encoded with: the steps
    # changed nothing of it.
    rebuilt = build_frozen_system2(config.system2, INSTRUCTIONS)
    assert recorded["fingerprint"] == rebuilt.fingerprint
    with open(result.metrics_path) as f:
        losses = [json.loads(line)["loss"] for line in f if line.strip()]
    assert len(losses) == 2 and all(math.isfinite(v) for v in losses)


def test_checkpoint_round_trip_gives_qwen3_vl(run):
    config, result = run
    system1 = load_action_expert(result.run_dir)
    assert context.trained_choice(system1) == "qwen3_vl"
    assert system1.system2 == config.system2 and system1.features is None
    with pytest.raises(ValueError, match="closed loop"):
        system1.observe(["touch the red target"], np.zeros((1, G1_36.dim)))


def test_training_features_equal_the_closed_loops(run):
    """The same frame and instruction through the training path (loader batch, instruction
    table, encode_batch) and through the closed loop's System-2 as `make eval` builds it from
    the checkpoint: bit-identical context tokens and mask."""
    config, result = run
    dataset = trainer.build_dataset(config, result.run_dir)
    batch = dataset.batch_at(0, 4, seed=0)
    frozen = build_frozen_system2(config.system2, dataset.instruction_table)
    before = params_fingerprint(frozen.params)
    trained = jax.jit(lambda p, t, b: encode_batch(frozen.source, p, t, b))(
        frozen.params, frozen.token_ids, batch)
    assert set(trained) == {"context_tokens", "context_mask", "proprio", "actions", "action_mask",
                            "action_weight"}
    assert params_fingerprint(frozen.params) == before

    system1 = load_action_expert(result.run_dir)
    loop = context.make_loop_system2("qwen3_vl", system1, INSTRUCTIONS)
    assert loop.camera is not None and (loop.camera.height, loop.camera.width) == (SIZE, SIZE)
    rows = [INSTRUCTIONS.index(dataset.instruction_table[i]) for i in batch[INSTRUCTION_IDS_KEY]]
    # ClosedLoop.context: the camera frame at the source's size and the episode's token row.
    tokens, mask = jax.jit(loop.source.encode)(loop.params, batch[IMAGES_KEY],
                                               loop.token_ids[np.asarray(rows)])
    np.testing.assert_array_equal(np.asarray(trained["context_mask"]), np.asarray(mask))
    np.testing.assert_array_equal(np.asarray(trained["context_tokens"]), np.asarray(tokens))
    assert np.asarray(mask).sum(axis=1).min() > 0


def test_another_system2_is_refused_naming_the_field(run):
    config, result = run
    system1 = load_action_expert(result.run_dir)
    for field, value in (("feature_dim", 32), ("seed", 4), ("text_buckets", (128,))):
        other = dataclasses.replace(config.system2, **{field: value})
        with pytest.raises(context.System2Error, match=rf"'system2\.{field}'.*trained on"):
            context.make_loop_system2("qwen3_vl", system1, INSTRUCTIONS, other)
    with pytest.raises(context.System2Error, match="fingerprint"):
        context.make_loop_system2("qwen3_vl", dataclasses.replace(
            system1, system2_fingerprint="0" * 32), INSTRUCTIONS)
    with pytest.raises(context.System2Error, match="no text stand-in"):
        context.make_loop_system2("text", system1, INSTRUCTIONS)


def test_a_dataset_without_the_camera_is_refused(tmp_path):
    path = write_dataset(tmp_path / "blind", images=False)
    config = vlm_config(path, str(tmp_path / "run"))
    with pytest.raises(ConfigError, match=rf"{path}.*observation\.images\.head.*qwen3_vl.*"
                                          r"make demos ARGS=\"--camera\""):
        trainer.train(config)
    assert not os.path.exists(os.path.join(tmp_path, "run", "checkpoints", "2"))


def test_config_checks_name_the_field(tmp_path):
    config = vlm_config("data/x", str(tmp_path / "run"))
    config.validate()
    bad = {"data.images": dataclasses.replace(config, data=dataclasses.replace(
               config.data, images=False)),
           "data.num_context_tokens": dataclasses.replace(config, data=dataclasses.replace(
               config.data, num_context_tokens=8)),
           "system2.feature_dim": dataclasses.replace(config, system2=dataclasses.replace(
               config.system2, feature_dim=16)),
           "data.image_height": dataclasses.replace(config, data=dataclasses.replace(
               config.data, image_height=64, image_width=64))}
    for field, wrong in bad.items():
        with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
            wrong.validate()


@pytest.mark.slow
def test_camera_demos_to_a_qwen3_vl_closed_loop(tmp_path):
    """End to end on the debug reach task: two short camera demonstrations recorded at the
    System-2 size, a few post-training steps on their Qwen3-VL features, then `make eval`'s
    closed loop, whose System-2 defaults to the checkpoint's own."""
    from psi0_jax.configs.tasks import get_task_config  # noqa: PLC0415 - MJX only here
    from psi0_jax.pipeline import evaluate as eval_pipeline  # noqa: PLC0415
    from psi0_jax.pipeline import record_demos  # noqa: PLC0415

    entry = get_task_config("debug")
    recording = dataclasses.replace(
        entry.recording, num_episodes=2, episode_steps=30, only_successful=False, camera=True,
        camera_view=dataclasses.replace(entry.recording.camera_view, width=SIZE, height=SIZE,
                                        rows_per_block=8))
    recorded = record_demos.record_dataset(dataclasses.replace(entry, recording=recording),
                                           str(tmp_path / "demos"), seed=1)
    config = vlm_config(recorded.root, str(tmp_path / "system1"))
    result = trainer.train(config)
    assert math.isfinite(result.final_loss)
    out = tmp_path / "eval"
    eval_pipeline.main(["--system1", result.run_dir, "--episodes", "2", "--steps", "6",
                        "--replan-every", "3", "--no-render", "--out-dir", str(out)])
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["run"]["system2"] == "qwen3_vl" and saved["run"]["system2_trained"] == "qwen3_vl"
