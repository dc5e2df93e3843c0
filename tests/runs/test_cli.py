"""The commands' persistent compilation cache: where it goes, what turns it off, what wins."""

from __future__ import annotations

import os
import subprocess
import sys

import jax

from psi0_jax.runs import cli

# A child process compiles one small program with the command's cache setup and reports the
# cache directory it used (min compile time 0, so even this small program is written).
_CHILD = """
import jax, jax.numpy as jnp
from psi0_jax.runs.cli import use_compilation_cache
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
path = use_compilation_cache()
jax.jit(lambda x: jnp.sin(x) @ x.T)(jnp.ones((8, 8))).block_until_ready()
print(path)
"""


def _run_child(env: dict[str, str]) -> str:
    out = subprocess.run([sys.executable, "-c", _CHILD], env=env, capture_output=True,
                         text=True, check=True, timeout=120)
    return out.stdout.strip().splitlines()[-1]


def _clean_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if k not in (cli.CACHE_ENV, "JAX_COMPILATION_CACHE_DIR")}
    return {**env, **extra}


def test_commands_write_compiled_programs_under_the_user_cache(tmp_path):
    used = _run_child(_clean_env(XDG_CACHE_HOME=str(tmp_path)))
    assert used == os.path.join(str(tmp_path), "psi0_jax", "jax_compilation")
    assert os.listdir(used), "the compiled program should have been written to the cache"


def test_the_environment_moves_or_disables_the_cache(tmp_path):
    moved = tmp_path / "elsewhere"
    assert _run_child(_clean_env(**{cli.CACHE_ENV: str(moved)})) == str(moved)
    assert os.listdir(moved)
    assert _run_child(_clean_env(**{cli.CACHE_ENV: "off"})) == "None"


def test_a_cache_already_set_is_left_alone(tmp_path):
    # JAX's own variable, as a user or a job script sets it, wins over ours.
    jax_dir = tmp_path / "jax_own"
    assert _run_child(_clean_env(JAX_COMPILATION_CACHE_DIR=str(jax_dir),
                                 **{cli.CACHE_ENV: str(tmp_path / "ours")})) == str(jax_dir)
    # In this process the test suite's own cache is set (tests/conftest.py).
    current = jax.config.jax_compilation_cache_dir
    assert current, "tests/conftest.py should have set a compilation cache for the suite"
    assert cli.use_compilation_cache() == current
    assert jax.config.jax_compilation_cache_dir == current
