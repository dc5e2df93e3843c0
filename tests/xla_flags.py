"""The XLA flags the suite compiles under, in this process and in the subprocesses it starts.

The suite's programs are tiny and run for milliseconds, but XLA's CPU backend spends most of a
compile in LLVM: its optimisation pipeline (tens of seconds for an MJX step), its costlier
analyses even at level 0, and the code its fusion emitters generate. Without them programs
compile several times faster and run somewhat slower, a good trade for tests. Numerics are
unchanged in kind (no fast-math), and every comparison in the suite is between programs built
under the same flags.

One thing the legacy emitters do differently: two programs that compute the same values along
different fusions may round differently in the last bit. The few tests that pin such
equalities bit for bit (a zero weight is the plain sampler, an all-ones weight the unweighted
loss, a row-blocked image the whole one) compile their programs with `exact_jit`, under XLA's
default emitters, which is what users run. PSI0_JAX_TEST_XLA_OPT=1 restores XLA's defaults
everywhere.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

FAST_COMPILE_FLAGS = ("--xla_backend_optimization_level=0",
                      "--xla_llvm_disable_expensive_passes=true",
                      "--xla_cpu_use_fusion_emitters=false")
# Per-compile override of the flag above: XLA's default CPU emitters.
DEFAULT_EMITTERS = {"xla_cpu_use_fusion_emitters": True}


def suite_xla_flags(*extra: str) -> str:
    """XLA_FLAGS for a test process: `extra` (e.g. a host device count) and the fast-compile
    flags unless PSI0_JAX_TEST_XLA_OPT=1."""
    fast = () if os.environ.get("PSI0_JAX_TEST_XLA_OPT") == "1" else FAST_COMPILE_FLAGS
    return " ".join([*extra, *fast])


def exact_jit(fn: Callable[..., Any]) -> Callable[..., Any]:
    """`jax.jit(fn)` compiled with XLA's default CPU emitters whatever the suite's flags (one
    executable per argument structure, shapes and dtypes), for bit-for-bit comparisons."""
    jitted = jax.jit(fn)
    executables: dict[Any, Any] = {}

    def call(*args):
        leaves, treedef = jax.tree_util.tree_flatten(args)
        signature = (treedef, tuple((np.shape(x), jax.numpy.result_type(x)) for x in leaves))
        if signature not in executables:
            executables[signature] = jitted.lower(*args).compile(
                compiler_options=DEFAULT_EMITTERS)
        return executables[signature](*args)

    return call
