"""The pipeline benchmark at tiny scale on CPU (debug task, tiny System-1, 2 episodes x 6 steps):
both programs run, and the JSON carries finite, positive rates, their ratio and the device.

Two MJX rollout programs compile here (~30-60 s each on a 2-core CPU), once for the module.
"""

from __future__ import annotations

import json
import math

import pytest

from psi0_jax.bench import pipeline as pipeline_bench

EPISODES, STEPS, CHUNK = 2, 6, 4  # replan every 2: 3 samples per episode

ROW_KEYS = {"bench", "task", "num_episodes", "num_steps", "control_steps_per_call", "substeps",
            "first_call_s", "compile_s", "call_s", "control_steps_per_s", "physics_steps_per_s",
            "compiled_variants", "device_peak_bytes", "repeats"}
PIPELINE_KEYS = {"preset", "paired_streams", "executor", "replan_every", "chunk_len", "euler_steps",
                 "replans_per_episode", "system1_chunks_per_s", "num_params", "param_dtype"}
POSITIVE = ("first_call_s", "call_s", "control_steps_per_s", "physics_steps_per_s")


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    out = tmp_path_factory.mktemp("pipeline_bench")
    rows = pipeline_bench.main(["--task", "debug", "--preset", "tiny", "--episodes",
                                str(EPISODES), "--steps", str(STEPS), "--chunk-len", str(CHUNK),
                                "--warmup", "1", "--repeats", "2", "--out", str(out),
                                "--name", "pl", "--paired-streams"])
    (path,) = out.glob("pl_*.json")
    return rows, json.loads(path.read_text())


@pytest.mark.slow  # two compiled MJX programs (make test-all)
def test_both_programs_write_finite_positive_rows(written):
    rows, record = written
    assert [r["bench"] for r in record["rows"]] == ["system0_alone", "pipeline"]
    assert record["device"].startswith("cpu") and record["rows"] == json.loads(json.dumps(rows))
    for row in record["rows"]:
        assert ROW_KEYS <= set(row), ROW_KEYS - set(row)
        assert row["task"] == "debug" and row["num_episodes"] == EPISODES
        assert row["num_steps"] == STEPS and row["control_steps_per_call"] == EPISODES * STEPS
        for key in POSITIVE:
            assert math.isfinite(row[key]) and row[key] > 0, (row["bench"], key)
        assert row["control_steps_per_s"] == pytest.approx(EPISODES * STEPS / row["call_s"])
        assert row["physics_steps_per_s"] == pytest.approx(row["control_steps_per_s"] * 5)
        assert 0 <= row["compile_s"] < row["first_call_s"]
        assert row["compiled_variants"] == 1  # no timed call compiled again
        assert row["device_peak_bytes"] is None  # the CPU backend does not report it


@pytest.mark.slow  # two compiled MJX programs (make test-all)
def test_pipeline_row_describes_its_system1(written):
    _, record = written
    row = record["rows"][1]
    assert PIPELINE_KEYS <= set(row), PIPELINE_KEYS - set(row)
    assert row["preset"] == "tiny" and row["executor"] == "SynchronousExecutor"
    assert row["paired_streams"] is True
    assert (row["chunk_len"], row["replan_every"], row["euler_steps"]) == (CHUNK, CHUNK // 2, 10)
    assert row["replans_per_episode"] == 3 and row["num_params"] > 0
    assert row["param_dtype"] == "float32"
    assert math.isfinite(row["system1_chunks_per_s"]) and row["system1_chunks_per_s"] > 0


@pytest.mark.slow  # two compiled MJX programs (make test-all)
def test_summary_gives_the_ratio(written):
    _, record = written
    summary = record["summary"]
    alone, loop = record["rows"]
    assert summary["device"] == record["device"]
    ratio = summary["pipeline_over_system0_alone"]
    assert math.isfinite(ratio) and ratio > 0
    assert ratio == pytest.approx(loop["control_steps_per_s"] / alone["control_steps_per_s"])
    for key in ("system0_alone_control_steps_per_s", "pipeline_control_steps_per_s"):
        assert math.isfinite(summary[key]) and summary[key] > 0


def test_bad_flags_are_refused_before_any_model_is_built(tmp_path):
    with pytest.raises(SystemExit):
        pipeline_bench.main(["--parts", "system1", "--out", str(tmp_path)])
    with pytest.raises(ValueError, match="replan_every=9"):
        pipeline_bench.main(["--chunk-len", "8", "--replan-every", "9", "--out", str(tmp_path)])
