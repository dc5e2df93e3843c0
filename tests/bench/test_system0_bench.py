"""The System-0 benchmark's env-step and PPO measurements run and report what they claim.

Fast: the env step on our debug G1, and both PPO trainers (ours and brax's `ppo.train`) on the
toy point mass, whose programs compile in seconds. Slow: the `ppo` part of the CLI on the G1 at
tiny scale, next to Playground's G1 where that optional extra is installed (MJX PPO programs
compile for minutes on a CPU).
"""

from __future__ import annotations

import json
import math
import statistics

import pytest

from psi0_jax.bench import system0
from psi0_jax.envs.wrappers import wrap_for_training
from psi0_jax.system0.toy_envs import PointMassReach

ROW_KEYS = {"bench", "impl", "num_worlds", "steps_per_call", "substeps", "ctrl_dt", "sim_dt",
            "solver_iterations", "ls_iterations", "contacts", "first_call_s", "call_s",
            "env_steps_per_s", "physics_steps_per_s", "compiled_variants"}


@pytest.fixture(scope="module")
def row():
    return system0.bench_env_steps(system0.make_our_env("debug"), num_worlds=4, num_steps=5,
                                   repeats=1)


@pytest.mark.slow
def test_env_step_row_has_its_keys_and_positive_rates(row):
    assert ROW_KEYS <= set(row)
    assert row["bench"] == "env_step" and row["impl"] == system0.OURS
    assert row["num_worlds"] == 4 and row["steps_per_call"] == 5
    assert row["env_steps_per_s"] > 0
    assert row["physics_steps_per_s"] == pytest.approx(row["env_steps_per_s"] * row["substeps"])
    assert row["substeps"] == 2  # the debug config's
    assert row["compiled_variants"] == 1  # later calls reuse the first compilation
    json.dumps(row)  # rows go to JSON as they are


def test_speedup_summary_compares_equal_world_counts():
    rows = [
        {"bench": "env_step", "impl": system0.OURS, "num_worlds": n, "substeps": 4,
         "env_steps_per_s": 2.0 * n} for n in (8, 32)
    ] + [
        {"bench": "env_step", "impl": system0.PLAYGROUND, "num_worlds": n, "substeps": 10,
         "env_steps_per_s": float(n)} for n in (8, 32, 64)
    ]
    summary = system0.summarize(rows, equal_impl=None)
    env = summary["env_speedup_vs_playground"]
    assert env["by_num_worlds"] == {"8": 2.0, "32": 2.0}
    assert env["largest_common_num_worlds"] == 32 and env["at_largest"] == 2.0
    assert (env["ours_substeps"], env["theirs_substeps"]) == (4, 10)
    assert summary["ppo_speedup_vs_playground"] is None


def test_our_env_at_another_solver_budget_is_named_and_built_with_it():
    base = system0.make_our_env("debug")
    other = system0.make_our_env("debug", iterations=3, ls_iterations=5)
    both = system0.make_our_env("debug", n_substeps=4, ctrl_dt=base.facts["ctrl_dt"],
                                iterations=3, ls_iterations=5)
    assert (other.facts["solver_iterations"], other.facts["ls_iterations"]) == (3, 5)
    assert (base.facts["solver_iterations"], base.facts["ls_iterations"]) != (3, 5)
    assert other.impl == f"{system0.OURS}@solver3x5"
    assert both.impl == f"{system0.OURS}@4sub+solver3x5" and both.facts["substeps"] == 4
    # Asking for the registered values changes nothing, so the row keeps the plain name.
    same = system0.make_our_env("debug", iterations=base.facts["solver_iterations"])
    assert same.impl == system0.OURS


def test_summary_reports_the_equal_solver_ratio_apart():
    rows = [{"bench": "env_step", "impl": impl, "num_worlds": 8, "substeps": sub,
             "env_steps_per_s": rate}
            for impl, sub, rate in ((system0.OURS, 4, 4.0), (system0.PLAYGROUND, 10, 2.0),
                                    ("ours@10sub", 10, 1.0), ("ours@10sub+solver3x5", 10, 3.0))]
    summary = system0.summarize(rows, "ours@10sub", "ours@10sub+solver3x5")
    assert summary["env_speedup_vs_playground"]["at_largest"] == 2.0
    assert summary["env_speedup_vs_playground_equal_substeps"]["at_largest"] == 0.5
    assert summary["env_speedup_vs_playground_equal_solver"]["at_largest"] == 1.5
    assert summary["ppo_speedup_vs_playground_equal_solver"] is None  # no PPO rows


def test_our_env_with_locked_fingers_is_named_and_smaller():
    base = system0.make_our_env("debug")
    locked = system0.make_our_env("debug", lock_fingers=True)
    assert locked.impl == f"{system0.OURS}@fingers_locked"
    for key in ("nq", "nv", "nu"):
        assert base.facts[key] - locked.facts[key] == 14, key
    assert locked.action_size == base.action_size
    assert system0.make_our_env("debug", lock_fingers=False).impl == system0.OURS


def _env_rows(rates: dict[str, float]) -> list[dict]:
    """env_step rows at 8 and 32 worlds, each impl at `rates[impl]` env steps/s per world."""
    return [{"bench": "env_step", "impl": impl, "num_worlds": n, "substeps": 2,
             "env_steps_per_s": rate * n} for n in (8, 32) for impl, rate in rates.items()]


def test_summary_reports_locked_fingers_against_the_full_model():
    locked = f"{system0.OURS}@fingers_locked"
    rows = _env_rows({system0.OURS: 2.0, locked: 3.0})
    summary = system0.summarize(rows, None, locked_impl=locked)
    ratio = summary["env_speedup_fingers_locked"]
    assert (ratio["ours"], ratio["theirs"]) == (locked, system0.OURS)
    assert ratio["by_num_worlds"] == {"8": 1.5, "32": 1.5}
    assert summary["ppo_speedup_fingers_locked"] is None
    assert "env_speedup_fingers_locked" not in system0.summarize(rows, None)


def test_our_env_without_self_collision_is_named_and_has_four_pairs_fewer():
    base = system0.make_our_env("debug")
    bare = system0.make_our_env("debug", leg_self_collision=False)
    assert bare.impl == f"{system0.OURS}@no_self_collision"
    assert base.env.mj_model.npair - bare.env.mj_model.npair == 4
    assert (bare.facts["nv"], bare.facts["nu"]) == (base.facts["nv"], base.facts["nu"])


def test_summary_reports_ours_over_ours_without_self_collision():
    bare = f"{system0.OURS}@no_self_collision"
    summary = system0.summarize(_env_rows({system0.OURS: 3.0, bare: 4.0}), None,
                                no_self_collision_impl=bare)
    ratio = summary["env_ratio_self_collision"]
    assert (ratio["ours"], ratio["theirs"]) == (system0.OURS, bare)
    assert ratio["by_num_worlds"] == {"8": 0.75, "32": 0.75}
    assert summary["ppo_ratio_self_collision"] is None


# ----------------------------------------------------------------------------------------------
# PPO end to end
# ----------------------------------------------------------------------------------------------

PPO_ROW_KEYS = {"bench", "impl", "num_worlds", "substeps", "trainer", "unroll_length",
                "num_minibatches", "update_epochs", "updates_per_call", "env_steps_per_call",
                "hidden_sizes", "activation", "first_call_s", "call_s", "repeats",
                "env_steps_per_s", "physics_steps_per_s"}
# Tiny: 8 worlds x 4 steps per update, 2 updates per call (brax: per epoch).
SHAPE = system0.PPOShape(num_envs=8, unroll_length=4, num_minibatches=2, update_epochs=1,
                         updates_per_call=2, hidden_sizes=(8,), episode_length=20)
REPEATS = 2


def point_mass(impl: str) -> system0.EnvUnderTest:
    env = PointMassReach()
    return system0.EnvUnderTest(impl, env, env.action_size, {"substeps": 1, "env": "point_mass"})


def assert_finite_ppo_row(row, impl):
    assert PPO_ROW_KEYS <= set(row)
    assert row["bench"] == "ppo" and row["impl"] == impl and row["num_worlds"] == SHAPE.num_envs
    assert row["env_steps_per_call"] == 2 * 8 * 4 and row["repeats"] == REPEATS
    for key in ("first_call_s", "call_s", "env_steps_per_s", "physics_steps_per_s"):
        assert math.isfinite(row[key]) and row[key] > 0, key
    assert row["env_steps_per_s"] == pytest.approx(row["env_steps_per_call"] / row["call_s"])
    json.dumps(row)


@pytest.fixture(scope="module")
def our_ppo_row():
    return system0.bench_our_ppo(point_mass(system0.OURS), SHAPE, repeats=REPEATS)


@pytest.fixture(scope="module")
def brax_ppo_row():
    # brax's trainer as the bench calls it for Playground, on a brax-API env (so with our
    # wrapper in place of Playground's, which needs Playground's state type).
    return system0.bench_playground_ppo(point_mass(system0.PLAYGROUND), SHAPE, repeats=REPEATS,
                                        wrap_env_fn=wrap_for_training)


def test_our_ppo_row_times_steady_state_apart_from_compile(our_ppo_row):
    assert_finite_ppo_row(our_ppo_row, system0.OURS)
    assert our_ppo_row["trainer"] == "psi0_jax.system0.ppo.make_update_step"
    assert our_ppo_row["compiled_variants"] == 1  # timed calls reused the first compilation
    assert our_ppo_row["first_call_s"] > our_ppo_row["call_s"]  # the compile is not in call_s


def test_brax_ppo_row_skips_compiling_and_warm_up_epochs(brax_ppo_row):
    assert_finite_ppo_row(brax_ppo_row, system0.PLAYGROUND)
    assert brax_ppo_row["trainer"] == "brax.training.agents.ppo.train"
    rates = brax_ppo_row["epoch_env_steps_per_s"]
    assert len(rates) == 2 + REPEATS and all(math.isfinite(r) and r > 0 for r in rates)
    # The first epoch compiles: its time is first_call_s; the rate is the median of the rest.
    assert brax_ppo_row["first_call_s"] == pytest.approx(brax_ppo_row["env_steps_per_call"] / rates[0])
    assert brax_ppo_row["env_steps_per_s"] == pytest.approx(statistics.median(rates[2:]))
    assert brax_ppo_row["first_call_s"] > brax_ppo_row["call_s"]
    assert brax_ppo_row["train_call_s"] >= sum(brax_ppo_row["env_steps_per_call"] / r for r in rates)


def test_ppo_rows_give_a_finite_speedup_in_the_json(our_ppo_row, brax_ppo_row, tmp_path):
    rows = [our_ppo_row, brax_ppo_row]
    path = system0.write_results("ppo", rows, str(tmp_path), summary=system0.summarize(rows, None))
    written = json.loads(open(path).read())
    assert [r["impl"] for r in written["rows"]] == [system0.OURS, system0.PLAYGROUND]
    ppo = written["summary"]["ppo_speedup_vs_playground"]
    expected = our_ppo_row["env_steps_per_s"] / brax_ppo_row["env_steps_per_s"]
    assert ppo["by_num_worlds"] == {"8": pytest.approx(expected)}
    assert math.isfinite(ppo["at_largest"]) and ppo["at_largest"] > 0
    assert written["summary"]["env_speedup_vs_playground"] is None


def test_ppo_shape_refuses_worlds_brax_cannot_split():
    with pytest.raises(ValueError, match="divisible"):
        system0.PPOShape(num_envs=10, unroll_length=4, num_minibatches=4, update_epochs=1,
                         updates_per_call=1, hidden_sizes=(8,)).check()


def test_unknown_part_is_refused(tmp_path):
    with pytest.raises(SystemExit):
        system0.main(["--parts", "training", "--out", str(tmp_path)])


@pytest.mark.slow
def test_ppo_part_on_the_g1_writes_finite_rows_and_speedup(tmp_path):
    """`--parts ppo` end to end at tiny scale: our G1 (debug config), and Playground's
    G1JoystickFlatTerrain under brax's `ppo.train` where Playground is installed."""
    argv = ["--parts", "ppo", "--env-config", "debug", "--equal-substeps", "off",
            "--lock-fingers", "off", "--self-collision-cost", "off",
            "--ppo-worlds", "4", "--ppo-unroll", "4", "--ppo-minibatches", "2",
            "--ppo-epochs", "1", "--ppo-updates-per-call", "1", "--ppo-repeats", "1",
            "--ppo-hidden", "16", "--out", str(tmp_path), "--name", "s0"]
    system0.main(argv)
    written = json.loads(next(tmp_path.glob("s0_*.json")).read_text())
    impls = [r["impl"] for r in written["rows"]]
    with_playground = system0.playground_available()
    assert impls == ([system0.OURS, system0.PLAYGROUND] if with_playground else [system0.OURS])
    for row in written["rows"]:
        assert row["bench"] == "ppo" and row["num_worlds"] == 4 and "device_peak_bytes" in row
        for key in ("first_call_s", "call_s", "env_steps_per_s", "physics_steps_per_s"):
            assert math.isfinite(row[key]) and row[key] > 0, (row["impl"], key)
    ppo = written["summary"]["ppo_speedup_vs_playground"]
    if with_playground:
        assert math.isfinite(ppo["at_largest"]) and ppo["at_largest"] > 0
        assert (ppo["ours_substeps"], ppo["theirs_substeps"]) == (2, 10)
    else:
        assert ppo is None
