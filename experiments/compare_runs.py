"""System-0 runs side by side: their logged metrics against env steps, from `metrics.jsonl`.

    python experiments/compare_runs.py runs/rl/a runs/rl/b --labels constant adaptive \
        --out docs/experiments/g1_lr_schedules_cpu --at 100000 300000

Writes `<out>/compare.png` (one panel per metric: return, episode length, KL, clip fraction,
step size, entropy) and `<out>/compare.json` (each run's records at the requested env steps),
copies each run's `metrics.jsonl` into `<out>/<label>.jsonl`, and prints a markdown table of the
records nearest to each `--at` value. Runs of any length compare: each is drawn as far as it got.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil

import numpy as np

from psi0_jax.runs.cli import run_main
from psi0_jax.runs.metrics import read_metrics

PANELS = (("episode/return", "mean episode return"), ("episode/length", "mean episode length"),
          ("policy/approx_kl", "KL per minibatch"), ("policy/clip_fraction", "clipped fraction"),
          ("optim/learning_rate", "step size"), ("policy/entropy", "policy entropy"))
TABLE_KEYS = ("env_steps", "episode/length", "episode/return", "policy/approx_kl",
              "policy/clip_fraction", "optim/learning_rate", "policy/entropy")


def curve(records: list[dict], key: str) -> tuple[np.ndarray, np.ndarray]:
    """(env steps, values) of the records that hold `key` (episode metrics skip updates in
    which no episode finished)."""
    kept = [r for r in records if key in r and math.isfinite(r[key])]
    return (np.array([r["env_steps"] for r in kept], float),
            np.array([r[key] for r in kept], float))


def nearest(records: list[dict], env_steps: float) -> dict:
    return min(records, key=lambda r: abs(r["env_steps"] - env_steps))


def plot(runs: dict[str, list[dict]], out_path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5))
    for ax, (key, title) in zip(axes.flat, PANELS, strict=True):
        for label, records in runs.items():
            xs, ys = curve(records, key)
            ax.plot(xs, ys, label=label)
        if key == "optim/learning_rate":
            ax.set_yscale("log")
        ax.set_title(title)
        ax.set_xlabel("env steps")
        ax.grid(True, alpha=0.3)
    axes.flat[0].legend()
    fig.tight_layout()
    fig.savefig(out_path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dirs", nargs="+", help="System-0 run directories (metrics.jsonl)")
    parser.add_argument("--labels", nargs="+", help="one per run (default: folder names)")
    parser.add_argument("--out", required=True, help="folder for compare.png/.json and copies")
    parser.add_argument("--at", nargs="*", type=float, default=[],
                        help="env steps at which to tabulate each run")
    args = parser.parse_args(argv)
    labels = args.labels or [os.path.basename(os.path.normpath(d)) for d in args.run_dirs]
    if len(labels) != len(args.run_dirs):
        parser.error(f"{len(args.run_dirs)} runs but {len(labels)} labels")
    os.makedirs(args.out, exist_ok=True)
    runs = {}
    for label, run_dir in zip(labels, args.run_dirs, strict=True):
        path = os.path.join(run_dir, "metrics.jsonl")
        records = read_metrics(path)
        if not records:
            raise SystemExit(f"error: {path} holds no records")
        runs[label] = records
        shutil.copyfile(path, os.path.join(args.out, f"{label}.jsonl"))
    plot(runs, os.path.join(args.out, "compare.png"))
    table = {label: [{k: nearest(records, at).get(k) for k in TABLE_KEYS} for at in args.at]
             for label, records in runs.items()}
    with open(os.path.join(args.out, "compare.json"), "w") as f:
        json.dump({"runs": dict(zip(labels, args.run_dirs, strict=True)), "at": table}, f,
                  indent=2)
    if args.at:
        print("| run | " + " | ".join(TABLE_KEYS) + " |")
        print("| --- " * (len(TABLE_KEYS) + 1) + "|")
        for label, rows in table.items():
            for row in rows:
                cells = ["n/a" if row[k] is None else f"{row[k]:.4g}" for k in TABLE_KEYS]
                print(f"| {label} | " + " | ".join(cells) + " |")
    return table


if __name__ == "__main__":
    run_main(main)
