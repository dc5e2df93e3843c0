"""A System-0 policy checkpoint without the training state: what deployment and the pipeline load.

    python -m psi0_jax.system0.export --run-dir runs/rl/g1_locomotion --out policies/g1_locomotion

A training checkpoint's `train_state` item holds every world's physics state and the optimiser
moments (hundreds of MB at 8,192 worlds); the policy needs only the `params` item (actor weights
and observation statistics) and `assets` (config, shapes, joint names). The copy is a complete
orbax checkpoint of that one step with those two items, so `load_policy`, `make eval` and the
closed loop read it like the original; it cannot be resumed from, on purpose. Beside the step go
the run's records (`run_records`: its config, training summary and the evaluations of that
step), so an export
says what it is and how well it does; the assets name the git revision that trained it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import tempfile

import tyro

from psi0_jax.runs.checkpoints import Checkpointer, CheckpointError, checkpoint_dir_of
from psi0_jax.runs.cli import run_main
from psi0_jax.system0.checkpoint import restore_policy

POLICY_ITEMS = ("params", "assets")
RUN_RECORDS = ("config.json", "summary.json")
# Every evaluation of the run goes with it: eval.json, eval_nominal.json and those in a task's
# physics (eval_physics_<task>.json, `evaluate --task-physics`).
EVAL_RECORDS = re.compile(r"eval(_nominal)?(_physics_\w+)?\.json")


def evaluated_update(path: str) -> int | None:
    """The checkpoint update an evaluation record describes (its `checkpoint_update`), None
    for a record that does not say or cannot be read."""
    try:
        with open(path) as f:
            update = json.load(f).get("checkpoint_update")
    except (OSError, ValueError, AttributeError):
        return None
    return update if isinstance(update, int) else None


def run_records(run_dir: str, step: int | None = None) -> list[str]:
    """The names of `run_dir`'s records an export of update `step` carries: `RUN_RECORDS` and
    the evaluations of that update. An evaluation of another update (one written before the
    run resumed and trained on) stays behind: its figures describe another policy."""
    names = []
    for name in sorted(os.listdir(run_dir)):
        path = os.path.join(run_dir, name)
        if not os.path.isfile(path):
            continue
        if name in RUN_RECORDS:
            names.append(name)
        elif EVAL_RECORDS.fullmatch(name) and (step is None or evaluated_update(path) == step):
            names.append(name)
    return names


def export_policy(run_dir: str, out_dir: str, step: int | None = None) -> str:
    """Copy step `step` (newest by default) of `run_dir`'s checkpoints into `out_dir` with only
    the policy items. Returns the exported step's folder. Refuses a non-empty `out_dir`."""
    source = checkpoint_dir_of(run_dir)
    ckpt = Checkpointer(source, read_only=True)
    try:
        step = ckpt.latest_step() if step is None else step
        if step is None or step not in ckpt.all_steps():
            raise CheckpointError(f"{source}: no complete checkpoint"
                                  + ("" if step is None else f" at step {step}"))
    finally:
        ckpt.close()
    if os.path.isdir(out_dir) and os.listdir(out_dir):
        raise FileExistsError(f"{out_dir} is not empty; choose another --out or empty it")
    step_dir = os.path.join(source, str(step))
    missing = [item for item in POLICY_ITEMS if not os.path.isdir(os.path.join(step_dir, item))]
    if missing:
        raise CheckpointError(f"{step_dir}: missing item(s) {missing}")
    os.makedirs(out_dir, exist_ok=True)
    # Built beside the target and renamed into place, so a kill leaves no half-copied step.
    staging = tempfile.mkdtemp(prefix=f".{step}.", dir=out_dir)
    for name in os.listdir(step_dir):
        if name == "train_state":
            continue
        src = os.path.join(step_dir, name)
        (shutil.copytree if os.path.isdir(src) else shutil.copy2)(src, os.path.join(staging, name))
    final = os.path.join(out_dir, str(step))
    os.rename(staging, final)
    for name in run_records(run_dir, step):
        shutil.copy2(os.path.join(run_dir, name), os.path.join(out_dir, name))
    restore_policy(out_dir, step)  # proof that it loads on its own
    return final


@dataclasses.dataclass(frozen=True)
class ExportArgs:
    """Export a System-0 run's policy (params + assets, no training state)."""

    run_dir: str  # run directory (or its checkpoints/ folder) to export from
    out: str  # folder to write the exported checkpoint into (must be empty or absent)
    step: int | None = None  # update to export; None = the newest


def main(argv: list[str] | None = None) -> None:
    args = tyro.cli(ExportArgs, args=argv, prog="python -m psi0_jax.system0.export")
    try:
        path = export_policy(args.run_dir, args.out, args.step)
    except (CheckpointError, FileExistsError) as error:
        raise SystemExit(f"error: {error}") from None
    print(f"[psi0_jax.system0] exported policy -> {path}")


if __name__ == "__main__":
    run_main(main)
