"""`make pretrain`: task-space pretraining of System-1 (egodex48 actions)."""

from __future__ import annotations

from psi0_jax.cli import config_from_cli
from psi0_jax.configs.registry import TRAIN_CONFIGS
from psi0_jax.train.trainer import train


def main(argv: list[str] | None = None) -> None:
    config = config_from_cli(TRAIN_CONFIGS, "debug", argv, prog="python -m psi0_jax.train.pretrain")
    result = train(config)
    print(f"[psi0_jax] done: step {result.final_step}, loss {result.final_loss:.4f}")
    print(f"  checkpoints: {result.checkpoint_dir}")
    print(f"  metrics:     {result.metrics_path}")
    print(f"  loss plot:   {result.plot_path}")


if __name__ == "__main__":
    main()
