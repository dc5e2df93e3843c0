"""Run directories shared by every training entry point (System-1 and System-0)."""

from __future__ import annotations

import os
import shutil

from psi0_jax.runs import distributed
from psi0_jax.runs.checkpoints import CheckpointError


class RunDirExistsError(FileExistsError):
    """The run directory holds a previous run and neither --overwrite nor --resume was given."""


class NonFiniteError(FloatingPointError):
    """A loss or gradient turned non-finite; the run stopped, its last good checkpoint kept."""


def prepare_run_dir(run_dir: str, overwrite: bool, resume: bool) -> str:
    """Create `run_dir`; an occupied one is replaced only with `overwrite`, reused with `resume`.

    With several processes every one checks (so a refusal stops them all, not just one), and
    only after all have looked does the primary wipe and create the folder; the others then
    create their own only where the disk is not shared.
    """
    occupied = os.path.isdir(run_dir) and any(os.scandir(run_dir))
    if occupied and not (resume or overwrite):
        raise RunDirExistsError(
            f"run directory {run_dir} already exists; pass --overwrite to replace it or "
            "--resume to continue it"
        )
    if resume and not os.path.isdir(os.path.join(run_dir, "checkpoints")):
        raise CheckpointError(f"--resume: no checkpoints folder in {run_dir}")
    distributed.barrier("prepare_run_dir:checked")
    if distributed.is_primary():
        if occupied and overwrite:
            shutil.rmtree(run_dir)
        os.makedirs(run_dir, exist_ok=True)
    distributed.barrier("prepare_run_dir:created")
    os.makedirs(run_dir, exist_ok=True)
    return run_dir
