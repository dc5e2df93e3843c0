"""The XLA flags the suite compiles under, in this process and in the subprocesses it starts.

The suite's programs are tiny and run for milliseconds, but XLA's CPU backend spends most of a
compile in LLVM: its optimisation pipeline (tens of seconds for an MJX step) and, even at level
0, its costlier analyses. Without them programs compile several times faster and run somewhat
slower, a good trade for tests. Numerics are unchanged in kind (no fast-math), every comparison
in the suite is between programs built under the same flags, and XLA's own fusion decisions are
left alone, so programs that fuse alike still agree bit for bit (the legacy CPU emitters, which
compile faster still, break that). PSI0_JAX_TEST_XLA_OPT=1 restores XLA's defaults.
"""

from __future__ import annotations

import os

FAST_COMPILE_FLAGS = ("--xla_backend_optimization_level=0", "--xla_llvm_disable_expensive_passes=true")


def suite_xla_flags(*extra: str) -> str:
    """XLA_FLAGS for a test process: `extra` (e.g. a host device count) and the fast-compile
    flags unless PSI0_JAX_TEST_XLA_OPT=1."""
    fast = () if os.environ.get("PSI0_JAX_TEST_XLA_OPT") == "1" else FAST_COMPILE_FLAGS
    return " ".join([*extra, *fast])
