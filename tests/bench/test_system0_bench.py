"""The System-0 benchmark's env-step measurement runs on our env and reports what it claims.

Only our env: Playground is an optional extra, absent in CI, and compiles for minutes.
"""

from __future__ import annotations

import json

import pytest

from psi0_jax.bench import system0

ROW_KEYS = {"bench", "impl", "num_worlds", "steps_per_call", "substeps", "ctrl_dt", "sim_dt",
            "solver_iterations", "ls_iterations", "contacts", "first_call_s", "call_s",
            "env_steps_per_s", "physics_steps_per_s", "compiled_variants"}


@pytest.fixture(scope="module")
def row():
    return system0.bench_env_steps(system0.make_our_env("debug"), num_worlds=4, num_steps=5,
                                   repeats=1)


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
