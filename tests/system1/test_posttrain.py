"""Joint-space stages on tiny models: g1_36 windows, two NormStats, init from an earlier stage,
the debug -> posttrain -> finetune chain, from-scratch ablation, eval, and the refusals."""

import dataclasses
import os

import jax
import numpy as np
import pytest

from psi0_jax.configs.base import ConfigError
from psi0_jax.configs.registry import get_train_config
from psi0_jax.data.layouts import G1_36, MAX_ACTION_DIM
from psi0_jax.data.lerobot import read_lerobot_dataset
from psi0_jax.data.loader import ChunkDataset, resolve_data_root
from psi0_jax.data.normalize import normalize
from psi0_jax.runs import checkpoints
from psi0_jax.runs.metrics import read_metrics
from psi0_jax.system1 import init_from
from psi0_jax.system1.inference import load_action_expert
from psi0_jax.system1.mmdit import LAYOUT_SPECIFIC_PARAMS
from psi0_jax.system1.trainer import feature_source_for, train

CHAIN_STEPS = 40  # enough for the loss to fall clearly at lr 1e-3


def stage_config(tmp_path, name, run_name=None, **overrides):
    """A registry config with its run dir and data under tmp_path; joint-space stages share one
    generated dataset (the marker lets later stages reuse it)."""
    base = get_train_config(name)
    data_dir = "g1_data" if base.data.joint_space else "egodex_data"
    data = dataclasses.replace(base.data, path=str(tmp_path / data_dir))
    return dataclasses.replace(base, run_dir=str(tmp_path / (run_name or name)), data=data,
                               tensorboard=False, **overrides)


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    """debug (egodex48) -> posttrain_debug (g1_36, chunk 16) -> finetune_debug (chunk 30)."""
    tmp_path = tmp_path_factory.mktemp("stages")
    pretrain = train(stage_config(tmp_path, "debug", num_steps=5, checkpoint_every=5))
    post_config = stage_config(tmp_path, "posttrain_debug", init_from=pretrain.run_dir,
                               num_steps=CHAIN_STEPS, log_every=1, checkpoint_every=CHAIN_STEPS)
    posttrain = train(post_config)
    fine_config = stage_config(tmp_path, "finetune_debug", init_from=posttrain.run_dir,
                               num_steps=CHAIN_STEPS, log_every=1, checkpoint_every=CHAIN_STEPS)
    finetune = train(fine_config)
    return {"tmp": tmp_path, "pretrain": pretrain, "posttrain": posttrain, "finetune": finetune,
            "post_config": post_config, "fine_config": fine_config}


def _assets(result):
    ckpt = checkpoints.Checkpointer(result.checkpoint_dir, read_only=True)
    try:
        return ckpt.restore_assets()
    finally:
        ckpt.close()


def _losses(result):
    return np.array([r["loss"] for r in read_metrics(result.metrics_path)])


def _flat(params):
    return {"/".join(str(getattr(k, "key", k)) for k in path): np.asarray(leaf)
            for path, leaf in jax.tree_util.tree_leaves_with_path(params)}


def test_joint_space_windows_masks_and_two_stats(chain):
    config = chain["post_config"]
    root = config.data.path
    dataset = ChunkDataset.from_config(config.data, root, feature_source_for(config))
    episodes = read_lerobot_dataset(root, expected_layout="g1_36")
    horizon, length = config.data.chunk_len, config.data.synthetic_episode_len
    # Every frame starts a window (padded at the episode end): actions t .. t+H-1, the rows
    # past the last frame repeating it.
    assert len(dataset) == len(episodes) * length
    # Separate statistics: commanded targets are not measured states.
    states = np.concatenate([e.states for e in episodes])
    actions = np.concatenate([e.actions for e in episodes])
    np.testing.assert_allclose(dataset.state_stats.mean, states.mean(0), atol=1e-5)
    np.testing.assert_allclose(dataset.action_stats.mean, actions.mean(0), atol=1e-5)
    assert not np.allclose(dataset.state_stats.std, dataset.action_stats.std)
    with pytest.raises(AttributeError, match="separate"):
        _ = dataset.stats

    batch = dataset.batch_at(2, 6, seed=1)
    dim = G1_36.dim
    assert batch["actions"].shape == (6, horizon, MAX_ACTION_DIM)
    assert batch["action_mask"][:, :dim].all() and not batch["action_mask"][:, dim:].any()
    assert not batch["proprio"][:, dim:].any() and not batch["actions"][..., dim:].any()
    lengths = np.cumsum([0] + [e.num_frames for e in episodes])
    for row, window in enumerate(dataset.window_indices(2, 6, seed=1)):
        episode = episodes[int(dataset.window_episode[window])]
        t = int(dataset.window_starts[window]) - lengths[int(dataset.window_episode[window])]
        np.testing.assert_allclose(
            batch["proprio"][row, :dim], normalize(episode.states[t], dataset.state_stats,
                                                   "zscore"), atol=1e-5)
        rows = np.minimum(np.arange(t, t + horizon), episode.num_frames - 1)
        np.testing.assert_allclose(  # the actions column, from the window's own frame on
            batch["actions"][row, :, :dim],
            normalize(episode.actions[rows], dataset.action_stats, "zscore"), atol=1e-5)


def test_synthetic_g1_data_is_reused_and_foreign_folders_refused(chain, tmp_path):
    config = chain["post_config"].data
    info = os.path.join(config.path, "meta", "info.json")
    stamp = os.path.getmtime(info)
    assert resolve_data_root(config, "unused") == config.path
    assert os.path.getmtime(info) == stamp
    with pytest.raises(ConfigError, match="data.path"):
        resolve_data_root(dataclasses.replace(config, num_synthetic_episodes=2), "unused")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("x")
    with pytest.raises(ConfigError, match="did not write"):
        resolve_data_root(dataclasses.replace(config, path=str(foreign)), "unused")
    with pytest.raises(ConfigError, match="action_layout"):
        dataclasses.replace(config, action_layout="egodex48").validate()


def test_init_from_egodex48_reinitialises_exactly_the_layout_projections(chain):
    config = chain["post_config"]
    source = init_from.open_init_source(config)
    assert source.action_layout == "egodex48"
    # Any params of the right shapes can stand in for a fresh draw: the post-trained ones.
    fresh = load_action_expert(chain["posttrain"].run_dir).params
    merged, record = init_from.initial_params(source, config, fresh)
    pretrained = _flat(load_action_expert(chain["pretrain"].run_dir).params)
    merged, fresh = _flat(merged), _flat(fresh)
    specific = {name for name in merged
                if any(name.startswith("/".join(p) + "/") for p in LAYOUT_SPECIFIC_PARAMS)}
    assert specific == {f"{m}/{w}" for m in ("proprio_in", "action_in", "final_layer/out")
                        for w in ("kernel", "bias")}
    assert sorted(specific) == record["reinitialised"]
    for name, value in merged.items():
        expected = fresh[name] if name in specific else pretrained[name]
        np.testing.assert_array_equal(value, expected, err_msg=name)  # bit-identical
    assert len(merged) > 2 * len(specific)  # the trunk is most of the model
    assert all(not np.array_equal(fresh[n], pretrained[n]) for n in specific if "kernel" in n)
    # The post-training run records where it started and what it re-initialised.
    init = _assets(chain["posttrain"])["init"]
    assert init["from"] == os.path.abspath(chain["pretrain"].checkpoint_dir)
    assert init["action_layout"] == "egodex48" and init["reinitialised"] == sorted(specific)


def test_init_from_the_same_layout_keeps_everything(chain):
    config = chain["fine_config"]
    source = init_from.open_init_source(config)
    fresh = load_action_expert(chain["pretrain"].run_dir).params
    merged, record = init_from.initial_params(source, config, fresh)
    assert record["reinitialised"] == [] and record["action_layout"] == "g1_36"
    posttrained = _flat(load_action_expert(chain["posttrain"].run_dir).params)
    for name, value in _flat(merged).items():
        np.testing.assert_array_equal(value, posttrained[name], err_msg=name)
    assert _assets(chain["finetune"])["init"]["reinitialised"] == []


def test_posttrain_then_finetune_loss_falls_and_beats_scratch(chain):
    post, fine = _losses(chain["posttrain"]), _losses(chain["finetune"])
    assert len(post) == len(fine) == CHAIN_STEPS and np.isfinite(post).all()
    assert post[-10:].mean() < post[:10].mean() - 0.1, post
    assert fine[-10:].mean() < post[:10].mean() - 0.1, fine
    # From scratch (the ablation) on the same batches and flow noise: only the weights differ.
    scratch_config = dataclasses.replace(chain["fine_config"], init_from="", num_steps=5,
                                         run_dir=str(chain["tmp"] / "finetune_scratch"))
    scratch = train(scratch_config)
    assert _assets(scratch)["init"] is None
    from_scratch = _losses(scratch)
    assert np.isfinite(from_scratch).all()
    assert fine[:5].mean() < from_scratch.mean() - 0.1, (fine[:5], from_scratch)


def test_eval_samples_physical_g1_chunks_with_both_stats(chain):
    loaded = load_action_expert(chain["finetune"].run_dir, expected_layout="g1_36")
    assert loaded.chunk_len == 30 and loaded.layout.name == "g1_36"
    assets = _assets(chain["finetune"])
    np.testing.assert_allclose(loaded.state_stats.mean, assets["norm_stats"]["mean"], rtol=1e-6)
    np.testing.assert_allclose(loaded.action_stats.mean, assets["action_norm_stats"]["mean"],
                               rtol=1e-6)
    episodes = read_lerobot_dataset(chain["fine_config"].data.path)
    states = np.stack([e.states[0] for e in episodes[:3]])
    observation = loaded.observe([e.instruction for e in episodes[:3]], states)
    np.testing.assert_allclose(np.asarray(observation["proprio"])[:, :36],
                               normalize(states, loaded.state_stats, "zscore"), atol=1e-5)
    chunk = loaded.act(observation, jax.random.key(0))
    assert chunk.shape == (3, 30, 36) and np.isfinite(chunk).all()
    # Actions come out with the action statistics, not the state ones.
    zero = loaded.to_physical(np.zeros((1, 1, MAX_ACTION_DIM), np.float32))
    np.testing.assert_allclose(zero[0, 0], loaded.action_stats.mean, atol=1e-6)


def test_layout_and_model_mismatches_are_refused(chain, tmp_path):
    with pytest.raises(checkpoints.CheckpointError, match="'egodex48'.*'g1_36'"):
        load_action_expert(chain["pretrain"].run_dir, expected_layout="g1_36")
    with pytest.raises(checkpoints.CheckpointError, match="'g1_36'.*'egodex48'"):
        load_action_expert(chain["finetune"].run_dir, expected_layout="egodex48")
    base = chain["post_config"]
    wider = dataclasses.replace(base, model=dataclasses.replace(base.model, width=96),
                                run_dir=str(tmp_path / "wider"))
    with pytest.raises(checkpoints.CheckpointError, match="model.width: checkpoint has 64"):
        train(wider)
    missing = dataclasses.replace(base, init_from=str(tmp_path / "nowhere"),
                                  run_dir=str(tmp_path / "missing"))
    with pytest.raises(checkpoints.CheckpointError, match="--init-from ''"):
        train(missing)
    assert not (tmp_path / "wider").exists() and not (tmp_path / "missing").exists()
    inside = dataclasses.replace(base, init_from=os.path.join(base.run_dir, "checkpoints"))
    with pytest.raises(ConfigError, match="init_from"):
        inside.validate()


def test_assets_without_both_statistics_are_refused_by_name():
    stats = {"layout": "", "dim": 2, "mean": [0.0, 1.0], "std": [1.0, 2.0],
             "q01": [-1.0, -1.0], "q99": [1.0, 3.0]}
    state, action = checkpoints.stats_from_assets(
        {"norm_stats": stats, "action_norm_stats": stats}, "run")
    np.testing.assert_allclose(action.std, [1.0, 2.0])
    with pytest.raises(checkpoints.CheckpointError, match="action_norm_stats"):
        checkpoints.stats_from_assets({"norm_stats": stats}, "run")
    with pytest.raises(checkpoints.CheckpointError, match="norm_stats"):
        checkpoints.stats_from_assets({}, "run")
