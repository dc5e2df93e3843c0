"""The delay sweep's pieces that compile nothing: parsing and refusing --delays, the executor
choice, the ms -> control-step tables, the per-point metrics and the written JSON and plot.
The sweep end to end, from a checkpoint through the CLI, is in test_closed_loop.py (slow: a
rollout program per executor)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from psi0_jax.data.layouts import G1_36
from psi0_jax.pipeline import delay_sweep
from psi0_jax.pipeline import evaluate as eval_pipeline
from psi0_jax.pipeline.executors import EXECUTORS

DT = 1.0 / 30.0


def test_parse_delays():
    assert delay_sweep.parse_delays("0,33,66,100,160,200,300") == delay_sweep.DEFAULT_DELAYS_MS
    assert delay_sweep.parse_delays(" 12.5 , 0 ") == (12.5, 0.0)
    for bad, message in (("0,-5", r"'-5' must be a finite delay >= 0"),
                         ("0,fast", r"'fast' is not a number"),
                         ("0,,33", r"'' is not a number"),
                         ("nan", "finite"), ("inf", "finite"),
                         ("", "comma-separated delays"),
                         ("33,33", "repeats")):
        with pytest.raises(delay_sweep.DelaySweepError, match=message) as error:
            delay_sweep.parse_delays(bad)
        assert str(error.value).startswith("--delays: ")


@pytest.mark.parametrize("value, message", [("0,-5", "'-5' must be a finite delay >= 0"),
                                            ("10,abc", "'abc' is not a number"),
                                            ("", "give comma-separated delays")])
def test_cli_refuses_a_bad_delays_value_before_loading_anything(value, message, tmp_path,
                                                                capsys):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exit_info:
        eval_pipeline.main(["--system1", str(tmp_path / "no_such_run"), "--delays", value,
                            "--out-dir", str(out)])
    assert exit_info.value.code == 2  # argparse's usage error
    err = capsys.readouterr().err
    assert f"--delays: {message}" in err.replace('"', "'")
    assert not out.exists()


def test_cli_refuses_sweep_flags_that_clash(tmp_path, capsys):
    base = ["--system1", str(tmp_path / "run"), "--out-dir", str(tmp_path / "out")]
    with pytest.raises(SystemExit):
        eval_pipeline.main(base + ["--delays", "0,33", "--executor", "rtc"])
    assert "--delays runs every executor" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        eval_pipeline.main(base + ["--sweep-executors", "sync"])
    assert "give --delays" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        eval_pipeline.main(base + ["--delays", "0", "--sweep-executors", "sync,chunky"])
    assert "--sweep-executors: 'sync,chunky' names ['chunky']" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_cli_hands_the_sweep_its_arguments(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(eval_pipeline, "delay_sweep_pipeline",
                        lambda *args, **kwargs: calls.append((args, kwargs)))
    eval_pipeline.main(["--system1", "run", "--task", "reach_moving", "--episodes", "8",
                        "--seed", "3", "--delays", "0,160", "--sweep-executors", "sync,rtc",
                        "--out-dir", str(tmp_path)])
    (args, _), = calls
    assert args[:9] == ("run", None, (0.0, 160.0), "reach_moving", ("sync", "rtc"), 8, 3,
                        str(tmp_path), None)


def test_rtc_trained_is_skipped_with_a_note_or_refused_by_name():
    chosen, skipped = delay_sweep.select_executors(None, training_rtc=False)
    assert chosen == tuple(name for name in EXECUTORS if name != "rtc_trained")
    assert "flow.training_rtc" in skipped["rtc_trained"]
    assert delay_sweep.select_executors(None, training_rtc=True) == (tuple(EXECUTORS), {})
    with pytest.raises(delay_sweep.DelaySweepError, match="'rtc_trained' needs a checkpoint"):
        delay_sweep.select_executors(("sync", "rtc_trained"), training_rtc=False)
    assert delay_sweep.select_executors(("sync",), training_rtc=False) == (("sync",), {})


def test_delays_become_control_steps_as_the_latency_simulator_converts_them():
    # At 30 Hz, replanning every 10 steps: ceil(ms / 33.3 ms), at most 9 steps in flight.
    assert delay_sweep.delay_steps_of(delay_sweep.DEFAULT_DELAYS_MS, DT, 10) == [
        0, 1, 2, 3, 5, 6, 9]
    assert delay_sweep.delay_steps_of(delay_sweep.DEFAULT_DELAYS_MS, DT, 4) == [
        0, 1, 2, 3, 3, 3, 3]
    # The sweep's replan period: the 10 where the chunk allows, at most half a chunk.
    assert [delay_sweep.default_replan_every(h) for h in (30, 16, 8, 1)] == [10, 8, 4, 1]
    table = delay_sweep.constant_delay_table(5, num_episodes=3, num_steps=25, replan_every=10)
    assert table.shape == (3, 3) and table.dtype == np.int32 and np.all(table == 5)


def _records(num_episodes=4, num_steps=12, seed=0):
    rng = np.random.default_rng(seed)
    success = np.zeros((num_episodes, num_steps), bool)
    success[0, 5:] = True  # 0.2 s
    success[1, 8:] = True  # 0.3 s
    fallen = np.zeros((num_episodes, num_steps), bool)
    fallen[3, 6:] = True
    return {"success": success, "fallen": fallen,
            "nonfinite": np.zeros((num_episodes, num_steps), bool),
            "distance": rng.uniform(0.0, 0.2, (num_episodes, num_steps)),
            "actions": rng.normal(size=(num_episodes, num_steps, G1_36.dim)),
            "next_states": np.zeros((num_episodes, num_steps, G1_36.dim)),
            "states": rng.normal(size=(num_episodes, num_steps, G1_36.dim)),
            "hand": np.array([0, 1, 0, 1]), "instruction_id": np.array([0, 7, 2, 9]),
            "target_world": rng.normal(size=(num_episodes, 3))}


def test_sweep_point_metrics_and_episode_digest():
    records = _records()
    point = delay_sweep.sweep_point(records, DT)
    assert point["successes"] == 2 and point["success_rate"] == 0.5
    assert point["success_ci95"] == pytest.approx(list(eval_pipeline.wilson_interval(2, 4)))
    assert point["time_to_success_mean_s"] == pytest.approx((6 + 9) / 2 * DT)
    assert point["falls"] == 1 and point["fall_rate"] == 0.25
    assert point["action_jerk"] == pytest.approx(eval_pipeline.summarize_rollout(
        records, DT)["action_jerk"])
    assert point["success_per_episode"] == [True, True, False, False]
    # The digest sees the episodes' resets, not what the executor did with them.
    later = dict(records, actions=records["actions"] * 2, success=~records["success"])
    assert delay_sweep.episode_digest(later) == point["episode_digest"]
    other = dict(records, target_world=records["target_world"] + 0.01)
    assert delay_sweep.episode_digest(other) != point["episode_digest"]


def test_write_sweep_json_and_plot(tmp_path):
    points = [{"delay_ms": ms, "delay_steps": steps, **delay_sweep.sweep_point(_records(), DT)}
              for ms, steps in ((0.0, 0), (100.0, 3))]
    sweep = {"seed": 0, "num_episodes": 4, "num_steps": 12, "replan_every": 4, "task": "debug",
             "chunk_len": 8, "delays_ms": [0.0, 100.0], "delay_steps": [0, 3],
             "results": {"sync": points, "rtc": points},
             "skipped": {"rtc_trained": "skipped: no training_rtc"}}
    written = delay_sweep.write_sweep(sweep, str(tmp_path))
    assert written == [str(tmp_path / delay_sweep.SWEEP_FILE),
                       str(tmp_path / delay_sweep.SWEEP_PLOT)]
    assert json.loads((tmp_path / "delay_sweep.json").read_text()) == json.loads(
        json.dumps(sweep))
    assert (tmp_path / "delay_sweep.png").stat().st_size > 0
    table = delay_sweep.format_sweep(sweep)
    assert "rtc_trained: skipped" in table and table.count("50.0%") == 4
