"""Command-line config selection shared by every entry point:

    python -m psi0_jax.system1.pretrain --config debug --num-steps 50 --optim.learning-rate 3e-4

`--config NAME` picks a registry entry ("did you mean" on a typo); every other flag overrides a
field of it (tyro turns the dataclass tree into flags).

`run_main(main)` is how every entry point starts: `configure_process()` (before the first JAX
computation), then `main()`, with the errors a user can fix (a config value out of range, a
broken data file, a mismatched checkpoint, a run directory that exists) ending in one
`error: ...` line on stderr and exit status 1 instead of a traceback (`PSI0_JAX_TRACEBACK=1` shows it).

`use_compilation_cache()` gives the training, recording and evaluation commands a persistent
XLA compilation cache, so that running a command again skips most of its compiles (module
comments below say where it lives and how to turn it off). Benchmarks never call it: the
compile times they report are real ones.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Callable, Sequence
from typing import TypeVar

import jax
import tyro

from psi0_jax.configs.base import Registry

C = TypeVar("C")

# Where the commands keep compiled XLA programs between runs. About half of a CPU run's time
# is compilation (figures in docs/benchmarks.md), and the
# programs are the same from one run to the next. A path in PSI0_JAX_COMPILATION_CACHE moves the cache,
# "off" disables it; JAX's own JAX_COMPILATION_CACHE_DIR (or a cache a caller already set, as
# the test suite does) takes precedence. Entries are keyed on the program and the XLA version
# and flags, so a hit is the executable XLA would have built again.
CACHE_ENV = "PSI0_JAX_COMPILATION_CACHE"
CACHE_MAX_BYTES = 4 * 2**30  # least recently used entries go beyond this


def default_cache_dir() -> str:
    root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(root, "psi0_jax", "jax_compilation")


def use_compilation_cache() -> str | None:
    """Point JAX at the persistent compilation cache unless one is set or it is disabled;
    returns the directory in use (None: no persistent cache)."""
    current = jax.config.jax_compilation_cache_dir
    if current:
        return current
    setting = os.environ.get(CACHE_ENV, "").strip()
    if setting.lower() in ("off", "0", "false", "no"):
        return None
    path = os.path.abspath(os.path.expanduser(setting or default_cache_dir()))
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_compilation_cache_max_size", CACHE_MAX_BYTES)
    return path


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


# XLA's CPU thread pool is sized from PJRT_NPROC when jax creates its CPU client (by default one
# thread per core). MJX factors mass matrices and Newton Hessians with jaxlib's batched LAPACK
# Cholesky, which hands batch tasks to that same pool and blocks its thread until they finish;
# with 2 threads both can end up blocked so, and a G1 rollout of 32 or more worlds hangs for
# good (docs/experiments/ppo_vs_brax.md, "A hang on 2-core CPUs"). At least 8 threads leave others free to
# run the tasks; machines with more cores keep one per core. An explicit PJRT_NPROC wins.
MIN_CPU_POOL_THREADS = 8
TRACEBACK_ENV = "PSI0_JAX_TRACEBACK"
# What a user can mend from the message alone: configs (ConfigError is a ValueError), data
# files (EpisodeFormatError and its kin), checkpoints (CheckpointError), run directories and
# paths (FileExistsError, FileNotFoundError), registry names (KeyError), a diverged run.
USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, KeyError, FileExistsError,
                                                 FileNotFoundError, FloatingPointError)


def configure_process() -> None:
    """Process-wide settings every entry point (and the test suite) makes before JAX's first
    computation: the CPU thread pool (above) and absl's log level, so that orbax's warnings
    about options it ignores on a read-only restore stay out of a user's terminal."""
    os.environ.setdefault("PJRT_NPROC", str(max(MIN_CPU_POOL_THREADS, os.cpu_count() or 1)))
    logging.getLogger("absl").setLevel(logging.ERROR)


def error_message(error: BaseException) -> str:
    """The one line a user sees for `error` (a KeyError's message without its quotes)."""
    if isinstance(error, KeyError) and error.args:
        return str(error.args[0])
    return str(error) or type(error).__name__


def run_main(main: Callable[[], object]) -> None:
    """Run an entry point's `main` as a command: configured process, one-line user errors."""
    configure_process()
    try:
        main()
    except USER_ERRORS as error:
        if os.environ.get(TRACEBACK_ENV):
            raise
        raise SystemExit(f"error: {error_message(error)}") from None
