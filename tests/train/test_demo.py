"""`make demo`'s code path on the tiny debug config: train, reload from disk, evaluate."""

import json
import os

import numpy as np

from psi0_jax import demo


def test_demo_runs_end_to_end_on_the_debug_config(tmp_path, capsys):
    run_dir = tmp_path / "demo"
    demo.main(["--config", "debug", "--run-dir", str(run_dir), "--no-tensorboard"])
    out = capsys.readouterr().out
    for what in ("checkpoint:", "metrics:", "loss plot:", "held-out chunks"):
        assert what in out
    report = json.load(open(run_dir / "eval.json"))
    assert report["step"] == 20
    assert all(np.isfinite(v) for v in report.values())
    assert os.path.exists(run_dir / "loss.png")
    assert report["hold_still_wrist_error_cm"] > 0
