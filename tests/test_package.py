"""Importing the package sizes XLA's CPU thread pool against the 2-core LAPACK hang."""

from __future__ import annotations

import os
import subprocess
import sys

import psi0_jax


def _pool_threads_after_import(env: dict[str, str]) -> str:
    code = "import os, psi0_jax; print(os.environ['PJRT_NPROC'])"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True, timeout=120)
    return out.stdout.strip()


def test_import_sets_at_least_the_minimum_pool_unless_the_environment_does():
    env = {k: v for k, v in os.environ.items() if k != "PJRT_NPROC"}
    expected = max(psi0_jax.MIN_CPU_POOL_THREADS, os.cpu_count() or 1)
    assert _pool_threads_after_import(env) == str(expected)
    assert _pool_threads_after_import({**env, "PJRT_NPROC": "3"}) == "3"
