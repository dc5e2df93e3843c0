"""Metric sinks: a JSONL file (the record), TensorBoard (for browsing) and a loss plot."""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np


class MetricsWriter:
    """Appends `{"step": n, ...}` records; on resume, records past the resumed step are dropped
    so the file continues the same curve instead of repeating a stretch of it.

    `active=False` (the non-primary processes of a multi-process run) writes nothing: every
    process sees the same metrics, and one copy is the record.
    """

    def __init__(self, run_dir: str, resume_step: int | None = None, tensorboard: bool = True,
                 active: bool = True):
        self.path = os.path.join(run_dir, "metrics.jsonl")
        self._file = None
        self._tb = None
        if not active:
            return
        if resume_step is not None and os.path.exists(self.path):
            kept = [r for r in read_metrics(self.path) if r["step"] <= resume_step]
            # Written beside and renamed over: a kill during the rewrite leaves the old file.
            tmp = self.path + ".tmp"
            with open(tmp, "w") as f:
                f.writelines(json.dumps(r) + "\n" for r in kept)
            os.replace(tmp, self.path)
        self._file = open(self.path, "a")
        if tensorboard:
            from tensorboardX import SummaryWriter

            self._tb = SummaryWriter(os.path.join(run_dir, "tensorboard"))

    def write(self, step: int, metrics: dict[str, Any]) -> None:
        if self._file is None:
            return
        record = {"step": int(step), **{k: float(v) for k, v in metrics.items()}}
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()
        if self._tb is not None:
            for name, value in record.items():
                if name != "step":
                    self._tb.add_scalar(name, value, step)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
        if self._tb is not None:
            self._tb.close()


class MetricsFileError(ValueError):
    """A metrics file that cannot be read back as one JSON record per line."""


def read_metrics(path: str) -> list[dict[str, float]]:
    """The records of a JSONL metrics file. A last line without its newline is a write that a
    kill cut off, and is dropped; a broken line anywhere else is refused with its number."""
    with open(path) as f:
        lines = f.readlines()
    records = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as err:
            if number == len(lines) and not line.endswith("\n"):
                break  # cut off mid-write: every complete record before it stands
            raise MetricsFileError(f"{path}: line {number} is not a JSON record ({err.msg}); "
                                   "expected one JSON object per line") from None
        if not isinstance(record, dict) or "step" not in record:
            raise MetricsFileError(f"{path}: line {number} is not a metrics record; expected "
                                   'a JSON object with a "step" field')
        records.append(record)
    return records


def plot_loss(metrics_path: str, out_path: str, key: str = "loss") -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = [r for r in read_metrics(metrics_path) if key in r]
    steps = np.array([r["step"] for r in records])
    values = np.array([r[key] for r in records])
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(steps, values)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel(key)
    ax.set_title(os.path.basename(os.path.dirname(os.path.abspath(metrics_path))))
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_path, dpi=120)
    plt.close(fig)
    return out_path
