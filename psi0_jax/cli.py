"""Command-line config selection shared by every entry point:

    python -m psi0_jax.train.pretrain --config debug --num-steps 50 --optim.learning-rate 3e-4

`--config NAME` picks a registry entry ("did you mean" on a typo); every other flag overrides a
field of it (tyro turns the dataclass tree into flags).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import TypeVar

import tyro

from psi0_jax.configs.base import Registry

C = TypeVar("C")


def config_from_cli(
    registry: Registry[C], default: str, argv: Sequence[str] | None = None, prog: str | None = None
) -> C:
    argv = list(sys.argv[1:] if argv is None else argv)
    chooser = argparse.ArgumentParser(add_help=False)
    chooser.add_argument("--config", default=default)
    chosen, rest = chooser.parse_known_args(argv)
    try:
        base = registry.get(chosen.config)
    except KeyError as error:
        raise SystemExit(f"error: {error.args[0]}") from None
    description = f"Config {chosen.config!r} (choose with --config; known: {', '.join(registry.names())})"
    return tyro.cli(type(base), default=base, args=rest, prog=prog, description=description)
