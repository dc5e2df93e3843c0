"""`make demo`: the plan's checks, the pretraining stage on the tiny debug config, and (slow)
every stage end to end at the smallest sizes that still run each code path."""

import json
import os

import numpy as np
import pytest

from psi0_jax.pipeline import demo


def test_pretrain_stage_runs_reloads_and_evaluates(tmp_path, capsys):
    results = demo.main(["--stages", "pretrain", "--pretrain-config", "debug",
                         "--root", str(tmp_path), "--no-tensorboard"])
    out = capsys.readouterr().out
    assert "stage 1/1: pretrain" in out and "held-out chunks" in out and "[demo] done" in out
    run_dir = tmp_path / "demo"
    report = json.load(open(run_dir / "eval.json"))
    assert report["step"] == 20
    assert all(np.isfinite(v) for v in report.values())
    assert os.path.exists(run_dir / "loss.png")
    assert report["hold_still_wrist_error_cm"] > 0
    summary = json.load(open(tmp_path / "demo_summary.json"))
    assert list(summary["stages"]) == ["pretrain"]
    assert summary["stages"]["pretrain"]["wrist_error_cm"] == pytest.approx(
        results["pretrain"]["wrist_error_cm"])


@pytest.mark.parametrize(("argv", "message"), [
    (["--stages", "pretrain,walk"], "unknown stage"),
    (["--eval-episodes", "0"], "--eval-episodes"),
    (["--executor", "rtc_trained"], "finetune-config 'demo_finetune' trains without it"),
    (["--system0", "g1_wlak"], r"--system0: .*'g1_wlak' is neither.*g1_walk"),
])
def test_bad_plans_are_refused_before_any_work(tmp_path, argv, message, capsys):
    with pytest.raises(SystemExit, match=message):
        demo.main([*argv, "--root", str(tmp_path)])
    assert not os.listdir(tmp_path)


@pytest.mark.slow
def test_every_stage_runs_end_to_end_at_tiny_scale(tmp_path, capsys):
    results = demo.main([
        "--root", str(tmp_path), "--no-tensorboard", "--rl-updates", "2",
        "--pretrain-config", "debug", "--posttrain-config", "posttrain_debug",
        "--finetune-config", "finetune_debug", "--train-steps", "4",
        "--demo-episodes", "8", "--eval-episodes", "2"])
    assert list(results) == list(demo.STAGES)
    assert results["demos"]["num_kept"] >= 1
    assert results["posttrain"]["init_from"] == str(tmp_path / "demo")
    for label in ("three_tiers", "stance"):
        out_dir = results["closed_loop"]["evaluations"][label]["out_dir"]
        assert os.path.exists(os.path.join(out_dir, "metrics.json"))
    three = json.load(open(os.path.join(
        results["closed_loop"]["evaluations"]["three_tiers"]["out_dir"], "metrics.json")))
    # Stage 1 trains its tiny policy; the closed loop walks on the shipped one.
    assert os.path.isdir(tmp_path / "demo_system0" / "checkpoints")
    assert three["run"]["system0"] == "g1_walk"
    stance = json.load(open(os.path.join(
        results["closed_loop"]["evaluations"]["stance"]["out_dir"], "metrics.json")))
    assert stance["run"]["system0_step"] is None
    # Both lower bodies ran as one program on the same seeded episodes.
    assert three["lower_bodies_in_program"] == stance["lower_bodies_in_program"] == 2
    assert three["wall_seconds"] == stance["wall_seconds"]
    assert "closed loop (three_tiers, rtc)" in capsys.readouterr().out
    assert three["run"]["executor"] == "rtc" and three["run"]["delay"] == 3
