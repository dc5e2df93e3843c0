"""The System-1 benchmark on the tiny preset: its rows carry the fields scripts read."""

import json

import pytest

from psi0_jax.bench import system1


def test_sample_only_writes_one_row_with_latency(tmp_path):
    rows = system1.main(["--parts", "sample", "--repeats", "2", "--out", str(tmp_path),
                         "--name", "s1"])
    assert [r["bench"] for r in rows] == ["sample_b1"]
    assert rows[0]["latency_s"] > 0 and rows[0]["euler_steps"] == 10
    written = json.loads(next(tmp_path.glob("s1_*.json")).read_text())
    assert written["rows"][0]["latency_s"] == rows[0]["latency_s"]


def test_train_row_reports_throughput(tmp_path):
    rows = system1.main(["--parts", "train", "--repeats", "2", "--batch-size", "4",
                         "--out", str(tmp_path)])
    (row,) = rows
    assert row["bench"] == "train_step" and row["batch_size"] == 4
    assert row["samples_per_s"] > 0 and row["tflops"] > 0
    assert "mfu" in row  # None on a CPU, whose peak is unknown


def test_unknown_part_is_refused(tmp_path):
    with pytest.raises(SystemExit):
        system1.main(["--parts", "training", "--out", str(tmp_path)])
