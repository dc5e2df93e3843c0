"""The System-1 benchmark on the tiny preset: its rows carry the fields scripts read."""

import json

import pytest

from psi0_jax.bench import system1


def test_sample_rows_carry_latency(tmp_path):
    rows = system1.main(["--parts", "sample,sample_paired,sample_prefix", "--repeats", "2",
                         "--out", str(tmp_path), "--name", "s1"])
    assert [r["bench"] for r in rows] == ["sample_b1", "sample_b1_prefix", "sample_b1_paired"]
    assert all(r["latency_s"] > 0 and r["euler_steps"] == 10 for r in rows)
    written = json.loads(next(tmp_path.glob("s1_*.json")).read_text())
    assert written["rows"][0]["latency_s"] == rows[0]["latency_s"]


@pytest.mark.slow
def test_train_row_reports_throughput(tmp_path):
    rows = system1.main(["--parts", "train", "--repeats", "2", "--batch-size", "4",
                         "--scan-layers", "--out", str(tmp_path)])
    (row,) = rows
    assert row["bench"] == "train_step" and row["batch_size"] == 4
    assert row["preset"].endswith("-scan")  # scanned blocks are named apart
    assert row["samples_per_s"] > 0 and row["tflops"] > 0
    assert "mfu" in row  # None on a CPU, whose peak is unknown


@pytest.mark.slow  # another train-step compile
def test_training_rtc_row_counts_the_per_token_flops(tmp_path):
    (row,) = system1.main(["--parts", "train_rtc", "--repeats", "2", "--batch-size", "4",
                           "--out", str(tmp_path)])
    assert row["bench"] == "train_step_rtc" and row["samples_per_s"] > 0 and row["tflops"] > 0


def test_unknown_part_is_refused(tmp_path):
    with pytest.raises(SystemExit):
        system1.main(["--parts", "training", "--out", str(tmp_path)])


def test_profiled_samplers_attribute_kernel_time_to_model_ops(tmp_path):
    rows = system1.main(["--parts", "sample,sample_baseline", "--repeats", "2", "--profile",
                         "--out", str(tmp_path), "--name", "p"])
    assert [r["bench"] for r in rows] == ["sample_b1", "sample_b1_per_step_time"]
    for row in rows:
        profile = row["profile"]
        assert profile["device_s_per_call"] > 0 and profile["kernels_per_call"] > 0
        assert abs(sum(profile["by_kind_share"].values()) - 1.0) < 1e-6
        # The metadata ties the heaviest kernels back to the MM-DiT's modules.
        assert any("MMDiT" in op["source"] for op in profile["top_ops"])
    assert list(tmp_path.glob("trace_p/sample_b1/**/*.xplane.pb"))



def test_rope_3d_sampling_row_is_named_apart(tmp_path):
    (row,) = system1.main(["--parts", "sample", "--rope-3d", "--repeats", "2",
                           "--out", str(tmp_path)])
    assert row["bench"] == "sample_b1" and row["preset"].endswith("-rope3d")
    assert row["latency_s"] > 0
