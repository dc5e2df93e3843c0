"""`make pretrain`: task-space pretraining of System-1 (egodex48 actions)."""

from __future__ import annotations

from psi0_jax.runs.cli import run_main
from psi0_jax.system1.trainer import train_from_cli


def main(argv: list[str] | None = None) -> None:
    train_from_cli("debug", "python -m psi0_jax.system1.pretrain", argv)


if __name__ == "__main__":
    run_main(main)
