"""Suite-wide test settings and the fixtures several test packages share.

One persistent JAX compilation cache per test run, shared by the xdist workers: many tests
compile the same program (the same env step, the same train step of the same tiny config)
from distinct closures, which the in-memory jit caches never share. The cache is keyed on the
program's HLO, so a hit is the executable XLA would have built again; tracing still runs.
It lives under the run's pytest base temporary directory, so every run starts empty.
"""

from __future__ import annotations

import os

from psi0_jax.runs.cli import configure_process

configure_process()  # before any test's first JAX computation, as every entry point does

import jax  # noqa: E402
import pytest  # noqa: E402
from jax.experimental.compilation_cache import compilation_cache  # noqa: E402

from psi0_jax.configs.tasks import get_task_config  # noqa: E402

# The shared reach demonstrations are one batch of the debug recording (8 episodes of 60
# control steps): the very program `record_demos` compiles for the debug task.
REACH_DEMO_KEY = 7


@pytest.fixture(scope="session", autouse=True)
def _compilation_cache(tmp_path_factory):
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # the run's directory, above each worker's own
    compilation_cache.set_cache_dir(str(root / "jax_compilation_cache"))
    yield
    compilation_cache.set_cache_dir(None)
    compilation_cache.reset_cache()


@pytest.fixture(scope="session")
def reach_task():
    """The debug reach task, one instance per session (its compiled programs are cached on it)."""
    from psi0_jax.envs.tasks.reach import ReachTask  # MJX: only for the tests that use it

    return ReachTask(get_task_config("debug").task)


@pytest.fixture(scope="session")
def reach_demos(reach_task):
    """Scripted-expert demonstrations on the debug reach task (`record_demonstrations`), shared
    by the reach-task tests and the closed loop, which trains its System-1 on them."""
    from psi0_jax.envs.tasks.reach_expert import record_demonstrations

    recording = get_task_config("debug").recording
    return record_demonstrations(reach_task, recording.num_episodes, recording.episode_steps,
                                 jax.random.PRNGKey(REACH_DEMO_KEY))
