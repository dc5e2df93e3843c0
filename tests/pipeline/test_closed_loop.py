"""The closed loop end to end on CPU: expert demos on the debug reach task -> LeRobot dataset ->
a tiny g1_36 System-1 post-trained from scratch -> `Pipeline.rollout` -> evaluation metrics;
and the refusal of a System-1 checkpoint in another action layout.

MJX compiles cost tens of seconds on a CPU, so the fast tests share compiled programs: the demo
recorder (the session's `reach_demos`, tests/conftest.py, which the reach-task tests check) and
one rollout of fixed size per execution mode, reused by the evaluation tests through the same
`Pipeline`. Evaluating from run directories builds a new pipeline, hence a new compile: slow.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from psi0_jax.configs.base import ConfigError
from psi0_jax.configs.camera import VISUAL_RANDOMIZATIONS, VisualRandomizationConfig
from psi0_jax.configs.registry import get_train_config
from psi0_jax.configs.system2 import System2Config
from psi0_jax.configs.tasks import get_task_config
from psi0_jax.data.layouts import G1_36, G1_UPPER_BODY
from psi0_jax.data.lerobot import write_lerobot_dataset
from psi0_jax.envs.camera import make_camera_renderer
from psi0_jax.envs.g1 import constants as c
from psi0_jax.envs.g1.model import default_qpos
from psi0_jax.envs.tasks.reach import INSTRUCTIONS
from psi0_jax.envs.tasks.reach_expert import demonstrations_to_episodes
from psi0_jax.pipeline import context, delay_sweep
from psi0_jax.pipeline import evaluate as eval_pipeline
from psi0_jax.pipeline.closed_loop import Pipeline, PipelineError
from psi0_jax.pipeline.executors import ChunkExecutor, SynchronousExecutor, make_executor
from psi0_jax.pipeline.latency import constant_latency
from psi0_jax.runs.checkpoints import CheckpointError
from psi0_jax.system1.inference import load_action_expert
from psi0_jax.system1.trainer import train

NUM_EPISODES = 2
NUM_STEPS = 10
REPLAN_EVERY = 4
POSTTRAIN_STEPS = 30  # only to get a g1_36 checkpoint, not a good policy


@pytest.fixture(scope="module")
def task(reach_task):
    return reach_task


@pytest.fixture(scope="module")
def system1_run(reach_demos, tmp_path_factory):
    """A g1_36 System-1 post-trained from scratch on 8 recorded expert episodes, reading the
    recorded scene state (the target) as its scene token."""
    tmp = tmp_path_factory.mktemp("closed_loop")
    episodes = demonstrations_to_episodes(reach_demos)
    assert episodes, "the scripted expert should succeed in some debug episodes"
    root = write_lerobot_dataset(tmp / "reach_demos", episodes)
    base = get_train_config("posttrain_debug")
    config = dataclasses.replace(
        base, run_dir=str(tmp / "system1"), init_from="", num_steps=POSTTRAIN_STEPS,
        log_every=POSTTRAIN_STEPS, checkpoint_every=POSTTRAIN_STEPS, tensorboard=False,
        data=dataclasses.replace(base.data, source="lerobot", path=root, scene_token=True))
    return train(config).run_dir


@pytest.fixture(scope="module")
def egodex_run(tmp_path_factory):
    """A task-space (egodex48) pretraining checkpoint: what the pipeline must refuse."""
    tmp = tmp_path_factory.mktemp("egodex")
    base = get_train_config("debug")
    config = dataclasses.replace(
        base, run_dir=str(tmp / "pretrain"), num_steps=5, log_every=5, checkpoint_every=5,
        tensorboard=False, data=dataclasses.replace(base.data, path=str(tmp / "data")))
    return train(config).run_dir


@pytest.fixture(scope="module")
def pipeline(task, system1_run):
    system1 = load_action_expert(system1_run, expected_layout="g1_36")
    return Pipeline(task, system1, SynchronousExecutor(replan_every=REPLAN_EVERY))


@pytest.fixture(scope="module")
def records(pipeline):
    return jax.device_get(pipeline.rollout(jax.random.PRNGKey(1), NUM_EPISODES, NUM_STEPS))


# ------------------------------------------------------------------------------ executor
def test_synchronous_executor_replans_every_k_and_plays_rows_in_order():
    batch, horizon, width, k = 3, 6, 5, 4
    executor = SynchronousExecutor(replan_every=k)
    assert isinstance(executor, ChunkExecutor)

    @jax.jit
    def run(state):
        def body(carry, t):
            exec_state, calls = carry

            def sample_fn():
                # Row r of the chunk sampled at step t is t * 100 + r in every entry.
                rows = t * 100.0 + jnp.arange(horizon, dtype=jnp.float32)
                return jnp.broadcast_to(rows[None, :, None], (batch, horizon, width))

            replans = (t % k == 0).astype(jnp.int32)
            action, exec_state = executor.step(exec_state, t, sample_fn)
            return (exec_state, calls + replans), action

        return jax.lax.scan(body, (state, 0), jnp.arange(10, dtype=jnp.int32))

    (_, _), actions = run(executor.init(batch, horizon, width))
    assert actions.shape == (10, batch, width)
    expected = [(t // k) * k * 100 + t % k for t in range(10)]
    np.testing.assert_array_equal(np.asarray(actions[:, 0, 0]), expected)
    np.testing.assert_array_equal(np.asarray(actions[:, :, :]),
                                  np.broadcast_to(np.asarray(expected, np.float32)[:, None, None],
                                                  (10, batch, width)))


def test_synchronous_executor_rejects_replan_beyond_chunk():
    with pytest.raises(ValueError, match="replan_every=9"):
        SynchronousExecutor(replan_every=9).validate(8)
    with pytest.raises(ValueError, match="replan_every=0"):
        SynchronousExecutor(replan_every=0).validate(8)


# ------------------------------------------------------------------------------ closed loop
def test_rollout_shapes_and_finite(records, pipeline):
    e, t, d = NUM_EPISODES, NUM_STEPS, G1_36.dim
    for name in ("states", "next_states", "actions", "actions_normalised"):
        assert records[name].shape == (e, t, d), name
        assert np.isfinite(records[name]).all(), name
    for name in ("success", "fallen", "nonfinite"):
        assert records[name].shape == (e, t) and records[name].dtype == bool, name
    assert records["distance"].shape == (e, t) and np.isfinite(records["distance"]).all()
    assert records["instruction_id"].shape == (e,) and records["hand"].shape == (e,)
    assert records["target_world"].shape == (e, 3) and records["target_robot"].shape == (e, 3)
    # The static reach target stays where the reset put it.
    np.testing.assert_array_equal(records["target_world_steps"],
                                  np.broadcast_to(records["target_world"][:, None], (e, t, 3)))
    assert ((0 <= records["instruction_id"]) & (records["instruction_id"] < len(INSTRUCTIONS))
            ).all()
    assert not records["nonfinite"].any()
    # The task's proprio at step t+1 is what the loop observed at t+1.
    np.testing.assert_allclose(records["next_states"][:, :-1], records["states"][:, 1:])


def test_rollout_actions_are_unnormalised_chunk_rows(records, pipeline):
    """The physical action is the executor's row through the checkpoint's action statistics."""
    physical = np.asarray(pipeline.to_physical(jnp.asarray(records["actions_normalised"]
                                                           .reshape(-1, G1_36.dim))))
    np.testing.assert_allclose(records["actions"].reshape(-1, G1_36.dim), physical,
                               rtol=1e-5, atol=1e-5)


def test_rollout_is_seeded_and_compiled_once(pipeline, records):
    again = jax.device_get(pipeline.rollout(jax.random.PRNGKey(1), NUM_EPISODES, NUM_STEPS))
    np.testing.assert_array_equal(again["actions"], records["actions"])
    assert pipeline._jitted_rollout._cache_size() == 1
    other = jax.device_get(pipeline.rollout(jax.random.PRNGKey(2), NUM_EPISODES, NUM_STEPS))
    assert not np.allclose(other["actions"], records["actions"])


def _context(pipeline, ids, obs):
    """System-2 of a blind source (it reads no physics state) on host-given episodes, jitted as
    in the rollout."""
    system2 = pipeline.system2

    @jax.jit
    def run(params, token_ids, ids, obs):
        return pipeline.context(params, token_ids[ids], None, obs)

    context_batch, frames = run(system2.params, jnp.asarray(system2.token_ids), jnp.asarray(ids),
                                obs)
    assert frames is None  # a blind source renders nothing
    return context_batch


def _host_table_context(system1, ids, obs):
    """The loop's context before System-2 went through the jittable interface: a host table of
    `system1.features` per instruction gathered by id, then the scene token, jitted."""
    tokens, masks = zip(*(system1.features(text) for text in INSTRUCTIONS), strict=True)
    table, table_mask = jnp.asarray(np.stack(tokens)), jnp.asarray(np.stack(masks))

    @jax.jit
    def run(ids, target):
        out, mask = table[ids], table_mask[ids]
        if system1.scene is not None:
            scene_token = system1.scene_token(target)
            out = jnp.concatenate([out, scene_token[:, None].astype(out.dtype)], axis=1)
            mask = jnp.concatenate([mask, jnp.ones((mask.shape[0], 1), bool)], axis=1)
        return out, mask

    return run(jnp.asarray(ids), obs["target"])


def test_observation_matches_host_observe(pipeline, records):
    """The default System-2 is the checkpoint's own (the words and the scene token): bit for bit
    the context of the host table the loop read before, and `LoadedExpert.observe`'s."""
    system1 = pipeline.system1
    assert pipeline.system2.choice == "oracle" and not pipeline.system2.needs_images
    states = records["states"][:, 0]
    ids = records["instruction_id"]
    targets = records["target_robot"]  # the reach task's scene state at reset
    obs = {"state": jnp.asarray(states), "target": jnp.asarray(targets)}
    device_context = _context(pipeline, ids, obs)
    before = _host_table_context(system1, ids, obs)
    np.testing.assert_array_equal(np.asarray(device_context.tokens), np.asarray(before[0]))
    np.testing.assert_array_equal(np.asarray(device_context.mask), np.asarray(before[1]))
    host = system1.observe([INSTRUCTIONS[i] for i in ids], states, scene_states=targets)
    device = pipeline.observation(obs, device_context)
    for name in ("context_tokens", "context_mask", "proprio"):
        np.testing.assert_allclose(np.asarray(device[name]), np.asarray(host[name]), atol=1e-5)
    # The last context token is the scene: it moves with the target, the text ones do not.
    assert device["context_tokens"].shape[1] == system1.config.data.model_context_tokens
    moved_obs = {**obs, "target": obs["target"] + 0.1}
    moved = pipeline.observation(moved_obs, _context(pipeline, ids, moved_obs))
    delta = np.abs(np.asarray(moved["context_tokens"] - device["context_tokens"]))
    assert delta[:, -1].max() > 1e-3 and delta[:, :-1].max() == 0.0
    with pytest.raises(ValueError, match="scene_states"):
        system1.observe([INSTRUCTIONS[i] for i in ids], states)


def test_text_system2_matches_the_host_table(pipeline, records):
    """"text" through the jittable interface gives a System-1 trained without the scene token
    exactly the host table's tokens; such a System-1 cannot be given the oracle's scene token."""
    blind = dataclasses.replace(pipeline.system1, scene=None, scene_stats=None)
    assert context.trained_choice(blind) == "text"
    text = Pipeline(pipeline.task, blind, SynchronousExecutor(replan_every=REPLAN_EVERY))
    assert text.system2.choice == "text" and text.system2.scene_stats is None
    ids = records["instruction_id"]
    obs = {"state": jnp.asarray(records["states"][:, 0]),
           "target": jnp.asarray(records["target_robot"])}
    device_context = _context(text, ids, obs)
    before = _host_table_context(blind, ids, obs)
    np.testing.assert_array_equal(np.asarray(device_context.tokens), np.asarray(before[0]))
    np.testing.assert_array_equal(np.asarray(device_context.mask), np.asarray(before[1]))
    with pytest.raises(context.System2Error, match="'oracle'.*without one"):
        context.make_loop_system2("oracle", blind, INSTRUCTIONS)


def test_scene_width_of_another_task_is_refused(pipeline):
    """A System-1 trained on reach demos (3-D scene) cannot drive the push task (6-D)."""
    from psi0_jax.envs.tasks import PushTask
    from psi0_jax.pipeline.closed_loop import check_system1_fits

    push = PushTask(get_task_config("push_debug").task)
    with pytest.raises(PipelineError, match="3-dim scene state.*gives 6"):
        check_system1_fits(pipeline.system1, push)


# ------------------------------------------------------------------------------ several lower bodies
KNEE_OFFSET = 0.3  # rad: the second controller bends both knees this far beyond the stance


@pytest.fixture(scope="module")
def two_lower_bodies(pipeline):
    """The stance and a crouching controller in one program, on the `records` episodes."""
    task = pipeline.task
    knees = np.asarray([c.LOWER_BODY_JOINTS.index(j) for j in c.LOWER_BODY_JOINTS
                        if "knee" in j])
    crouch_target = jnp.asarray(task.default_lower).at[knees].add(KNEE_OFFSET)

    def crouch(obs, commands):
        del obs, commands
        return crouch_target

    both = Pipeline(task, pipeline.system1, SynchronousExecutor(replan_every=REPLAN_EVERY),
                    lower_bodies=(None, crouch))
    blocks = jax.device_get(both.rollout_each(jax.random.PRNGKey(1), NUM_EPISODES, NUM_STEPS))
    return both, blocks, knees


@pytest.mark.slow
def test_lower_bodies_share_episodes_in_one_program(two_lower_bodies, records, pipeline):
    both, (stance, crouched), knees = two_lower_bodies
    assert both.num_lower_bodies == 2 and both._jitted_rollout._cache_size() == 1
    for block in (stance, crouched):
        assert block["states"].shape == (NUM_EPISODES, NUM_STEPS, G1_36.dim)
        assert block["episode0_qpos"].shape == (NUM_STEPS + 1, pipeline.task.mj_model.nq)
        assert not block["nonfinite"].any()
    # Block 0 is the one-controller rollout of the same key: same episodes, same actions.
    for name in ("states", "actions", "distance"):
        np.testing.assert_allclose(stance[name], records[name], rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(stance["episode0_qpos"][0], records["episode0_qpos"][0])
    # Block 1 replays the same episodes (resets, targets) under the other controller...
    for name in ("instruction_id", "hand", "target_world"):
        np.testing.assert_array_equal(crouched[name], records[name])
    np.testing.assert_array_equal(crouched["states"][:, 0], records["states"][:, 0])
    # ... whose knees bend towards its targets while the stance's stay near the default.
    qpos_knees = c.g1_addresses(pipeline.task.mj_model).lower_qpos[knees]
    bend = crouched["episode0_qpos"][-1, qpos_knees] - stance["episode0_qpos"][-1, qpos_knees]
    assert np.all(bend > 0.5 * KNEE_OFFSET), bend
    with pytest.raises(PipelineError, match="rollout_each"):
        both.rollout(jax.random.PRNGKey(1), NUM_EPISODES, NUM_STEPS)


@pytest.mark.slow
def test_evaluate_each_writes_one_folder_per_lower_body(two_lower_bodies, tmp_path):
    both = two_lower_bodies[0]
    infos = [eval_pipeline.RunInfo(task="debug", system1="system1", system1_step=POSTTRAIN_STEPS,
                                   system0=name, system0_step=None, replan_every=REPLAN_EVERY,
                                   chunk_len=both.system1.chunk_len,
                                   num_sample_steps=both.num_sample_steps)
             for name in ("stance", "crouch")]
    out_dirs = [str(tmp_path / "stance"), str(tmp_path / "crouch")]
    with pytest.raises(ValueError, match="2 run infos and 1 output folders"):
        eval_pipeline.evaluate_each(both, infos, NUM_EPISODES, 1, out_dirs[:1],
                                    num_steps=NUM_STEPS)
    metrics = eval_pipeline.evaluate_each(both, infos, NUM_EPISODES, seed=1, out_dirs=out_dirs,
                                          num_steps=NUM_STEPS, quiet=True, render=False)
    assert both._jitted_rollout._cache_size() == 1  # the fixture's program, reused
    for out_dir, m, name in zip(out_dirs, metrics, ("stance", "crouch"), strict=True):
        saved = json.loads(pathlib.Path(out_dir, "metrics.json").read_text())
        assert saved["run"]["system0"] == name and saved["lower_bodies_in_program"] == 2
        assert saved["num_episodes"] == NUM_EPISODES
        assert saved["min_distance_m"] == pytest.approx(m["min_distance_m"])
        assert "one program for 2 lower bodies" in pathlib.Path(out_dir, "summary.txt").read_text()


# ------------------------------------------------------------------------------ refusals
@pytest.mark.slow  # trains a pretraining checkpoint only to refuse it
def test_egodex_checkpoint_is_refused(egodex_run, task, tmp_path):
    with pytest.raises(CheckpointError, match="egodex48"):
        load_action_expert(egodex_run, expected_layout="g1_36")
    # The evaluation refuses it before building or compiling anything.
    with pytest.raises(CheckpointError, match="'egodex48'.*'g1_36'"):
        eval_pipeline.evaluate_pipeline(egodex_run, None, "debug", 2, 0, str(tmp_path / "out"))
    assert not (tmp_path / "out").exists()
    with pytest.raises(SystemExit, match="egodex48"):
        eval_pipeline.main(["--system1", egodex_run, "--episodes", "2"])
    # A System-1 loaded without the layout check is refused by the pipeline itself.
    loaded = load_action_expert(egodex_run)
    with pytest.raises(PipelineError, match="'egodex48'"):
        Pipeline(task, loaded, SynchronousExecutor(replan_every=2))


def test_with_stance_needs_a_system0(tmp_path, capsys):
    with pytest.raises(SystemExit):
        eval_pipeline.main(["--system1", str(tmp_path), "--with-stance"])
    assert "--with-stance compares" in capsys.readouterr().err
    assert not os.listdir(tmp_path)


def test_with_stance_evaluates_both_lower_bodies_into_two_folders(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(eval_pipeline, "evaluate_lower_bodies",
                        lambda *args, **kwargs: calls.append((args, kwargs)))
    run = str(tmp_path / "finetune")
    eval_pipeline.main(["--system1", run, "--system0", "s0", "--with-stance", "--task", "reach"])
    eval_pipeline.main(["--system1", run, "--system0", "s0", "--out-dir", "out/"])
    eval_pipeline.main(["--system1", run, "--out-dir", "out/"])
    eval_pipeline.main(["--system1", run, "--system0", "stance", "--out-dir", "out/"])
    eval_pipeline.main(["--system1", run, "--system0", "g1_walk", "--out-dir", "out/"])
    (both, _), (one, _), (shipped, _), (stance, _), (walk, _) = calls
    default = eval_pipeline.default_out_dir(run, "reach")
    assert default == str(tmp_path / "finetune" / "eval_pipeline" / "reach")
    assert both[:3] == (run, ["s0", None], [default, default + "_stance"])
    assert one[:3] == (run, ["s0"], ["out/"])
    # Without --system0, and with "stance", the scripted stance holds the legs.
    assert shipped[1] == [None] and stance[1] == [None] and walk[1] == ["g1_walk"]


def test_pipeline_refuses_replan_longer_than_chunk(pipeline):
    with pytest.raises(ValueError, match="replan_every"):
        Pipeline(pipeline.task, pipeline.system1,
                 SynchronousExecutor(replan_every=pipeline.system1.chunk_len + 1))


# ------------------------------------------------------------------------------ evaluation
def test_wilson_interval_by_hand():
    lo, hi = eval_pipeline.wilson_interval(8, 10)
    # p = 0.8, n = 10, z = 1.96: centre (0.8 + 0.19207) / 1.38415, half-width
    # 1.96 * sqrt(0.016 + 0.0096040) / 1.38415.
    assert lo == pytest.approx(0.4902, abs=1e-3) and hi == pytest.approx(0.9433, abs=1e-3)
    assert eval_pipeline.wilson_interval(0, 5)[0] == 0.0 < eval_pipeline.wilson_interval(0, 5)[1]
    assert eval_pipeline.wilson_interval(5, 5)[1] == pytest.approx(1.0)
    assert eval_pipeline.wilson_interval(0, 0) == (0.0, 1.0)


def test_metrics_on_handmade_records():
    e, t, dt = 4, 8, 0.1
    actions = np.zeros((e, t, G1_36.dim))
    # Episode 0's first upper-body target follows t^3 (rad at t steps): third difference 6.
    actions[0, :, G1_UPPER_BODY.start] = np.arange(t) ** 3
    success = np.zeros((e, t), bool)
    success[0, 3:] = True  # first holds at step index 3 -> 0.4 s
    success[1, 5:] = True  # 0.6 s
    success[2, 6:] = True  # but diverged: a failure
    nonfinite = np.zeros((e, t), bool)
    nonfinite[2, 2] = True
    fallen = np.zeros((e, t), bool)
    fallen[3, 4:] = True
    records = {"success": success, "fallen": fallen, "nonfinite": nonfinite,
               "distance": np.full((e, t), 0.2), "actions": actions,
               "next_states": np.zeros((e, t, G1_36.dim)), "hand": np.array([0, 1, 0, 1])}
    m = eval_pipeline.summarize_rollout(records, dt)
    assert m["successes"] == 2 and m["success_rate"] == 0.5
    assert m["success_ci95"] == pytest.approx(list(eval_pipeline.wilson_interval(2, 4)))
    assert m["time_to_success_s"] == pytest.approx(0.5)  # median of 0.4 and 0.6
    assert m["fall_rate"] == 0.25 and m["nonfinite_reset_rate"] == 0.25
    upper = len(range(*G1_UPPER_BODY.indices(G1_36.dim)))
    expected_jerk = 6.0 * (t - 3) / (e * (t - 3) * upper) / dt ** 3
    assert m["action_jerk"] == pytest.approx(expected_jerk)
    assert m["success_rate_by_hand"] == {"left": 0.5, "right": 0.5}
    assert m["command_tracking_error"]["torso_roll"] == 0.0


def test_evaluate_writes_metrics_plot_and_summary(pipeline, records, tmp_path, capsys):
    info = eval_pipeline.RunInfo(task="debug", system1="system1", system1_step=POSTTRAIN_STEPS,
                                 system0=eval_pipeline.STANCE_NOTE, system0_step=None,
                                 replan_every=REPLAN_EVERY, chunk_len=pipeline.system1.chunk_len,
                                 num_sample_steps=pipeline.num_sample_steps)
    # Same sizes as the `records` fixture: the compiled rollout is reused.
    metrics = eval_pipeline.evaluate(pipeline, info, NUM_EPISODES, seed=1,
                                     out_dir=str(tmp_path), num_steps=NUM_STEPS)
    assert pipeline._jitted_rollout._cache_size() == 1
    saved = json.loads((tmp_path / "metrics.json").read_text())
    # A blind System-2 renders nothing, so nothing is randomised.
    assert saved["visual_randomization"] is None and saved["run"]["visual_randomization"] == "off"
    for key in ("success_rate", "success_ci95", "time_to_success_s", "fall_rate",
                "action_jerk", "command_tracking_error", "final_distance_m"):
        assert key in saved, key
    assert saved["num_episodes"] == NUM_EPISODES and saved["num_steps"] == NUM_STEPS
    assert 0.0 <= saved["success_ci95"][0] <= saved["success_rate"] <= saved["success_ci95"][1]
    assert math.isfinite(saved["action_jerk"])
    assert metrics["final_distance_m"] == pytest.approx(float(records["distance"][:, -1].mean()))
    assert (tmp_path / "pipeline.png").stat().st_size > 0
    # Episode 0's video: one frame per control step plus the reset pose.
    assert records["episode0_qpos"].shape == (NUM_STEPS + 1, pipeline.task.mj_model.nq)
    assert np.all(np.isfinite(records["episode0_qpos"]))
    assert (tmp_path / "rollout.mp4").stat().st_size > 0
    summary = (tmp_path / "summary.txt").read_text()
    assert "rollout.mp4" in summary
    assert "scripted stance" in summary and "Wilson" in summary
    assert len(summary.splitlines()) <= 20  # one screen
    assert "success" in capsys.readouterr().out


@pytest.mark.slow
def test_evaluate_pipeline_from_run_dirs_and_cli(system1_run, tmp_path):
    out = tmp_path / "eval"
    eval_pipeline.main(["--system1", system1_run, "--episodes", "2", "--steps", "6",
                        "--replan-every", "3", "--out-dir", str(out)])
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["num_episodes"] == 2 and saved["run"]["replan_every"] == 3
    assert saved["run"]["system0_step"] is None


# ------------------------------------------------------------------------------ async and RTC
DELAY = 2  # control steps of modelled System-1 latency (< REPLAN_EVERY)


def _mode_pipeline(pipeline, mode):
    return Pipeline(pipeline.task, pipeline.system1, make_executor(mode, REPLAN_EVERY, DELAY))


@pytest.fixture(scope="module")
def async_pipeline(pipeline):
    return _mode_pipeline(pipeline, "async")


@pytest.fixture(scope="module")
def async_records(async_pipeline):
    return jax.device_get(async_pipeline.rollout(jax.random.PRNGKey(1), NUM_EPISODES, NUM_STEPS))


@pytest.fixture(scope="module")
def rtc_pipeline(pipeline):
    return _mode_pipeline(pipeline, "rtc")


@pytest.fixture(scope="module")
def rtc_records(rtc_pipeline):
    return jax.device_get(rtc_pipeline.rollout(jax.random.PRNGKey(1), NUM_EPISODES, NUM_STEPS))


def _assert_plain_first_chunk_then_different(recs, async_recs) -> None:
    """The first chunk (played until the second arrives at REPLAN_EVERY + DELAY) is the plain
    async sample; the chunks after it are conditioned on the executed rows and differ."""
    first_arrival = REPLAN_EVERY + DELAY
    late, plain = recs["actions_normalised"], async_recs["actions_normalised"]
    np.testing.assert_allclose(late[:, :first_arrival], plain[:, :first_arrival], atol=1e-5)
    assert not np.allclose(late[:, first_arrival:], plain[:, first_arrival:], atol=1e-3)


def _assert_finite_rollout(recs):
    for name in ("states", "next_states", "actions", "actions_normalised"):
        assert recs[name].shape == (NUM_EPISODES, NUM_STEPS, G1_36.dim), name
        assert np.isfinite(recs[name]).all(), name
    assert not recs["nonfinite"].any()


@pytest.mark.slow
def test_asynchronous_rollout_keeps_playing_the_first_chunk_through_the_delay(
        async_records, records):
    """Same key, same first chunk: the first REPLAN_EVERY actions are the synchronous ones.
    Then the synchronous loop switches to its new chunk while the asynchronous one, whose new
    chunk is still being computed, plays on in the old one."""
    _assert_finite_rollout(async_records)
    sync, late = records["actions_normalised"], async_records["actions_normalised"]
    np.testing.assert_allclose(late[:, :REPLAN_EVERY], sync[:, :REPLAN_EVERY], atol=1e-5)
    delayed = slice(REPLAN_EVERY, REPLAN_EVERY + DELAY)
    assert not np.allclose(late[:, delayed], sync[:, delayed], atol=1e-3)


@pytest.mark.slow
def test_rtc_rollout_inpaints_the_chunks_after_the_first(rtc_records, async_records,
                                                          rtc_pipeline):
    """RTC plays the asynchronous schedule. Its first chunk has nothing to continue (zero
    weights: the plain sample), so the first REPLAN_EVERY + DELAY actions are the asynchronous
    ones; from the first arrival on, the chunk was inpainted towards the old one and differs."""
    _assert_finite_rollout(rtc_records)
    first_arrival = REPLAN_EVERY + DELAY
    rtc, plain = rtc_records["actions_normalised"], async_records["actions_normalised"]
    np.testing.assert_allclose(rtc[:, :first_arrival], plain[:, :first_arrival], atol=1e-5)
    assert not np.allclose(rtc[:, first_arrival:], plain[:, first_arrival:], atol=1e-3)
    assert rtc_pipeline._jitted_rollout._cache_size() == 1


@pytest.mark.slow
def test_guided_rtc_rollout_runs_the_vjp_sampler_in_the_loop(async_pipeline, async_records):
    """The exact RTC sampler (a VJP through the MM-DiT at every flow step, under the replan
    `cond`, vmapped over episodes) compiles into the rollout and, like "rtc", leaves the first
    chunk plain and guides the later ones."""
    guided_pipeline = _mode_pipeline(async_pipeline, "rtc_guided")
    guided = jax.device_get(guided_pipeline.rollout(jax.random.PRNGKey(1), NUM_EPISODES,
                                                    NUM_STEPS))
    _assert_finite_rollout(guided)
    _assert_plain_first_chunk_then_different(guided, async_records)


@pytest.mark.slow  # a rollout program of its own: minutes of MJX compile on a CPU
def test_trained_rtc_rollout_conditions_the_chunks_after_the_first(async_pipeline, async_records):
    """Training-time RTC's sampler (each episode's executed rows given clean at tau = 1, the
    hoisted table's tau = 1 row selected per token, vmapped over episodes) compiles into the
    rollout; the first chunk has no prefix and is the plain sample, later ones continue the
    executed rows and differ. The fixture's checkpoint was trained without training-time RTC:
    this checks the plumbing, not the policy."""
    trained_pipeline = _mode_pipeline(async_pipeline, "rtc_trained")
    trained = jax.device_get(trained_pipeline.rollout(jax.random.PRNGKey(1), NUM_EPISODES,
                                                      NUM_STEPS))
    _assert_finite_rollout(trained)
    _assert_plain_first_chunk_then_different(trained, async_records)


def test_cli_refuses_rtc_trained_for_a_checkpoint_trained_without_it(system1_run, tmp_path):
    out = tmp_path / "out"
    with pytest.raises(SystemExit, match="trained without flow.training_rtc"):
        eval_pipeline.main(["--system1", system1_run, "--episodes", "2", "--out-dir", str(out),
                            "--executor", "rtc_trained"])
    assert not out.exists()


@pytest.mark.slow
def test_latency_simulator_of_a_constant_delay_is_the_constant_executor(async_pipeline,
                                                                          async_records):
    """A simulated latency of DELAY control periods (in ms, rounded up) gives every episode
    and chunk that delay: the same actions as the executor's own constant delay, with the
    table in the record."""
    delay_ms = DELAY * 1000.0 * async_pipeline.control_dt
    simulated = Pipeline(async_pipeline.task, async_pipeline.system1,
                         make_executor("async", REPLAN_EVERY), latency=constant_latency(delay_ms))
    records = jax.device_get(simulated.rollout(jax.random.PRNGKey(1), NUM_EPISODES, NUM_STEPS))
    np.testing.assert_array_equal(records["delay_steps"],
                                  np.full((NUM_EPISODES, -(-NUM_STEPS // REPLAN_EVERY)), DELAY))
    np.testing.assert_allclose(records["actions_normalised"], async_records["actions_normalised"],
                               atol=1e-6)
    with pytest.raises(ValueError, match="exceeds chunk_len|must lie in"):
        Pipeline(async_pipeline.task, async_pipeline.system1,
                 make_executor("async", async_pipeline.system1.chunk_len),
                 latency=constant_latency(1000.0))


@pytest.mark.slow
def test_evaluate_records_the_executor(rtc_pipeline, rtc_records, tmp_path):
    info = eval_pipeline.RunInfo(task="debug", system1="system1", system1_step=POSTTRAIN_STEPS,
                                 system0=eval_pipeline.STANCE_NOTE, system0_step=None,
                                 replan_every=REPLAN_EVERY,
                                 chunk_len=rtc_pipeline.system1.chunk_len,
                                 num_sample_steps=rtc_pipeline.num_sample_steps,
                                 executor="rtc", delay=DELAY)
    eval_pipeline.evaluate(rtc_pipeline, info, NUM_EPISODES, seed=1, out_dir=str(tmp_path),
                           num_steps=NUM_STEPS, quiet=True, render=False)
    assert rtc_pipeline._jitted_rollout._cache_size() == 1  # the fixture's program
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["run"]["executor"] == "rtc" and saved["run"]["delay"] == DELAY
    assert saved["success_per_episode"] == eval_pipeline.summarize_rollout(
        rtc_records, rtc_pipeline.control_dt)["success_per_episode"]
    assert f"rtc executor, replan every {REPLAN_EVERY}, delay {DELAY}" in (
        tmp_path / "summary.txt").read_text()


def test_cli_refuses_an_executor_that_does_not_fit_before_compiling(system1_run, tmp_path):
    out = tmp_path / "out"
    chunk = get_train_config("posttrain_debug").data.chunk_len
    base = ["--system1", system1_run, "--episodes", "2", "--out-dir", str(out)]
    with pytest.raises(SystemExit, match=r"delay=4 must lie in \[0, replan_every=4\)"):
        eval_pipeline.main(base + ["--executor", "async", "--replan-every", "4", "--delay", "4"])
    with pytest.raises(SystemExit, match=rf"replan_every={chunk - 2} \+ delay=3 exceeds "
                                         rf"chunk_len={chunk}"):
        eval_pipeline.main(base + ["--executor", "rtc", "--replan-every", str(chunk - 2),
                                   "--delay", "3"])
    with pytest.raises(SystemExit, match=r"delay=-1 must lie in \[0, replan_every="):
        eval_pipeline.main(base + ["--delay", "-1"])
    with pytest.raises(SystemExit):  # argparse: not one of sync, async, rtc
        eval_pipeline.main(base + ["--executor", "temporal_ensemble"])
    assert not out.exists()


@pytest.mark.slow
def test_evaluate_pipeline_cli_with_rtc(system1_run, tmp_path):
    out = tmp_path / "eval_rtc"
    eval_pipeline.main(["--system1", system1_run, "--episodes", "2", "--steps", "6",
                        "--replan-every", "3", "--executor", "rtc", "--delay", "1",
                        "--no-render", "--out-dir", str(out)])
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["run"]["executor"] == "rtc" and saved["run"]["delay"] == 1
    assert saved["run"]["replan_every"] == 3 and saved["num_steps"] == 6


# ------------------------------------------------------------------------------ camera + VLM
# The tiny Qwen3-VL preset's smallest frame: one 2x2 block of its 16-pixel patches, one merged
# image token; one bucket that holds the reach prompts (chat template, image, instruction).
VLM_CONFIG = System2Config(source="qwen3_vl", image_height=32, image_width=32,
                           text_buckets=(96,),
                           feature_dim=get_train_config("posttrain_debug").model.context_dim)


@pytest.fixture(scope="module")
def vlm_pipeline(pipeline):
    """The fixture's System-1 reading the tiny Qwen3-VL over the ray-cast head camera (random
    weights and a System-1 trained on text features: the plumbing, not a policy)."""
    system2 = context.make_loop_system2("qwen3_vl", pipeline.system1, pipeline.task.instructions,
                                        VLM_CONFIG)
    return Pipeline(pipeline.task, pipeline.system1,
                    SynchronousExecutor(replan_every=REPLAN_EVERY), system2=system2)


def _g1_worlds(task, arm_pitches):
    """A batch of `mjx.Data`, one world per shoulder pitch of both arms, the robot standing."""
    m = task.mj_model
    shoulders = c.joint_indices(m, [f"{side}_shoulder_pitch_joint" for side in c.SIDES])
    elbows = c.joint_indices(m, [f"{side}_elbow_joint" for side in c.SIDES])
    worlds = []
    for pitch in arm_pitches:
        data = mujoco.MjData(m)
        data.qpos[:] = default_qpos(m, task.config.robot)
        data.qpos[shoulders] = pitch
        data.qpos[elbows] = 0.4
        mujoco.mj_forward(m, data)
        worlds.append(mjx.put_data(m, data))
    return jax.tree.map(lambda *xs: jnp.stack(xs), *worlds)


def test_vlm_context_renders_the_head_camera_and_encodes_it(vlm_pipeline):
    """The per-chunk System-2 alone: the head camera ray-cast at the source's size, then the
    tiny Qwen3-VL over the frame and the instruction's token ids."""
    system2 = vlm_pipeline.system2
    assert system2.needs_images and (system2.camera.height, system2.camera.width) == (32, 32)
    worlds = _g1_worlds(vlm_pipeline.task, [0.0, -0.9])  # the arms down, then raised forward
    token_ids = jnp.asarray(system2.token_ids)[jnp.asarray([0, 0])]
    run = jax.jit(lambda params, ids, data: vlm_pipeline.context(params, ids, data, {}))
    (tokens, mask), frames = run(system2.params, token_ids, worlds)
    frames = np.asarray(frames)
    assert frames.shape == (2, 32, 32, 3) and frames.dtype == np.uint8
    # Arms down, the camera sees the (evenly lit) floor; raised, the hands come into view.
    assert len(np.unique(frames[1].reshape(-1, 3), axis=0)) > 1
    assert not np.array_equal(frames[0], frames[1])
    assert tokens.shape == (2, VLM_CONFIG.text_buckets[-1], VLM_CONFIG.feature_dim)
    assert np.isfinite(np.asarray(tokens)).all()
    real = int((system2.token_ids[0] != system2.source.pad_id).sum())
    assert int(mask[0].sum()) == real
    # Same words, other frames: the tokens after the image differ.
    assert not np.allclose(np.asarray(tokens[0, real - 1]), np.asarray(tokens[1, real - 1]))


def test_context_width_mismatch_is_refused_before_compiling(pipeline, system1_run, tmp_path):
    narrow = dataclasses.replace(VLM_CONFIG, feature_dim=24)
    with pytest.raises(context.System2Error,
                       match=r"'qwen3_vl' \(qwen3_vl\) gives 24-dim tokens.*reads 64-dim.*"
                             r"trained on 'oracle'.*without retraining"):
        context.make_loop_system2("qwen3_vl", pipeline.system1, INSTRUCTIONS, narrow)
    out = tmp_path / "out"
    with pytest.raises(context.System2Error, match="24-dim"):
        eval_pipeline.evaluate_pipeline(system1_run, None, "debug", 2, 0, str(out),
                                        system2="qwen3_vl", system2_config=narrow)
    assert not out.exists()
    with pytest.raises(SystemExit):  # argparse: not a System-2 choice
        eval_pipeline.main(["--system1", system1_run, "--system2", "clip"])


@pytest.mark.slow
def test_closed_loop_with_the_camera_and_the_vlm(vlm_pipeline):
    """The whole loop, one compiled program: at every new chunk the head camera of every world is
    ray-cast and encoded by Qwen3-VL, and System-1 samples from those tokens."""
    recs = jax.device_get(vlm_pipeline.rollout(jax.random.PRNGKey(1), NUM_EPISODES, NUM_STEPS))
    _assert_finite_rollout(recs)
    assert vlm_pipeline._jitted_rollout._cache_size() == 1
    frames = recs["episode0_frames"]
    assert frames.shape == (NUM_STEPS, 32, 32, 3) and frames.dtype == np.uint8
    requests = list(range(0, NUM_STEPS, REPLAN_EVERY))
    for t in range(NUM_STEPS):  # System-2 runs at chunk rate: the frame of the latest request
        np.testing.assert_array_equal(frames[t], frames[t - t % REPLAN_EVERY])
    seen = frames[requests]
    assert any(not np.array_equal(seen[0], later) for later in seen[1:]), \
        "the robot moved, so later chunk requests should see other frames"


# ------------------------------------------------------------------------------ points3d
POINTS3D_CONFIG = System2Config(source="points3d", image_height=16, image_width=16,
                                num_tokens=4, num_points=8, num_candidates=64,
                                feature_dim=get_train_config("posttrain_debug").model.context_dim)


@pytest.fixture(scope="module")
def points3d_pipeline(pipeline):
    """The fixture's System-1 reading 3D scene tokens of the ray-cast head camera's depth
    (the plumbing, not a policy: it was trained on text and scene-token features)."""
    system2 = context.make_loop_system2("points3d", pipeline.system1,
                                        pipeline.task.instructions, POINTS3D_CONFIG)
    assert system2.needs_depth and (system2.camera.height, system2.camera.width) == (16, 16)
    return Pipeline(pipeline.task, pipeline.system1,
                    SynchronousExecutor(replan_every=REPLAN_EVERY), system2=system2)


def test_points3d_context_unprojects_the_rendered_depth(points3d_pipeline):
    """The per-chunk System-2 alone: RGB and depth from one cast of the head camera, the
    depth unprojected in the torso frame. With the arms raised forward the hands come between
    the camera and the floor, so some points come nearer the camera."""
    system2 = points3d_pipeline.system2
    worlds = _g1_worlds(points3d_pipeline.task, [0.0, -0.9])
    token_ids = jnp.asarray(system2.token_ids)[jnp.asarray([0, 0])]

    def run(params, ids, data):
        frames, depth = points3d_pipeline.camera_views(data)
        return frames, depth, system2.source.encode_points(params, frames, ids, depth=depth)

    frames, depth, out = jax.device_get(jax.jit(run)(system2.params, token_ids, worlds))
    assert frames.shape == (2, 16, 16, 3) and depth.shape == (2, 16, 16)
    assert out.tokens.shape == (2, 12, POINTS3D_CONFIG.feature_dim)
    assert out.mask[:, 4:].all() and np.isfinite(out.tokens).all()
    # The points agree with the MuJoCo camera: back in the world they are where each world's
    # camera pose puts the torso-frame points.
    m = points3d_pipeline.task.mj_model
    torso = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, c.TORSO_BODY)
    for world in range(2):
        xpos = np.asarray(worlds.xpos[world, torso])
        xmat = np.asarray(worlds.xmat[world, torso]).reshape(3, 3)
        world_points = out.positions[world, 4:] @ xmat.T + xpos
        camera = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, c.HEAD_CAMERA)
        cam_pos = np.asarray(worlds.cam_xpos[world, camera])
        cam_mat = np.asarray(worlds.cam_xmat[world, camera]).reshape(3, 3)
        z_depth = -(world_points - cam_pos) @ cam_mat[:, 2]
        assert (z_depth > 0).all() and (z_depth <= POINTS3D_CONFIG.max_depth + 1e-4).all()
    nearest = [np.linalg.norm(out.positions[w, 4:] - np.asarray(system2.source.mount.position),
                              axis=1).min() for w in range(2)]
    assert nearest[1] < nearest[0]


def test_points3d_refuses_another_head_camera_mount(pipeline):
    from psi0_jax.system2.points3d import CameraMount  # noqa: PLC0415

    system2 = context.make_loop_system2("points3d", pipeline.system1,
                                        pipeline.task.instructions, POINTS3D_CONFIG)
    mount = system2.source.mount
    system2.source.mount = CameraMount(mount.rotation, (0.0, 0.0, 0.5), mount.fovy)
    with pytest.raises(PipelineError, match="head camera mount.*position"):
        Pipeline(pipeline.task, pipeline.system1,
                 SynchronousExecutor(replan_every=REPLAN_EVERY), system2=system2)


@pytest.mark.slow
def test_closed_loop_with_points3d(points3d_pipeline):
    """The whole loop with points3d, one compiled program: at every new chunk the head camera's
    RGB and depth are cast, unprojected, sampled and encoded, and System-1 samples from them."""
    recs = jax.device_get(points3d_pipeline.rollout(jax.random.PRNGKey(1), NUM_EPISODES,
                                                    NUM_STEPS))
    _assert_finite_rollout(recs)
    assert points3d_pipeline._jitted_rollout._cache_size() == 1
    frames = recs["episode0_frames"]
    assert frames.shape == (NUM_STEPS, 16, 16, 3)
    for t in range(NUM_STEPS):
        np.testing.assert_array_equal(frames[t], frames[t - t % REPLAN_EVERY])


# ------------------------------------------------------------------------------ visual DR
# Per-episode draws only (no per-frame noise), so a frame shows the episode's draw alone.
EPISODE_LOOK = VisualRandomizationConfig(color_scale=(0.7, 1.3), brightness=(0.7, 1.3),
                                         light_angle=0.5, camera_pos=0.02, camera_rot=0.03)


@pytest.fixture(scope="module")
def randomized_vlm_pipeline(pipeline):
    system2 = context.make_loop_system2("qwen3_vl", pipeline.system1, pipeline.task.instructions,
                                        VLM_CONFIG, visual_randomization=EPISODE_LOOK)
    return Pipeline(pipeline.task, pipeline.system1,
                    SynchronousExecutor(replan_every=REPLAN_EVERY), system2=system2)


def _mode_colour(frame):
    colours, counts = np.unique(np.asarray(frame).reshape(-1, 3), axis=0, return_counts=True)
    return tuple(colours[np.argmax(counts)])


def test_visual_randomization_gives_each_episode_its_own_view(randomized_vlm_pipeline):
    """One state in two worlds: each world's episode draw shows it its own way, and the same
    draw shows it the same way again."""
    loop = randomized_vlm_pipeline
    assert loop.visually_randomized and loop.system2.camera.randomization == EPISODE_LOOK
    assert (loop.system2.camera.height, loop.system2.camera.width) == (32, 32)
    worlds = _g1_worlds(loop.task, [-0.9, -0.9])
    visual = loop.draw_visual_params(jax.random.split(jax.random.PRNGKey(0), 2))
    frames = jax.jit(loop.camera_frames)
    first = np.asarray(frames(worlds, visual))
    assert first.shape == (2, 32, 32, 3) and first.dtype == np.uint8
    assert _mode_colour(first[0]) != _mode_colour(first[1])
    np.testing.assert_array_equal(np.asarray(frames(worlds, visual)), first)


def test_points3d_unprojects_the_randomized_depth(points3d_pipeline):
    """With randomisation on, the depth points3d unprojects is each episode's (its draw's mount
    error, the frame's depth noise and dropout), so two episodes of one state see it apart; off,
    it is the plain render's."""
    base = points3d_pipeline

    def loop(name):
        system2 = context.make_loop_system2("points3d", base.system1, base.task.instructions,
                                            POINTS3D_CONFIG,
                                            visual_randomization=VISUAL_RANDOMIZATIONS.get(name))
        return Pipeline(base.task, base.system1, SynchronousExecutor(replan_every=REPLAN_EVERY),
                        system2=system2)

    randomized, off = loop("strong"), loop("off")
    assert randomized.visually_randomized and not off.visually_randomized
    assert randomized.system2.needs_depth and off.system2.camera == base.system2.camera
    render = make_camera_renderer(base.task.mj_model, base.system2.camera, c.HEAD_CAMERA)
    source = randomized.system2.source
    worlds = _g1_worlds(base.task, [-0.9, -0.9])
    token_ids = jnp.asarray(randomized.system2.token_ids)[jnp.asarray([0, 0])]
    episode_keys = jax.random.split(jax.random.PRNGKey(0), 2)
    frame_keys = jax.vmap(lambda k: jax.random.fold_in(k, 0))(episode_keys)

    @jax.jit
    def run(params, ids, data):
        visual = randomized.draw_visual_params(episode_keys)
        frames, depth = randomized.camera_views(data, True, visual, frame_keys)
        seen, _ = randomized.context(params, ids, data, {}, visual, frame_keys)
        plain = jax.vmap(lambda d: render(d)[1])(data)
        return (depth, plain, off.camera_views(data)[1], seen.tokens,
                source.encode(params, frames, ids, depth=depth).tokens,
                source.encode(params, frames, ids, depth=plain).tokens)

    depth, plain, depth_off, seen, own, with_plain = jax.device_get(
        run(randomized.system2.params, token_ids, worlds))
    assert depth.shape == plain.shape == (2, 16, 16) and (depth >= 0).all()
    np.testing.assert_array_equal(plain[0], plain[1])
    assert not np.array_equal(depth[0], depth[1])
    assert not np.array_equal(depth[0], plain[0]) and not np.array_equal(depth[1], plain[1])
    np.testing.assert_array_equal(depth_off, plain)
    # The context is made from the randomised depth, not a plain cast beside the noisy frames.
    np.testing.assert_allclose(seen, own, rtol=1e-6, atol=1e-6)
    assert np.abs(seen - with_plain).max() > 1e-3


def test_visual_randomization_is_refused_for_a_blind_system2(pipeline, system1_run, tmp_path):
    mild = VISUAL_RANDOMIZATIONS.get("mild")
    with pytest.raises(context.System2Error, match="'text' reads no images.*qwen3_vl"):
        context.make_loop_system2("text", pipeline.system1, INSTRUCTIONS,
                                  visual_randomization=mild)
    with pytest.raises(ConfigError, match=r"'visual_randomization.depth_dropout'.*\[0, 1.0\)"):
        context.make_loop_system2("qwen3_vl", pipeline.system1, INSTRUCTIONS, VLM_CONFIG,
                                  visual_randomization=VisualRandomizationConfig(
                                      depth_dropout=1.5))
    out = tmp_path / "out"  # the checkpoint was trained on 'oracle', which is blind
    with pytest.raises(SystemExit, match="reads no images"):
        eval_pipeline.main(["--system1", system1_run, "--visual-randomization", "mild",
                            "--no-render", "--out-dir", str(out)])
    with pytest.raises(SystemExit):  # argparse: not a preset
        eval_pipeline.main(["--system1", system1_run, "--visual-randomization", "wild"])
    assert not out.exists()


@pytest.mark.slow
def test_closed_loop_with_a_randomized_camera(randomized_vlm_pipeline, vlm_pipeline):
    """The same seeded episodes as the plain camera's loop: the same reset seen another way, and
    one draw per episode held for every chunk request (the floor, a flat, directionally lit
    plane and the commonest colour in view, keeps one colour)."""
    recs = jax.device_get(randomized_vlm_pipeline.rollout(jax.random.PRNGKey(1), NUM_EPISODES,
                                                          NUM_STEPS))
    _assert_finite_rollout(recs)
    frames = recs["episode0_frames"]
    assert frames.shape == (NUM_STEPS, 32, 32, 3)
    requests = list(range(0, NUM_STEPS, REPLAN_EVERY))
    assert len({_mode_colour(frames[t]) for t in requests}) == 1
    plain = jax.device_get(vlm_pipeline.rollout(jax.random.PRNGKey(1), NUM_EPISODES, NUM_STEPS))
    np.testing.assert_array_equal(recs["states"][:, 0], plain["states"][:, 0])
    assert _mode_colour(frames[0]) != _mode_colour(plain["episode0_frames"][0])


# ------------------------------------------------------------------------------ delay sweep
def test_delay_tables_the_executor_cannot_play_are_refused_before_compiling(pipeline):
    with pytest.raises(ValueError, match=r"delay_steps has shape \(3, 2\)"):
        pipeline.check_delay_steps(np.zeros((3, 2), np.int32), NUM_EPISODES)
    with pytest.raises(ValueError, match="whole control steps"):
        pipeline.check_delay_steps(np.zeros((NUM_EPISODES, 2)), NUM_EPISODES)
    with pytest.raises(ValueError, match=rf"delay={REPLAN_EVERY} must lie in"):
        pipeline.check_delay_steps(np.full((NUM_EPISODES, 2), REPLAN_EVERY), NUM_EPISODES)
    with pytest.raises(ValueError, match="must be >= 0|must lie in"):
        pipeline.check_delay_steps(np.full((NUM_EPISODES, 2), -1), NUM_EPISODES)
    assert pipeline.programs_compiled() <= 1  # nothing compiled for the refusals


@pytest.mark.slow  # a rollout program per executor: minutes of MJX compile on a CPU
def test_delay_sweep_cli_runs_every_executor_on_the_same_episodes(system1_run, records,
                                                                   pipeline, tmp_path, capsys):
    """`--delays` through the CLI: every executor but rtc_trained (the fixture's checkpoint
    has no training-time RTC: skipped with a note) at every delay on the seed's episodes, one
    compile per executor; the synchronous executor at 0 ms is the plain evaluation."""
    out = tmp_path / "sweep"
    eval_pipeline.main(["--system1", system1_run, "--episodes", str(NUM_EPISODES), "--seed",
                        "1", "--steps", str(NUM_STEPS), "--replan-every", str(REPLAN_EVERY),
                        "--delays", "0,33,66,100,160,200,300", "--out-dir", str(out)])
    printed = capsys.readouterr().out
    assert "rtc_trained skipped" in printed and "flow.training_rtc" in printed
    sweep = json.loads((out / "delay_sweep.json").read_text())
    assert (out / "delay_sweep.png").stat().st_size > 0
    expected = [name for name in eval_pipeline.EXECUTORS if name != "rtc_trained"]
    assert sweep["executors"] == expected and list(sweep["results"]) == expected
    assert set(sweep["skipped"]) == {"rtc_trained"}
    assert sweep["delays_ms"] == [0, 33, 66, 100, 160, 200, 300]
    # ceil(ms / 33.3 ms), clipped to replan_every - 1 = 3.
    assert sweep["delay_steps"] == [0, 1, 2, 3, 3, 3, 3]
    assert sweep["delay_clipped"] == [False] * 4 + [True] * 3
    assert sweep["chunk_len"] == pipeline.system1.chunk_len
    assert sweep["replan_every"] == REPLAN_EVERY and sweep["replan_every_source"] == \
        "--replan-every"
    assert sweep["seed"] == 1 and sweep["num_episodes"] == NUM_EPISODES
    keys = {"delay_ms", "delay_steps", "successes", "success_rate", "success_ci95",
            "time_to_success_mean_s", "time_to_success_median_s", "action_jerk", "falls",
            "fall_rate", "nonfinite_reset_rate", "final_distance_m", "success_per_episode",
            "episode_digest", "wall_seconds"}
    digests = set()
    for name, points in sweep["results"].items():
        assert [p["delay_ms"] for p in points] == sweep["delays_ms"], name
        assert [p["delay_steps"] for p in points] == sweep["delay_steps"], name
        assert sweep["programs_compiled"][name] == 1, name  # every delay, one program
        for p in points:
            assert set(p) == keys, name
            lo, hi = p["success_ci95"]
            assert 0.0 <= lo <= p["success_rate"] <= hi <= 1.0
            assert math.isfinite(p["action_jerk"]) and p["falls"] >= 0
            assert len(p["success_per_episode"]) == NUM_EPISODES
            digests.add(p["episode_digest"])
    # Identical episodes (resets, instructions, targets) for every executor and delay, and
    # they are the plain evaluation's episodes of the same seed.
    assert digests == {sweep["episodes"]["digest"]}
    assert digests == {delay_sweep.episode_digest(records)}
    # Synchronous at 0 ms is the plain synchronous evaluation of the same seed: its success,
    # and its trajectory (the final distances) too.
    plain = eval_pipeline.summarize_rollout(records, pipeline.control_dt)
    sync0 = sweep["results"]["sync"][0]
    assert sync0["success_per_episode"] == plain["success_per_episode"]
    assert sync0["success_rate"] == plain["success_rate"]
    assert sync0["final_distance_m"] == pytest.approx(plain["final_distance_m"], abs=1e-5)
    # Asynchronous at 0 ms is the synchronous executor; with a delay it plays other actions.
    async_points = sweep["results"]["async"]
    assert async_points[0]["final_distance_m"] == pytest.approx(sync0["final_distance_m"],
                                                                abs=1e-5)
    assert async_points[3]["action_jerk"] != pytest.approx(async_points[0]["action_jerk"])


@pytest.mark.slow  # the moving task's rollout: a compile of its own
def test_delay_sweep_on_the_moving_target(system1_run, tmp_path):
    """A System-1 trained on the static reach reads the moving variant's scene token (the
    target's current position); the sweep runs on it end to end."""
    out = tmp_path / "moving"
    sweep = eval_pipeline.delay_sweep_pipeline(
        system1_run, None, (0.0, 100.0), "reach_moving_debug", ("sync",), NUM_EPISODES, 1,
        str(out), REPLAN_EVERY, NUM_STEPS, quiet=True)
    assert sweep["task"] == "reach_moving_debug" and sweep["programs_compiled"] == {"sync": 1}
    assert [p["delay_steps"] for p in sweep["results"]["sync"]] == [0, 3]
    assert (out / "delay_sweep.json").exists() and (out / "delay_sweep.png").exists()
