"""System-0's run loop on the toy env: artefacts, exact resume, overwrite refusal, the
non-finite stop, policy loading from the checkpoint directory alone; one tiny G1 run (slow)."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psi0_jax.configs.base import ConfigError, from_dict, to_dict
from psi0_jax.configs.ppo import PPO_CONFIGS
from psi0_jax.configs.rl import RL_CONFIGS, EvalConfig, RLConfig, get_rl_config
from psi0_jax.envs.wrappers import WORLD_MODEL
from psi0_jax.runs.checkpoints import Checkpointer
from psi0_jax.runs.cli import config_from_cli
from psi0_jax.runs.metrics import read_metrics
from psi0_jax.runs.provenance import git_revision
from psi0_jax.system0 import checkpoint as rl_checkpoint
from psi0_jax.system0 import export as rl_export
from psi0_jax.system0 import ppo
from psi0_jax.system0 import train as rl_train
from psi0_jax.system0.evaluate import evaluate_run
from psi0_jax.system0.toy_envs import PointMassReach, WorldParameterPointMass, randomize_max_accel

NUM_UPDATES = 4


def small_config(run_dir: str, **overrides) -> RLConfig:
    """The point-mass task at a size that compiles and runs in a few seconds."""
    ppo_config = dataclasses.replace(
        PPO_CONFIGS.get("point_mass"), num_envs=8, unroll_length=10, episode_length=20,
        num_updates=NUM_UPDATES, update_epochs=2, num_minibatches=2, actor_hidden_sizes=(16,),
        critic_hidden_sizes=(16,))
    config = RLConfig(name="test", env_name="point_mass", ppo=ppo_config,
                      evaluation=EvalConfig(at_end=False), run_dir=run_dir, updates_per_call=2,
                      log_every=2, checkpoint_every=2, keep_checkpoints=5)
    return dataclasses.replace(config, **overrides)


def with_updates(config: RLConfig, num_updates: int, **overrides) -> RLConfig:
    return dataclasses.replace(config, ppo=dataclasses.replace(config.ppo, num_updates=num_updates),
                               **overrides)


class NaNRewardPointMass(PointMassReach):
    """Same observations and actions as the point mass, but every reward is NaN."""

    def step(self, state, action):
        stepped = super().step(state, action)
        return stepped.replace(reward=stepped.reward * jnp.nan)


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    run_dir = str(tmp_path_factory.mktemp("rl") / "full")
    config = small_config(run_dir)
    return config, rl_train.train(config)


def _records(run_dir: str) -> dict[int, dict[str, float]]:
    return {int(r["step"]): r for r in read_metrics(os.path.join(run_dir, "metrics.jsonl"))}


# ----------------------------------------------------------------------------------------------
# Configs
# ----------------------------------------------------------------------------------------------


def test_every_registered_rl_config_validates_and_round_trips():
    for name in RL_CONFIGS.names():
        config = get_rl_config(name)
        assert config.name == name
        assert from_dict(RLConfig, json.loads(json.dumps(to_dict(config)))) == config
    assert get_rl_config("debug").env_name == "g1_locomotion"
    assert get_rl_config("g1_locomotion").ppo.num_envs >= 4096


@pytest.mark.parametrize(("change", "field"), [
    (lambda c: dataclasses.replace(c, ppo=dataclasses.replace(c.ppo, episode_length=7)),
     "ppo.episode_length"),
    (lambda c: dataclasses.replace(c, log_every=3), "log_every"),
    (lambda c: dataclasses.replace(c, env_name="g1_locomotoin"), "env_name"),
    (lambda c: dataclasses.replace(c, evaluation=EvalConfig(video_width=321)),
     "evaluation.video_width"),
    (lambda c: dataclasses.replace(c, overwrite=True, resume=True), "resume"),
    (lambda c: dataclasses.replace(c, time_limit_s=float("nan")), "time_limit_s"),
])
def test_config_errors_name_the_field(change, field):
    with pytest.raises(ConfigError, match=f"'{field}'"):
        change(get_rl_config("debug")).validate()


def test_cli_picks_entry_and_overrides_fields():
    config = config_from_cli(RL_CONFIGS, "debug",
                             ["--config", "point_mass", "--ppo.num-updates", "30",
                              "--run-dir", "/tmp/x", "--overwrite"])
    assert (config.name, config.ppo.num_updates, config.run_dir, config.overwrite) == (
        "point_mass", 30, "/tmp/x", True)
    with pytest.raises(SystemExit, match="point_mass"):
        config_from_cli(RL_CONFIGS, "debug", ["--config", "point_mas"])


# ----------------------------------------------------------------------------------------------
# Host-loop helpers
# ----------------------------------------------------------------------------------------------


def test_first_nonfinite_update_finds_the_first_bad_one():
    ok = {"loss/total": np.ones(3), "optim/grad_norm": np.ones(3)}
    assert rl_train.first_nonfinite_update(ok) is None
    bad = {"loss/total": np.array([1.0, 1.0, np.nan]), "optim/grad_norm": np.array([1.0, np.inf, 1.0])}
    assert rl_train.first_nonfinite_update(bad) == 1


def test_window_summary_weights_episodes_by_count():
    records = [
        {"episode/return": np.array([10.0, np.nan]), "episode/count": np.array([1.0, 0.0]),
         "loss/total": np.array([1.0, 3.0]), "env_steps": np.array([10.0, 20.0])},
        {"episode/return": np.array([4.0, 1.0]), "episode/count": np.array([3.0, 0.0]),
         "loss/total": np.array([5.0, 7.0]), "env_steps": np.array([30.0, 40.0])},
    ]
    summary = rl_train.summarize_window(records)
    # (10 * 1 + 4 * 3) / 4; the update with no finished episode carries no weight
    assert summary["episode/return"] == pytest.approx(5.5)
    assert summary["episode/count"] == 4.0
    assert summary["loss/total"] == pytest.approx(4.0)
    assert summary["env_steps"] == 40.0
    none_finished = [{"episode/return": np.array([np.nan]), "episode/count": np.array([0.0]),
                      "loss/total": np.array([1.0]), "env_steps": np.array([1.0])}]
    assert "episode/return" not in rl_train.summarize_window(none_finished)


# ----------------------------------------------------------------------------------------------
# The run on the toy env
# ----------------------------------------------------------------------------------------------


def test_run_writes_metrics_checkpoints_assets_and_plot(full_run):
    config, result = full_run
    records = _records(result.run_dir)
    assert sorted(records) == [2, 4]
    last = records[4]
    for key in ("loss/total", "optim/grad_norm", "reward/proximity", "reward/control",
                "env_steps", "time/wall_seconds", "time/env_steps_per_second"):
        assert key in last, key
    assert last["env_steps"] == NUM_UPDATES * config.ppo.env_steps_per_update
    assert records[4]["time/wall_seconds"] > records[2]["time/wall_seconds"]
    assert os.listdir(os.path.join(result.run_dir, "tensorboard"))
    assert os.path.getsize(result.plot_path) > 0
    assert result.final_update == NUM_UPDATES

    ckpt = Checkpointer(result.checkpoint_dir, read_only=True)
    assert ckpt.all_steps() == [2, 4]
    assets = ckpt.restore_assets()
    ckpt.close()
    assert assets["format"] == rl_checkpoint.ASSETS_FORMAT
    assert assets["env_name"] == "point_mass"
    assert assets["obs_shapes"] == {"state": [4], "privileged_state": [6]}
    assert assets["action_size"] == 2
    assert assets["controlled_joints"] == ["force_x", "force_y"]
    assert assets["update"] == 4
    assert assets["git_revision"] == git_revision()
    assert from_dict(RLConfig, assets["config"]) == config


def test_resume_continues_exactly_the_uninterrupted_run(full_run, tmp_path):
    config, result = full_run
    run_dir = str(tmp_path / "resumed")
    os.makedirs(run_dir)
    with open(os.path.join(run_dir, "stale.txt"), "w") as f:  # --overwrite must clear this
        f.write("old run")
    first = with_updates(small_config(run_dir), 2, overwrite=True)
    rl_train.train(first)
    assert not os.path.exists(os.path.join(run_dir, "stale.txt"))
    rl_train.train(with_updates(small_config(run_dir), NUM_UPDATES, resume=True))

    resumed, uninterrupted = _records(run_dir), _records(result.run_dir)
    assert sorted(resumed) == [2, 4]  # no repeated stretch of the curve
    for key, value in uninterrupted[4].items():
        if not key.startswith("time/"):
            np.testing.assert_allclose(resumed[4][key], value, rtol=1e-5, atol=1e-7, err_msg=key)
    policy_a, params_a, _ = rl_checkpoint.restore_policy(result.run_dir)
    _, params_b, _ = rl_checkpoint.restore_policy(run_dir)
    for a, b in zip(jax.tree.leaves(params_a), jax.tree.leaves(params_b), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)


def test_resume_takes_the_new_configs_hyperparameters(full_run, tmp_path):
    """A resume may change loss weights and the step size: the run's config wins over the
    values saved in the checkpoint's train state."""
    _, result = full_run
    run_dir = str(tmp_path / "new_hparams")
    shutil.copytree(result.run_dir, run_dir)
    config = small_config(run_dir, resume=True)
    changed = dataclasses.replace(config.ppo, num_updates=NUM_UPDATES + 2, learning_rate=1e-3,
                                  entropy_coef=0.05)
    rl_train.train(dataclasses.replace(config, ppo=changed))
    records = _records(run_dir)
    assert records[NUM_UPDATES]["optim/learning_rate"] == pytest.approx(config.ppo.learning_rate)
    assert records[NUM_UPDATES + 2]["optim/learning_rate"] == pytest.approx(1e-3)
    program = ppo.make_program(PointMassReach(), changed)
    abstract = rl_train._abstract_on_device(jax.eval_shape(program.init, jax.random.PRNGKey(0)))
    ckpt = Checkpointer(os.path.join(run_dir, "checkpoints"), read_only=True)
    state = rl_checkpoint.restore_train_state(ckpt, abstract)
    ckpt.close()
    assert int(state.update_step) == NUM_UPDATES + 2
    assert float(state.hparams.entropy_coef) == pytest.approx(0.05)
    assert float(state.hparams.learning_rate) == pytest.approx(1e-3)


def test_learner_only_checkpoint_resumes_into_fresh_episodes(full_run, tmp_path):
    _, result = full_run
    run_dir = str(tmp_path / "learner_only")
    rl_train.train(with_updates(small_config(run_dir, checkpoint_worlds=False), 2))
    ckpt = Checkpointer(os.path.join(run_dir, "checkpoints"), read_only=True)
    assets = ckpt.restore_assets()
    program = ppo.make_program(PointMassReach(), small_config(run_dir).ppo)
    abstract = rl_train._abstract_on_device(jax.eval_shape(program.init, jax.random.PRNGKey(0)))
    with pytest.raises(rl_checkpoint.CheckpointError, match="without its worlds"):
        rl_checkpoint.restore_train_state(ckpt, abstract)
    ckpt.close()
    assert assets["worlds_saved"] is False
    assert not rl_checkpoint.worlds_saved(assets)
    # The learner after update 2 is the uninterrupted run's: same seed, same first two updates.
    _, params_two, _ = rl_checkpoint.restore_policy(run_dir)
    _, params_full, _ = rl_checkpoint.restore_policy(result.run_dir, step=2)
    for a, b in zip(jax.tree.leaves(params_two), jax.tree.leaves(params_full), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)

    rl_train.train(small_config(run_dir, resume=True, checkpoint_worlds=False))
    resumed, uninterrupted = _records(run_dir), _records(result.run_dir)
    assert sorted(resumed) == [2, 4]
    assert resumed[4]["env_steps"] == uninterrupted[4]["env_steps"]
    assert np.isfinite(resumed[4]["loss/total"])
    # New episodes, so updates 3-4 saw other transitions than the uninterrupted run's.
    assert resumed[4]["loss/total"] != pytest.approx(uninterrupted[4]["loss/total"], rel=1e-4)


def test_worlds_saved_without_their_models_restore_the_learner_into_new_episodes(tmp_path):
    """Checkpoints whose worlds carry no randomised models (saved while the models were
    program constants, or without randomisation) cannot fill this program's worlds: the
    learner is restored and the episodes start afresh; the opposite mismatch is refused."""
    config = dataclasses.replace(PPO_CONFIGS.get("point_mass"), num_envs=8)
    randomized = ppo.make_program(WorldParameterPointMass(), config, randomize_max_accel)
    plain = ppo.make_program(WorldParameterPointMass(), config)
    key = jax.random.PRNGKey(0)
    abstract = rl_train._abstract_on_device(jax.eval_shape(randomized.init, key))
    state = jax.jit(randomized.init)(key)
    state = state.replace(params=jax.tree.map(lambda x: x + 1.0, state.params))  # recognisable
    info = state.env_state.info
    old_worlds = state.env_state.replace(info={k: v for k, v in info.items() if k != WORLD_MODEL})
    assets = rl_checkpoint.make_assets(small_config(str(tmp_path)), PointMassReach())
    ckpt = Checkpointer(str(tmp_path / "old"))
    rl_checkpoint.save_checkpoint(ckpt, 1, state.replace(env_state=old_worlds),
                                  randomized.policy_params(state), assets)
    assert ckpt.restore_assets()["world_models_in_state"] is False
    with pytest.raises(rl_checkpoint.CheckpointError, match="without their randomised models"):
        rl_checkpoint.restore_train_state(ckpt, abstract)
    fresh = jax.jit(randomized.init)(jax.random.PRNGKey(1)).env_state
    with pytest.warns(UserWarning, match="restoring the learner into new episodes"):
        restored = rl_checkpoint.restore_train_state(ckpt, abstract, fresh_worlds=lambda: fresh)
    ckpt.close()
    for a, b in zip(jax.tree.leaves(restored.params), jax.tree.leaves(state.params), strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(restored.env_state.info[WORLD_MODEL]["max_accel"],
                                  fresh.info[WORLD_MODEL]["max_accel"])

    # A checkpoint whose worlds carry models restores them exactly ...
    ckpt = Checkpointer(str(tmp_path / "new"))
    rl_checkpoint.save_checkpoint(ckpt, 1, state, randomized.policy_params(state), assets)
    exact = rl_checkpoint.restore_train_state(ckpt, abstract)
    np.testing.assert_array_equal(exact.env_state.info[WORLD_MODEL]["max_accel"],
                                  info[WORLD_MODEL]["max_accel"])
    # ... and is refused by a program without randomisation, which has nowhere to put them.
    plain_abstract = rl_train._abstract_on_device(jax.eval_shape(plain.init, key))
    with pytest.raises(rl_checkpoint.CheckpointError, match="carry randomised models"):
        rl_checkpoint.restore_train_state(ckpt, plain_abstract)
    ckpt.close()


def test_models_drawn_under_other_settings_restore_the_learner_into_new_worlds(tmp_path):
    config = dataclasses.replace(PPO_CONFIGS.get("point_mass"), num_envs=8)
    randomized = ppo.make_program(WorldParameterPointMass(), config, randomize_max_accel)
    init = jax.jit(randomized.init)
    abstract = rl_train._abstract_on_device(jax.eval_shape(randomized.init, jax.random.PRNGKey(0)))
    state = init(jax.random.PRNGKey(0))
    state = state.replace(params=jax.tree.map(lambda x: x - 1.0, state.params))  # recognisable
    ckpt = Checkpointer(str(tmp_path / "ckpt"))
    rl_checkpoint.save_checkpoint(ckpt, 1, state, randomized.policy_params(state),
                                  rl_checkpoint.make_assets(small_config(str(tmp_path)),
                                                            PointMassReach()))
    changes = ["g1.randomization.friction: checkpoint has [0.4, 1.25], this run has [0.2, 1.0]"]
    with pytest.raises(rl_checkpoint.CheckpointError, match="other randomisation settings"):
        rl_checkpoint.restore_train_state(ckpt, abstract, models_changed=changes)
    fresh = init(jax.random.PRNGKey(1)).env_state
    with pytest.warns(UserWarning, match=r"settings changed \(g1.randomization.friction"):
        restored = rl_checkpoint.restore_train_state(ckpt, abstract, fresh_worlds=lambda: fresh,
                                                     models_changed=changes)
    for a, b in zip(jax.tree.leaves(restored.params), jax.tree.leaves(state.params), strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(restored.env_state.info[WORLD_MODEL]["max_accel"],
                                  fresh.info[WORLD_MODEL]["max_accel"])
    # A state of another layout is a CheckpointError too, not orbax's ValueError.
    wider = jax.tree.map(lambda x: jax.ShapeDtypeStruct((x.shape[0] + 1,) + x.shape[1:], x.dtype,
                                                        sharding=x.sharding)
                         if x.ndim else x, abstract)
    # ... and it names the arrays that differ, with both shapes, also through a fresh
    # read-only reader (as evaluation and warm starts open checkpoints).
    ckpt.close()
    reader = Checkpointer(ckpt.directory, read_only=True)
    with pytest.raises(rl_checkpoint.CheckpointError,
                       match=r"does not fit what this program expects \(env_state\.done: saved "
                             r"\(8,\), expected \(9,\)"):
        rl_checkpoint.restore_train_state(reader, wider)
    reader.close()


def test_model_draw_changes_name_the_ranges_that_moved():
    base = get_rl_config("debug")

    def assets(**randomization):
        g1 = dataclasses.replace(base.g1, randomization=dataclasses.replace(
            base.g1.randomization, **randomization))
        return json.loads(json.dumps({"env_name": "g1_locomotion",
                                      "config": to_dict(dataclasses.replace(base, g1=g1))}))

    assert rl_checkpoint.model_draw_changes(assets(), assets(push_velocity=1.0)) == []
    changes = rl_checkpoint.model_draw_changes(assets(), assets(friction=(0.2, 1.0)))
    assert changes == ["g1.randomization.friction: checkpoint has [0.4, 1.25], this run has "
                       "[0.2, 1.0]"]
    point_mass = {"env_name": "point_mass", "config": {}}
    assert rl_checkpoint.model_draw_changes(point_mass, point_mass) == []


def test_a_learner_only_resume_keeps_the_runs_randomised_worlds():
    config = dataclasses.replace(PPO_CONFIGS.get("point_mass"), num_envs=8)
    program = ppo.make_program(WorldParameterPointMass(), config, randomize_max_accel)
    init = jax.jit(program.init)
    key = jax.random.PRNGKey(4)
    first = init(key).env_state
    resumed = rl_train.resume_worlds(program, init, key, 6)
    scale = np.asarray(first.info[WORLD_MODEL]["max_accel"])
    np.testing.assert_array_equal(resumed.info[WORLD_MODEL]["max_accel"], scale)
    assert not np.allclose(resumed.pipeline_state.goal, first.pipeline_state.goal)  # new episodes
    # ... whose first observation was made in the run's models, not the fold-in key's.
    fold_in_scale = init(jax.random.fold_in(key, 6)).env_state.info[WORLD_MODEL]["max_accel"]
    assert not np.allclose(fold_in_scale, scale)
    for obs in (resumed.obs, resumed.info["pre_reset_obs"]):
        np.testing.assert_array_equal(obs["privileged_state"][:, -1], scale)
    # Without randomisation the worlds are just the new episodes.
    plain_program = ppo.make_program(PointMassReach(), config)
    init_plain = jax.jit(plain_program.init)
    plain = rl_train.resume_worlds(plain_program, init_plain, key, 6)
    np.testing.assert_array_equal(plain.pipeline_state.goal,
                                  init_plain(jax.random.fold_in(key, 6)).env_state.pipeline_state.goal)


def test_occupied_run_dir_is_refused_without_overwrite(full_run):
    config, result = full_run
    metrics_path = os.path.join(result.run_dir, "metrics.jsonl")
    before = open(metrics_path).read()
    with pytest.raises(rl_train.RunDirExistsError, match="--overwrite"):
        rl_train.train(config)
    assert open(metrics_path).read() == before


def test_nonfinite_loss_stops_with_the_update_and_keeps_the_last_checkpoint(full_run, tmp_path):
    _, result = full_run
    run_dir = str(tmp_path / "nan")
    shutil.copytree(result.run_dir, run_dir)
    config = with_updates(small_config(run_dir), NUM_UPDATES + 4, resume=True)
    with pytest.raises(rl_train.NonFiniteError, match=r"update 5\b.*update 4"):
        rl_train.train(config, env=NaNRewardPointMass())
    ckpt = Checkpointer(os.path.join(run_dir, "checkpoints"), read_only=True)
    assert ckpt.latest_step() == NUM_UPDATES
    ckpt.close()
    _, params, _ = rl_checkpoint.restore_policy(run_dir)
    assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree.leaves(params))


def test_load_policy_from_the_checkpoint_directory_alone(full_run, tmp_path):
    config, result = full_run
    copy = str(tmp_path / "only_checkpoints")
    shutil.copytree(result.checkpoint_dir, copy)
    policy_fn, assets = rl_checkpoint.load_policy(copy)
    assert assets["checkpoint_step"] == NUM_UPDATES

    env = PointMassReach()
    obs = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(5), 6)).obs
    action = np.asarray(policy_fn(obs))
    assert action.shape == (6, 2)
    assert np.all(np.abs(action) <= 1.0)
    np.testing.assert_array_equal(action, np.asarray(policy_fn(obs)))  # deterministic
    # The actor alone suffices: what the robot measures, no privileged inputs.
    np.testing.assert_allclose(np.asarray(policy_fn({"state": obs["state"]})), action)

    # The params item is the train state's actor and statistics, not something else.
    program = ppo.make_program(env, config.ppo)
    abstract = rl_train._abstract_on_device(
        jax.eval_shape(program.init, jax.random.PRNGKey(config.seed)))
    ckpt = Checkpointer(copy, read_only=True)
    state = rl_checkpoint.restore_train_state(ckpt, abstract)
    ckpt.close()
    expected = program.networks.policy(program.policy_params(state), obs, deterministic=True)
    np.testing.assert_allclose(action, np.asarray(expected), rtol=1e-6, atol=1e-6)


def test_exported_policy_loads_without_the_train_state(full_run, tmp_path):
    _, result = full_run
    run_dir = str(tmp_path / "run")
    shutil.copytree(result.run_dir, run_dir)
    # An evaluation in a task's physics travels with the policy too; a stray file, and an
    # evaluation of an earlier update, do not.
    records_written = {"eval_nominal_physics_reach.json": {"checkpoint_update": NUM_UPDATES},
                       "eval_physics_reach.json": {"checkpoint_update": NUM_UPDATES - 2},
                       "eval.json.partial": {}, "notes.json": {}}
    for name, record in records_written.items():
        with open(os.path.join(run_dir, name), "w") as f:
            json.dump(record, f)
    out = str(tmp_path / "exported")
    step_dir = rl_export.export_policy(run_dir, out)
    records = rl_export.run_records(run_dir, NUM_UPDATES)
    assert {"config.json", "summary.json", "eval_nominal_physics_reach.json"} <= set(records)
    assert not {"eval_physics_reach.json", "eval.json.partial", "notes.json"} & set(records)
    assert sorted(os.listdir(out)) == sorted([str(NUM_UPDATES), *records])
    assert "train_state" not in os.listdir(step_dir)
    _, exported, assets = rl_checkpoint.restore_policy(out)
    _, original, _ = rl_checkpoint.restore_policy(result.run_dir)
    assert assets["checkpoint_step"] == NUM_UPDATES
    for a, b in zip(jax.tree.leaves(exported), jax.tree.leaves(original), strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(FileExistsError, match="not empty"):
        rl_export.export_policy(result.run_dir, out)
    with pytest.raises(rl_checkpoint.CheckpointError, match="step 3"):
        rl_export.export_policy(result.run_dir, str(tmp_path / "other"), step=3)


def test_time_limit_stops_at_a_chunk_boundary_saved_and_resumable(full_run, tmp_path):
    _, result = full_run
    run_dir = str(tmp_path / "timed")
    # Any positive limit is past after the first chunk (it includes compilation).
    timed = rl_train.train(small_config(run_dir, time_limit_s=1e-6))
    assert timed.final_update == 2
    summary = json.load(open(os.path.join(run_dir, "summary.json")))
    assert summary["final_update"] == 2 and summary["num_updates"] == NUM_UPDATES
    assert sorted(_records(run_dir)) == [2]
    ckpt = Checkpointer(os.path.join(run_dir, "checkpoints"), read_only=True)
    assert ckpt.latest_step() == 2
    ckpt.close()
    rl_train.train(small_config(run_dir, resume=True))
    resumed, uninterrupted = _records(run_dir), _records(result.run_dir)
    np.testing.assert_allclose(resumed[4]["loss/total"], uninterrupted[4]["loss/total"],
                               rtol=1e-5)


def test_resume_refuses_a_checkpoint_of_another_shape(full_run, tmp_path):
    config, result = full_run
    run_dir = str(tmp_path / "other")
    shutil.copytree(result.run_dir, run_dir)
    wider = dataclasses.replace(config.ppo, num_updates=6, actor_hidden_sizes=(32,))
    with pytest.raises(rl_checkpoint.CheckpointError, match="actor_hidden_sizes"):
        rl_train.train(dataclasses.replace(config, ppo=wider, run_dir=run_dir, resume=True))


def test_resume_refuses_switching_to_or_from_the_adaptive_schedule():
    def assets(schedule):
        config = dataclasses.replace(get_rl_config("point_mass"), ppo=dataclasses.replace(
            get_rl_config("point_mass").ppo, lr_schedule=schedule))
        return {"env_name": "point_mass", "obs_shapes": [6], "action_size": 2,
                "config": to_dict(config)}

    rl_checkpoint.check_resume_compatible(assets("constant"), assets("linear"), "ckpt")
    rl_checkpoint.check_resume_compatible(assets("adaptive_kl"), assets("adaptive_kl"), "ckpt")
    for saved, wanted in (("constant", "adaptive_kl"), ("adaptive_kl", "linear")):
        with pytest.raises(rl_checkpoint.CheckpointError, match="lr_schedule"):
            rl_checkpoint.check_resume_compatible(assets(saved), assets(wanted), "ckpt")


def test_warm_start_takes_the_learner_and_leaves_the_rest_to_the_new_run(full_run, tmp_path):
    """--init-from: the actor, critic and observation statistics of another run's newest
    checkpoint; optimiser, update count and step-size schedule (here a switch to the adaptive
    one, which a resume refuses) are the new run's."""
    _, result = full_run
    config = small_config(str(tmp_path / "warm"), init_from=result.run_dir)
    config = dataclasses.replace(config, ppo=dataclasses.replace(
        config.ppo, num_updates=2, lr_schedule="adaptive_kl", learning_rate=1e-3))
    program = ppo.make_program(PointMassReach(), config.ppo)
    fresh = jax.jit(program.init)(jax.random.PRNGKey(config.seed))
    assets = rl_checkpoint.make_assets(config, PointMassReach())
    warm = rl_checkpoint.warm_start(fresh, result.run_dir, assets)

    ckpt = Checkpointer(os.path.join(result.run_dir, "checkpoints"), read_only=True)
    saved = ckpt.restore_as_saved("train_state")
    ckpt.close()
    for name in ("params", "obs_stats"):
        expected = flax.serialization.from_state_dict(getattr(fresh, name), saved[name])
        for a, b in zip(jax.tree.leaves(getattr(warm, name)), jax.tree.leaves(expected),
                        strict=True):
            np.testing.assert_array_equal(a, b)
    assert not np.allclose(jax.tree.leaves(warm.params)[0], jax.tree.leaves(fresh.params)[0])
    assert int(warm.update_step) == 0
    for a, b in zip(jax.tree.leaves(warm.opt_state), jax.tree.leaves(fresh.opt_state),
                    strict=True):
        np.testing.assert_array_equal(a, b)

    rl_train.train(config)
    records = _records(config.run_dir)
    assert sorted(records) == [2]
    assert records[2]["optim/learning_rate"] != pytest.approx(1e-3)  # the adaptive rule moved it
    assert json.load(open(os.path.join(config.run_dir, "config.json")))["init_from"] == \
        result.run_dir


def test_warm_start_refuses_other_networks_and_a_policy_export(full_run, tmp_path):
    config, result = full_run
    fresh = jax.jit(ppo.make_program(PointMassReach(), config.ppo).init)(jax.random.PRNGKey(0))
    wider = dataclasses.replace(config, ppo=dataclasses.replace(config.ppo,
                                                                critic_hidden_sizes=(32,)))
    with pytest.raises(rl_checkpoint.CheckpointError, match="ppo.critic_hidden_sizes"):
        rl_checkpoint.warm_start(fresh, result.run_dir,
                                 rl_checkpoint.make_assets(wider, PointMassReach()))
    exported = str(tmp_path / "exported")
    rl_export.export_policy(result.run_dir, exported)
    assets = rl_checkpoint.make_assets(config, PointMassReach())
    with pytest.raises(rl_checkpoint.CheckpointError, match="policy only"):
        rl_checkpoint.warm_start(fresh, exported, assets)
    with pytest.raises(rl_checkpoint.CheckpointError, match="not a directory"):
        rl_checkpoint.warm_start(fresh, str(tmp_path / "missing"), assets)


# ----------------------------------------------------------------------------------------------
# The G1 at tiny scale (two MJX compiles: ~2-3 minutes on a 2-core CPU)
# ----------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_g1_debug_run_trains_checkpoints_and_evaluates(tmp_path):
    pytest.importorskip("imageio_ffmpeg")
    base = get_rl_config("debug")
    config = dataclasses.replace(
        base, run_dir=str(tmp_path / "g1"),
        ppo=dataclasses.replace(base.ppo, num_updates=2),
        evaluation=EvalConfig(num_episodes=2, episode_length=10, video_steps=5))
    result = rl_train.train(config)
    records = _records(result.run_dir)
    assert sorted(records) == [2]
    assert "reward/tracking_lin_vel" in records[2] and np.isfinite(records[2]["loss/total"])
    policy_fn, assets = rl_checkpoint.load_policy(result.run_dir)
    assert assets["controlled_joints"][0] == "left_hip_pitch_joint"
    assert len(assets["controlled_joints"]) == len(assets["default_joint_pos"]) == 15
    with open(result.eval_path) as f:
        evaluation = json.load(f)
    for dim in ("vx", "vy", "yaw_rate", "base_height", "torso_roll", "torso_pitch",
                "torso_yaw"):
        assert evaluation[f"tracking_error/{dim}"] >= 0.0
    assert 0.0 <= evaluation["episode/fall_rate"] <= 1.0
    assert os.path.getsize(result.video_path) > 0
    assert evaluation["disturbances"] == "training"
    # The same checkpoint without pushes, noise and latency, into a file of its own.
    nominal_path, _ = evaluate_run(result.run_dir, render=False, nominal=True)
    assert nominal_path.endswith("eval_nominal.json")
    with open(nominal_path) as f:
        nominal = json.load(f)
    assert nominal["disturbances"] == "none"
    assert nominal["steps/within_1s_of_push_fraction"] == 0.0  # no pushes at all
    assert 0.0 <= evaluation["steps/standing_fraction"] <= 1.0
    assert evaluation["fall/count"] == round(evaluation["episode/fall_rate"] * 2)
    with open(result.eval_path) as f:
        assert json.load(f) == evaluation  # the disturbed evaluation is kept
    # In the debug reach task's physics (150 Hz: 3 substeps per 50 Hz tick), into its own file.
    task_path, _ = evaluate_run(result.run_dir, render=False, task_physics="debug")
    assert task_path.endswith("eval_physics_debug.json")
    with open(task_path) as f:
        in_task = json.load(f)
    assert in_task["physics"]["task"] == "debug" and in_task["physics"]["n_substeps"] == 3
    assert in_task["physics"]["timestep"] == pytest.approx(1.0 / 150.0)
    assert evaluation["physics"]["n_substeps"] == 2 and evaluation["physics"]["task"] is None
