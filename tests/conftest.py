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
from tests.scheduling import SharedFixtureScheduling, order_costliest_first
from tests.xla_flags import suite_xla_flags

# Fast-compile flags before JAX's first computation (tests/xla_flags.py says why).
os.environ["XLA_FLAGS"] = suite_xla_flags(os.environ.get("XLA_FLAGS", "")).strip()
configure_process()  # before any test's first JAX computation, as every entry point does

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import pytest  # noqa: E402
from jax.experimental.compilation_cache import compilation_cache  # noqa: E402

from psi0_jax.configs.tasks import get_task_config  # noqa: E402


def pytest_xdist_make_scheduler(config, log):
    """`--dist loadfile` (`make test`), with the files sharing a session fixture as one unit."""
    if config.getvalue("dist") == "loadfile":
        return SharedFixtureScheduling(config, log)
    return None


def pytest_collection_modifyitems(config, items):
    if os.environ.get("PYTEST_XDIST_WORKER"):  # the controller queues units in this order
        order_costliest_first(items)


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
def reach_demo_key():
    """The key `reach_demos` is recorded from, for a test that records its episodes again."""
    return jax.random.PRNGKey(REACH_DEMO_KEY)


@pytest.fixture(scope="session")
def reach_demos(reach_task):
    """Scripted-expert demonstrations on the debug reach task (`record_demonstrations`), shared
    by the reach-task tests and the closed loop, which trains its System-1 on them."""
    from psi0_jax.envs.tasks.reach_expert import record_demonstrations

    recording = get_task_config("debug").recording
    return record_demonstrations(reach_task, recording.num_episodes, recording.episode_steps,
                                 jax.random.PRNGKey(REACH_DEMO_KEY))


@pytest.fixture(scope="session")
def debug_rl_config():
    """The `debug` RL config (per-joint scales around the commanded pose, 2 stacked frames)."""
    from psi0_jax.configs.rl import get_rl_config

    return get_rl_config("debug")


@pytest.fixture(scope="session")
def debug_locomotion_env(debug_rl_config):
    from psi0_jax.system0.locomotion import G1LocomotionEnv

    return G1LocomotionEnv(debug_rl_config.g1)


@pytest.fixture(scope="session")
def random_system0_checkpoint(debug_rl_config, debug_locomotion_env, tmp_path_factory):
    """(policy, params, assets) read back from a debug-config System-0 checkpoint of a random
    actor, written through `save_checkpoint` (no training, nothing compiled)."""
    from brax.training.acme import running_statistics

    from psi0_jax.runs.checkpoints import Checkpointer
    from psi0_jax.system0 import checkpoint as rl_checkpoint
    from psi0_jax.system0.ppo import PPOHParams, TrainState

    assets = rl_checkpoint.make_assets(debug_rl_config, debug_locomotion_env)
    networks = rl_checkpoint.networks_from_assets(assets)
    obs_spec = rl_checkpoint.obs_spec_from_shapes(assets["obs_shapes"])
    zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), obs_spec)
    params = networks.init(jax.random.PRNGKey(0), zeros)
    # Larger weights than the init's near-zero last layer, so actions reach the clip.
    leaves, treedef = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.PRNGKey(1), len(leaves))
    params = treedef.unflatten([leaf + 0.3 * jax.random.normal(key, leaf.shape)
                                for leaf, key in zip(leaves, keys, strict=True)])
    # As arrays, the way a jitted PPO update leaves them (init_state gives a float std_eps).
    stats = jax.tree.map(jnp.asarray,
                         running_statistics.init_state(networks.normalizer_inputs(obs_spec)))
    learner = TrainState(params=params, opt_state=(), obs_stats=stats, env_state=None,
                         hparams=PPOHParams.from_config(debug_rl_config.ppo),
                         key=jax.random.PRNGKey(2), update_step=jnp.zeros((), jnp.int32))
    directory = str(tmp_path_factory.mktemp("system0") / "checkpoints")
    ckpt = Checkpointer(directory)
    rl_checkpoint.save_checkpoint(ckpt, 1, learner, networks.policy_params(params, stats),
                                  assets, with_worlds=False)
    ckpt.close()
    return rl_checkpoint.restore_policy(directory)
