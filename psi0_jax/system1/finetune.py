"""`make finetune`: fine-tuning of System-1 on the target tasks (g1_36 actions, chunk 30).

Starts from the post-training run named by `init_from` (same layout, so every weight carries
over); `--init-from ''` trains from scratch instead.
"""

from __future__ import annotations

from psi0_jax.runs.cli import run_main
from psi0_jax.system1.trainer import train_from_cli


def main(argv: list[str] | None = None) -> None:
    train_from_cli("finetune_g1", "python -m psi0_jax.system1.finetune", argv)


if __name__ == "__main__":
    run_main(main)
