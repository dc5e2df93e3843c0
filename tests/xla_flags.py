"""The XLA flags the suite compiles under, in this process and in the subprocesses it starts.

The suite's programs are tiny and run for milliseconds, but XLA's CPU backend spends most of a
compile in code generation: LLVM's optimisation passes (tens of seconds for an MJX step), and the
fusion emitters, which lower each fusion through several MLIR stages before LLVM sees it. Without
either, programs compile several times faster and run somewhat slower, a good trade for tests.
Numerics are unchanged in kind (no fast-math), and every comparison in the suite is between
programs built under the same flags. PSI0_JAX_TEST_XLA_OPT=1 restores XLA's defaults.
"""

from __future__ import annotations

import os

FAST_COMPILE_FLAGS = ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false")


def suite_xla_flags(*extra: str) -> str:
    """XLA_FLAGS for a test process: `extra` (e.g. a host device count) and the fast-compile
    flags unless PSI0_JAX_TEST_XLA_OPT=1."""
    fast = () if os.environ.get("PSI0_JAX_TEST_XLA_OPT") == "1" else FAST_COMPILE_FLAGS
    return " ".join([*extra, *fast])
