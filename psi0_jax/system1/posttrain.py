"""`make posttrain`: joint-space post-training of System-1 (g1_36 actions, chunk 16).

Starts from the task-space pretraining run named by `init_from` (its trunk is kept, the
layout-specific projections re-initialised); `--init-from ''` trains from scratch instead.
"""

from __future__ import annotations

from psi0_jax.runs.cli import run_main
from psi0_jax.system1.trainer import train_from_cli


def main(argv: list[str] | None = None) -> None:
    train_from_cli("posttrain_g1", "python -m psi0_jax.system1.posttrain", argv)


if __name__ == "__main__":
    run_main(main)
