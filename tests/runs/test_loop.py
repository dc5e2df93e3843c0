"""The host loop's schedule: records, saves, the budget, and the guard before each."""

from __future__ import annotations

import pytest

from psi0_jax.runs.loop import LoopPlan, run_host_loop


def _run(plan: LoopPlan, fail_at: int | None = None):
    events: list[tuple] = []
    done = [plan.start]

    def advance(length: int) -> int:
        done[0] += length
        events.append(("step", done[0]))
        return length

    def guard() -> None:
        if fail_at is not None and done[0] >= fail_at:
            raise FloatingPointError(f"bad at {done[0]}")

    end = run_host_loop(plan, advance, lambda d, w, s: events.append(("log", d, sum(w))),
                        lambda d: events.append(("save", d)), before_record=guard)
    return end, events


def test_logs_and_saves_on_their_boundaries_and_always_at_the_end():
    end, events = _run(LoopPlan(start=0, total=7, log_every=2, checkpoint_every=3))
    assert end.done == 7 and not end.out_of_time
    assert [e for e in events if e[0] == "log"] == [("log", 2, 2), ("log", 4, 2), ("log", 6, 2),
                                                     ("log", 7, 1)]
    assert [e[1] for e in events if e[0] == "save"] == [3, 6, 7]


def test_calls_of_several_steps_end_with_a_shorter_one():
    end, events = _run(LoopPlan(start=4, total=14, log_every=4, checkpoint_every=8,
                                steps_per_call=4))
    assert [e[1] for e in events if e[0] == "step"] == [8, 12, 14]
    assert [e for e in events if e[0] == "log"] == [("log", 8, 4), ("log", 12, 4),
                                                     ("log", 14, 2)]
    assert [e[1] for e in events if e[0] == "save"] == [8, 14]
    assert end.done == 14


def test_a_spent_budget_stops_after_the_call_logged_and_saved():
    end, events = _run(LoopPlan(start=0, total=100, log_every=50, checkpoint_every=50,
                                time_limit_s=1e-9))
    assert end.out_of_time and end.done == 1
    assert events == [("step", 1), ("log", 1, 1), ("save", 1)]


def test_the_guard_runs_before_anything_is_written():
    with pytest.raises(FloatingPointError, match="bad at 4"):
        _run(LoopPlan(start=0, total=10, log_every=2, checkpoint_every=2), fail_at=3)
