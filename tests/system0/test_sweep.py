"""Hyperparameter sweeps of System-0's PPO: the grid, one vmapped program whose members are
the standalone runs, the artefacts (summary, curves, plot, best member as a loadable run),
non-finite members ranked last, and members split over 4 simulated devices (a subprocess)."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from psi0_jax.configs.base import ConfigError
from psi0_jax.configs.sweep import SWEEP_AXES, SWEEP_CONFIGS, SweepConfig, get_sweep_config
from psi0_jax.runs.cli import config_from_cli
from psi0_jax.runs.run_dir import RunDirExistsError
from psi0_jax.system0 import checkpoint as rl_checkpoint
from psi0_jax.system0 import ppo, sweep
from psi0_jax.system0.environments import make_env
from tests.xla_flags import suite_xla_flags

LEARNING_RATES = ("1e-3", "3e-2")
# The point mass at a size that compiles and runs in seconds; the same flags drive the CLI in
# the multi-device subprocess, so both build exactly this config.
TINY_ARGS = ["--config", "point_mass", "--seeds", "2", "--learning-rate", *LEARNING_RATES,
             "--rl.ppo.num-envs", "8", "--rl.ppo.unroll-length", "10",
             "--rl.ppo.episode-length", "20", "--rl.ppo.num-updates", "4",
             "--rl.ppo.update-epochs", "2", "--rl.ppo.num-minibatches", "2",
             "--rl.ppo.actor-hidden-sizes", "16", "--rl.ppo.critic-hidden-sizes", "16"]


def tiny_config(run_dir: str, *extra: str) -> SweepConfig:
    return config_from_cli(SWEEP_CONFIGS, "point_mass", [*TINY_ARGS, "--run-dir", run_dir, *extra])


@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory):
    config = tiny_config(str(tmp_path_factory.mktemp("sweep") / "tiny"))
    return config, sweep.run_sweep(config)


# ----------------------------------------------------------------------------------------------
# Config and grid
# ----------------------------------------------------------------------------------------------


def test_sweep_axes_are_the_traced_hyperparameters():
    assert SWEEP_AXES == tuple(f.name for f in dataclasses.fields(ppo.PPOHParams))


def test_every_registered_sweep_validates():
    for name in SWEEP_CONFIGS.names():
        config = get_sweep_config(name)
        assert config.name == name and config.num_members >= 2


def test_grid_enumerates_points_then_seeds():
    config = SweepConfig(seeds=2, learning_rate=(1e-3, 3e-3), entropy_coef=(0.0, 1e-2))
    assert config.swept_axes == ("learning_rate", "entropy_coef")
    assert config.grid() == [{"learning_rate": 1e-3, "entropy_coef": 0.0},
                             {"learning_rate": 1e-3, "entropy_coef": 1e-2},
                             {"learning_rate": 3e-3, "entropy_coef": 0.0},
                             {"learning_rate": 3e-3, "entropy_coef": 1e-2}]
    members = sweep.members_of(dataclasses.replace(config, rl=dataclasses.replace(config.rl,
                                                                                  seed=10)))
    assert [m.seed for m in members] == [10, 11] * 4
    assert members[3].point == {"learning_rate": 1e-3, "entropy_coef": 1e-2}
    # No axis: the base run over seeds.
    assert SweepConfig(seeds=3).grid() == [{}] and SweepConfig(seeds=3).num_members == 3


@pytest.mark.parametrize("change, field", [
    ({"learning_rate": (1e-3, -1.0)}, "learning_rate"),
    ({"gamma": (0.99, 0.99)}, "gamma"),
    ({"seeds": 0}, "seeds"),
    ({"score_fraction": 0.0}, "score_fraction"),
])
def test_config_errors_name_the_field(change, field):
    with pytest.raises(ConfigError, match=field):
        dataclasses.replace(SweepConfig(), **change).validate()


def test_one_members_worlds_are_not_split_over_devices():
    base = SweepConfig()
    config = dataclasses.replace(base, rl=dataclasses.replace(
        base.rl, ppo=dataclasses.replace(base.rl.ppo, num_devices=2)))
    with pytest.raises(ConfigError, match="rl.ppo.num_devices"):
        config.validate()


def test_devices_must_split_the_members_evenly(monkeypatch):
    config = SweepConfig(seeds=2, learning_rate=(1e-3, 3e-3), devices=3)
    with pytest.raises(ConfigError, match="'devices'.*sees"):
        sweep.resolve_devices(config)  # this process sees fewer devices
    monkeypatch.setattr(sweep.jax, "local_device_count", lambda: 8)
    with pytest.raises(ConfigError, match="4 members .* do not split evenly over 3"):
        sweep.resolve_devices(config)
    # 0: as many devices as split the members evenly.
    assert sweep.resolve_devices(dataclasses.replace(config, devices=0)) == 4
    assert sweep.resolve_devices(dataclasses.replace(config, devices=0, seeds=4)) == 8


# ----------------------------------------------------------------------------------------------
# The sweep
# ----------------------------------------------------------------------------------------------


def test_sweep_writes_summary_curves_plot_and_best(tiny_sweep):
    config, result = tiny_sweep
    files = set(os.listdir(result.run_dir))
    assert {"sweep.json", "curves.npz", "sweep.png", "best"} <= files
    with open(os.path.join(result.run_dir, "sweep.json")) as f:
        summary = json.load(f)
    assert summary["num_members"] == 4 and summary["swept_axes"] == ["learning_rate"]
    assert [r["seed"] for r in summary["members"]] == [0, 1, 0, 1]
    assert summary["env_steps_per_member"] == 4 * 8 * 10
    with np.load(os.path.join(result.run_dir, "curves.npz")) as curves:
        assert curves["loss/total"].shape == (4, 4)
        np.testing.assert_allclose(curves["optim/learning_rate"][:, 0],
                                   [1e-3, 1e-3, 3e-2, 3e-2], rtol=1e-6)
    # Points are ranked by their mean score, which is the mean of their seeds' scores.
    means = [p["mean"] for p in summary["points"]]
    assert means == sorted(means, reverse=True)
    for point in summary["points"]:
        assert point["mean"] == pytest.approx(np.mean(point["scores"]))
    assert summary["best_point"] == summary["points"][0]
    best = summary["best_member"]
    assert best["score"] == max(r["score"] for r in summary["members"])
    # Two step sizes this far apart train differently.
    assert summary["points"][0]["scores"] != summary["points"][1]["scores"]


def test_each_member_is_the_standalone_run(tiny_sweep):
    """Member (lr, seed) against `make_train` of that lr alone, keyed as `make rl --seed`."""
    config, result = tiny_sweep
    members = sweep.members_of(config)
    env = make_env(config.rl)
    for index in (1, 2):  # (lr 1e-3, seed 1) and (lr 3e-2, seed 0)
        member = members[index].rl_config(config.rl)
        _, metrics = ppo.make_train(env, member.ppo)(jax.random.PRNGKey(member.seed))
        for name in ("loss/total", "policy/approx_kl", "optim/learning_rate", "env_steps"):
            np.testing.assert_allclose(result.metrics[name][index], np.asarray(metrics[name]),
                                       rtol=1e-4, atol=1e-6, err_msg=f"member {index}: {name}")


def test_best_member_loads_as_a_system0_run(tiny_sweep):
    config, result = tiny_sweep
    best = result.summary["best_member"]
    policy_fn, assets = rl_checkpoint.load_policy(result.summary["best_run_dir"])
    assert assets["config"]["seed"] == best["seed"]
    assert assets["config"]["ppo"]["learning_rate"] == best["point"]["learning_rate"]
    assert assets["checkpoint_step"] == config.rl.ppo.num_updates
    # The saved actor is the member's, not another member's: rebuild the member alone.
    member = sweep.members_of(config)[best["index"]].rl_config(config.rl)
    env = make_env(member)
    program = ppo.make_program(env, member.ppo)
    state, _ = ppo.make_train(env, member.ppo)(jax.random.PRNGKey(member.seed))
    obs = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(3), 5)).obs
    expected = program.networks.policy(program.policy_params(state), obs, deterministic=True)
    np.testing.assert_allclose(np.asarray(policy_fn(obs)), np.asarray(expected),
                               rtol=1e-4, atol=1e-5)


def test_occupied_run_dir_is_refused(tiny_sweep):
    config, result = tiny_sweep
    with pytest.raises(RunDirExistsError, match="--overwrite"):
        sweep.run_sweep(config)
    assert os.path.exists(os.path.join(result.run_dir, "sweep.json"))  # nothing lost


def test_nonfinite_member_is_named_and_ranked_last(tiny_sweep):
    config, result = tiny_sweep
    metrics = {name: values.copy() for name, values in result.metrics.items()}
    metrics["loss/total"][2, 2:] = np.nan  # member 2 (lr 3e-2, seed 0) breaks at update 3
    summary = sweep.summarize(config, sweep.members_of(config), metrics, wall_seconds=1.0)
    broken = summary["members"][2]
    assert broken["nonfinite_at_update"] == 3 and broken["score"] is None
    assert summary["best_member"]["index"] != 2
    # Its point has no mean (a diverged seed is not averaged away) and ranks last.
    assert summary["points"][-1]["point"] == {"learning_rate": 3e-2}
    assert summary["points"][-1]["mean"] is None
    assert "nan" in sweep.format_table(summary)


def test_members_split_over_four_devices_match_one_device(tiny_sweep, tmp_path):
    _, result = tiny_sweep
    run_dir = str(tmp_path / "four_devices")
    env = {**os.environ, "JAX_PLATFORMS": "cpu",
           "XLA_FLAGS": suite_xla_flags("--xla_force_host_platform_device_count=4")}
    out = subprocess.run([sys.executable, "-m", "psi0_jax.system0.sweep", *TINY_ARGS,
                          "--run-dir", run_dir, "--devices", "4", "--no-save-best"],
                         env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "on 4 x" in out.stdout and "rank" in out.stdout
    with open(os.path.join(run_dir, "sweep.json")) as f:
        summary = json.load(f)
    assert summary["devices"] == 4 and "best_run_dir" not in summary
    with np.load(os.path.join(run_dir, "curves.npz")) as curves:
        for name in ("loss/total", "policy/approx_kl", "episode/return"):
            np.testing.assert_allclose(curves[name], result.metrics[name], rtol=1e-4,
                                       atol=1e-6, equal_nan=True, err_msg=name)


@pytest.mark.slow
def test_g1_debug_sweep_trains_and_its_best_member_evaluates(tmp_path):
    """The registered G1 sweep (4 members of 8 worlds, domain randomisation per world) as one
    program, and its best member evaluated from its run directory alone (~7 min on 2 cores)."""
    from psi0_jax.system0.evaluate import evaluate_run

    config = dataclasses.replace(get_sweep_config("debug"), run_dir=str(tmp_path / "g1"))
    result = sweep.run_sweep(config)
    summary = result.summary
    assert summary["num_members"] == 4
    assert all(r["nonfinite_at_update"] is None for r in summary["members"])
    assert all(p["mean"] is not None and np.isfinite(p["mean"]) for p in summary["points"])
    eval_path, video = evaluate_run(summary["best_run_dir"], num_episodes=4, render=False)
    with open(eval_path) as f:
        assert json.load(f)["num_episodes"] == 4
    assert video is None
