"""Training return and episode length of the g1_walk run against wall clock, from this folder's
metrics (`python plot_curve.py`). The wall clock is the training processes' own (both compiles
included): updates 10-270 from the first, 280-440 from the second, which resumed from the
update-270 learner checkpoint into fresh episodes (hence the dip: the first episodes it logs are
the short ones that ended first)."""

import json
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

here = os.path.dirname(os.path.abspath(__file__))
rows = [json.loads(line) for line in open(os.path.join(here, "metrics_updates_10-440.jsonl"))]
minutes = [r["time/wall_seconds"] / 60 for r in rows]
fig, (ax_return, ax_length) = plt.subplots(1, 2, figsize=(10, 3.6))
ax_return.plot(minutes, [r["episode/return"] for r in rows], "C0.-")
ax_return.set(xlabel="wall clock (min), one H200", ylabel="training episode return")
ax_length.plot(minutes, [r["episode/length"] for r in rows], "C0.-")
ax_length.set(xlabel="wall clock (min), one H200", ylabel="training episode length (steps of 20 ms)")
for ax in (ax_return, ax_length):
    resume = next(r for r in rows if r["step"] == 270)
    ax.axvline(resume["time/wall_seconds"] / 60, color="0.7", lw=0.8)  # the resume
fig.tight_layout()
fig.savefig(os.path.join(here, "training_curve.png"), dpi=110)
