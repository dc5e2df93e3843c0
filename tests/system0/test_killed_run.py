"""A training process killed (SIGKILL) in the middle of a checkpoint save loses nothing it had
written: the last complete checkpoint and every metrics record up to it stand, and `--resume`
finishes the run as if it had not stopped.

A real process and a real kill, on the toy point mass (its program compiles in seconds): the
test waits for orbax's temporary folder of the second save to appear, then kills the trainer
while that save is under way (a save takes ~0.5 s on a 2-core CPU).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from psi0_jax.runs.checkpoints import Checkpointer
from psi0_jax.runs.metrics import read_metrics
from psi0_jax.system0.checkpoint import restore_policy

NUM_UPDATES = 30
CHECKPOINT_EVERY = 10


def _trainer(run_dir: str, *extra: str) -> list[str]:
    return [sys.executable, "-m", "psi0_jax.system0.train", "--config", "point_mass",
            "--run-dir", run_dir, "--ppo.num-updates", str(NUM_UPDATES),
            "--checkpoint-every", str(CHECKPOINT_EVERY), "--evaluation.no-at-end",
            "--no-tensorboard", *extra]


def _kill_during_save(run_dir: str, step: int, timeout_s: float = 240.0) -> None:
    """Start the trainer and SIGKILL it once the save of `step` has begun but not finished."""
    ckpt_dir = os.path.join(run_dir, "checkpoints")
    proc = subprocess.Popen(_trainer(run_dir), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            names = os.listdir(ckpt_dir) if os.path.isdir(ckpt_dir) else []
            if any(n.startswith(f"{step}.") and "tmp" in n for n in names):
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait()
                return
            if proc.poll() is not None:
                pytest.fail(f"the trainer exited (rc {proc.returncode}) before the save of "
                            f"update {step} could be caught under way")
            time.sleep(0.002)
        pytest.fail(f"no save of update {step} began within {timeout_s} s")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_a_kill_mid_save_keeps_the_last_checkpoint_and_resume_finishes(tmp_path):
    run_dir = str(tmp_path / "run")
    _kill_during_save(run_dir, step=2 * CHECKPOINT_EVERY)

    # What the kill left: the first checkpoint complete, the second's folder half-written.
    ckpt_dir = os.path.join(run_dir, "checkpoints")
    assert any("tmp" in n for n in os.listdir(ckpt_dir))
    ckpt = Checkpointer(ckpt_dir, read_only=True)
    assert ckpt.all_steps() == [CHECKPOINT_EVERY]
    ckpt.close()
    _, params, assets = restore_policy(run_dir)  # the complete one reads back whole
    assert assets["env_name"] == "point_mass"
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(params))
    before = read_metrics(os.path.join(run_dir, "metrics.jsonl"))
    assert [r["step"] for r in before][:1] == [CHECKPOINT_EVERY]

    done = subprocess.run(_trainer(run_dir, "--resume"), capture_output=True, text=True,
                          timeout=240)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]

    # The curve continues from the checkpoint: every logged update once, none repeated.
    steps = [r["step"] for r in read_metrics(os.path.join(run_dir, "metrics.jsonl"))]
    assert steps == list(range(CHECKPOINT_EVERY, NUM_UPDATES + 1, CHECKPOINT_EVERY))
    ckpt = Checkpointer(ckpt_dir, read_only=True)
    assert ckpt.latest_step() == NUM_UPDATES
    ckpt.close()
    assert not any("tmp" in n for n in os.listdir(ckpt_dir))  # the cut-off save is gone
