"""PPO with its worlds split over several devices (8 simulated CPU devices, in a subprocess):
the same numbers as one device, the env state really split and the learner replicated, a
sharded run stopped and resumed, and device counts that cannot split the worlds refused with
the field's name."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from psi0_jax.configs.base import ConfigError
from psi0_jax.configs.ppo import PPOConfig
from psi0_jax.system0 import ppo
from psi0_jax.system0.toy_envs import PointMassReach
from tests.xla_flags import suite_xla_flags

# Float32 sums taken in another order (per device, then across devices) differ in the last
# bits; over 4 updates that stays far below these.
RTOL, ATOL = 1e-4, 1e-6


@pytest.fixture(scope="module")
def sharded(tmp_path_factory):
    out_dir = str(tmp_path_factory.mktemp("ppo_sharded"))
    # The suite's fast-compile flags (tests/xla_flags.py), with simulated devices.
    env = {**os.environ, "JAX_PLATFORMS": "cpu",
           "XLA_FLAGS": suite_xla_flags("--xla_force_host_platform_device_count=8")}
    worker = os.path.join(os.path.dirname(__file__), "ppo_sharded_worker.py")
    out = subprocess.run([sys.executable, worker, out_dir], env=env, capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    facts = json.loads(out.stdout.strip().splitlines()[-1])
    with np.load(os.path.join(out_dir, "arrays.npz")) as data:
        arrays = dict(data)
    return facts, arrays


def _group(arrays: dict[str, np.ndarray], prefix: str) -> dict[str, np.ndarray]:
    return {key[len(prefix):]: value for key, value in arrays.items()
            if key.startswith(prefix)}


def _assert_close(arrays: dict[str, np.ndarray], got_prefix: str, want_prefix: str) -> None:
    got, want = _group(arrays, got_prefix), _group(arrays, want_prefix)
    assert want and sorted(got) == sorted(want), (sorted(got), sorted(want))
    for key, value in want.items():
        np.testing.assert_allclose(got[key], value, rtol=RTOL, atol=ATOL, equal_nan=True,
                                   err_msg=f"{got_prefix}{key}")


def test_eight_device_run_resumed_matches_the_one_device_run(sharded):
    """The run loop on 8 devices, stopped after update 1 and resumed, against the whole run as
    one program on one device: every metric of every update, and the final train state."""
    facts, _ = sharded
    assert facts["stopped_at"] == 1
    records = facts["records"]
    assert [r["step"] for r in records] == [1, 2, 3, 4]  # nothing repeated after the resume
    for record, want in zip(records, facts["reference_metrics"], strict=True):
        for key, value in want.items():
            np.testing.assert_allclose(record[key], value, rtol=RTOL, atol=ATOL,
                                       err_msg=f"update {record['step']}: {key}")
    # The comparison has teeth: episodes ended (fresh resets, time limits) in every update.
    assert all(r["episode/count"] > 0 for r in records)
    assert all(np.isfinite(r["loss/total"]) and r["optim/grad_norm"] > 0 for r in records)


def test_sharded_checkpoint_restores_on_any_device_count(sharded):
    facts, arrays = sharded
    assert facts["checkpoint_steps"][-1] == 4
    assert facts["restored8"]["env_state"]["shards"] == 8
    assert facts["restored1"]["env_state"]["shards"] == 1
    for devices in (8, 1):
        assert facts[f"restored{devices}"]["update_step"] == 4
        for part in ("params", "obs_stats", "env_state"):
            _assert_close(arrays, f"resumed{devices}/{part}/", f"reference/{part}/")


def test_worlds_are_split_and_the_learner_replicated(sharded):
    facts, _ = sharded
    env_leaves, learner = facts["init8"]["env_state"], facts["init8"]["learner"]
    for leaf in env_leaves:  # every env-state leaf, 16 worlds as 2 per device
        assert leaf["shards"] == leaf["devices"] == 8 and not leaf["replicated"]
        assert leaf["shard_rows"] == [2] * 8
    assert learner and all(learner)  # params, optimiser state, statistics, key everywhere


def test_per_world_models_follow_their_worlds_onto_devices(sharded):
    # The env state after 10 steps (resets included) and every step's rewards.
    facts, arrays = sharded
    _assert_close(arrays, "randomized8/", "randomized1/")
    models = arrays["randomized1/env_state/.info['world_model']['max_accel']"]
    assert len(np.unique(models)) == models.size == 16  # the models do differ
    # Each device holds its own worlds' models: 2 rows of 16 on each of 8 devices.
    assert facts["randomized8"]["shard_rows"] == [2] * 8 and not facts["randomized8"]["replicated"]
    # Episodes of 6 steps: within the 10 steps every world went through a fresh reset.
    assert np.all(arrays["randomized1/env_state/.info['steps']"] < 10)


def test_a_learner_only_resume_restarts_the_same_worlds_on_any_device_count(sharded):
    facts, arrays = sharded
    _assert_close(arrays, "restarted8/", "restarted1/")
    assert facts["restarted8"]["shard_rows"] == [2] * 8 and not facts["restarted8"]["replicated"]
    # Restarted in their models: the critic's last input is each world's force scale.
    np.testing.assert_array_equal(
        arrays["restarted1/worlds/.obs['privileged_state']"][:, -1],
        arrays["restarted1/worlds/.info['world_model']['max_accel']"])


def test_device_counts_the_worlds_cannot_use_are_refused(sharded):
    facts, _ = sharded
    assert facts["all_devices"] == 8  # num_devices = 0: every local device
    uneven = facts["errors"]["all_devices_uneven"]
    assert "'num_devices'" in uneven and "num_envs = 12" in uneven and "multiple of 8" in uneven
    too_many = facts["errors"]["too_many"]
    assert "'num_devices'" in too_many and "sees 8" in too_many


@pytest.mark.parametrize(("overrides", "message"), [
    (dict(num_envs=12, num_devices=8), r"'num_devices'.*num_envs = 12.*multiple of 8 \(e\.g\. 16\)"),
    (dict(num_envs=16, unroll_length=1, num_minibatches=4, num_devices=8),
     r"'num_devices'.*minibatch_size .* = 4 .*multiple of 8"),
    (dict(num_devices=-1), r"'num_devices'.*>= 0"),
])
def test_config_validation_names_num_devices(overrides, message):
    with pytest.raises(ConfigError, match=message):
        PPOConfig(**overrides).validate()
    with pytest.raises(ConfigError, match="'num_devices'"):
        ppo.make_program(PointMassReach(), PPOConfig(**overrides))
