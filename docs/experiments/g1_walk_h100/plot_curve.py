"""The training curve of the g1_walk run from this folder's records (`python plot_curve.py`).

Updates 10-170 and 430-600 come from metrics.jsonl (return, episode length, wall clock of the
process that trained them); 180-420 only from the second call's console log (return).
"""

import json
import os
import re

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

here = os.path.dirname(os.path.abspath(__file__))
rows = [json.loads(line) for line in open(os.path.join(here, "metrics_updates_10-170_430-600.jsonl"))]
logged = [(int(m.group(1)), float(m.group(2))) for m in
          re.finditer(r"update (\d+)/420 .* return (-?[\d.]+)",
                      open(os.path.join(here, "train_170-420.log")).read())]
fig, (ax_return, ax_length) = plt.subplots(1, 2, figsize=(10, 3.6))
for segment in ([r for r in rows if r["step"] <= 170], [r for r in rows if r["step"] > 170]):
    ax_return.plot([r["step"] for r in segment], [r["episode/return"] for r in segment], "C0")
    ax_length.plot([r["step"] for r in segment], [r["episode/length"] for r in segment], "C0")
ax_return.plot([u for u, _ in logged], [r for _, r in logged], "C0--", label="updates 180-420 (console log)")
ax_return.set(xlabel="PPO update (163,840 env steps each)", ylabel="training episode return")
ax_length.set(xlabel="PPO update", ylabel="training episode length (steps of 20 ms)")
ax_return.legend()
fig.tight_layout()
fig.savefig(os.path.join(here, "training_curve.png"), dpi=110)
