"""The metrics file survives what a kill leaves and refuses what is really broken."""

from __future__ import annotations

import json
import os

import pytest

from psi0_jax.runs.metrics import MetricsFileError, MetricsWriter, read_metrics


def _write_lines(path, text):
    with open(path, "w") as f:
        f.write(text)


def test_a_last_line_cut_off_mid_write_is_dropped(tmp_path):
    path = tmp_path / "metrics.jsonl"
    _write_lines(path, '{"step": 1, "loss": 2.0}\n{"step": 2, "loss": 1.5}\n{"step": 3, "lo')
    assert read_metrics(str(path)) == [{"step": 1, "loss": 2.0}, {"step": 2, "loss": 1.5}]


def test_a_broken_line_before_the_end_is_refused_with_its_number(tmp_path):
    path = tmp_path / "metrics.jsonl"
    _write_lines(path, '{"step": 1}\n{"step": 2, "lo\n{"step": 3}\n')
    with pytest.raises(MetricsFileError, match=r"metrics.jsonl: line 2 is not a JSON record"):
        read_metrics(str(path))
    # A complete last line that does not parse is corruption too, not a cut-off write.
    _write_lines(path, '{"step": 1}\n{"step": 2,\n')
    with pytest.raises(MetricsFileError, match="line 2"):
        read_metrics(str(path))


def test_a_record_without_its_step_is_refused(tmp_path):
    path = tmp_path / "metrics.jsonl"
    _write_lines(path, '{"step": 1}\n[1, 2]\n')
    with pytest.raises(MetricsFileError, match='line 2 is not a metrics record.*"step"'):
        read_metrics(str(path))


def test_resume_keeps_the_records_up_to_the_step_and_appends_after_them(tmp_path):
    writer = MetricsWriter(str(tmp_path), tensorboard=False)
    for step in range(1, 6):
        writer.write(step, {"loss": 1.0 / step})
    writer.close()
    with open(tmp_path / "metrics.jsonl", "a") as f:
        f.write('{"step": 6, "lo')  # the write a kill cut off

    resumed = MetricsWriter(str(tmp_path), resume_step=3, tensorboard=False)
    resumed.write(4, {"loss": 0.125})
    resumed.close()
    records = read_metrics(str(tmp_path / "metrics.jsonl"))
    assert [r["step"] for r in records] == [1, 2, 3, 4]
    assert records[-1]["loss"] == 0.125 and records[1]["loss"] == 0.5
    assert sorted(os.listdir(tmp_path)) == ["metrics.jsonl"]  # the rewrite left no temporary
    json.dumps(records)
