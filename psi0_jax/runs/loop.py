"""The one host loop every trainer runs (System-1's flow matching, System-0's PPO).

The device does the work in jitted calls of one or more steps; the host decides, after each
call, whether to write a metrics record (every `log_every` steps), save a checkpoint (every
`checkpoint_every`), or stop at a wall-clock budget. The last step, and the step at which the
budget runs out, are always both logged and saved, so a run stopped by its budget resumes from
exactly where it stopped. What a step is, what a record holds and what a save writes are the
trainer's: the loop only keeps the schedule.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any


@dataclasses.dataclass(frozen=True)
class LoopPlan:
    start: int  # steps already done (0, or the step a resumed checkpoint holds)
    total: int  # the run's last step
    log_every: int  # steps between metrics records
    checkpoint_every: int  # steps between checkpoints
    steps_per_call: int = 1  # steps in one device call (the last call may be shorter)
    time_limit_s: float = 0.0  # wall-clock budget of this process; 0: none


@dataclasses.dataclass(frozen=True)
class LoopEnd:
    done: int  # steps done when the loop ended
    out_of_time: bool  # True when the budget, not `total`, ended it
    wall_seconds: float  # this process's time in the loop


def run_host_loop(plan: LoopPlan, advance: Callable[[int], Any],
                  log: Callable[[int, list[Any], float], None], save: Callable[[int], None],
                  before_record: Callable[[], None] = lambda: None) -> LoopEnd:
    """Run `advance(length)` (one device call of `length` steps, returning its metrics) from
    `plan.start` to `plan.total`. `log(done, window, seconds)` gets the metrics of every call
    since the last record and the seconds they took (checkpoint saves excluded); `save(done)`
    writes a checkpoint; `before_record()` runs before either (a trainer's non-finite guard:
    nothing bad is written)."""
    done = plan.start
    window: list[Any] = []
    run_start = time.perf_counter()
    window_start = run_start
    out_of_time = False
    while done < plan.total:
        length = min(plan.steps_per_call, plan.total - done)
        window.append(advance(length))
        done += length
        out_of_time = (plan.time_limit_s > 0
                       and time.perf_counter() - run_start >= plan.time_limit_s)
        last = done == plan.total or out_of_time
        if done % plan.log_every == 0 or last:
            before_record()
            log(done, window, time.perf_counter() - window_start)
            window = []
        if done % plan.checkpoint_every == 0 or last:
            before_record()
            save(done)
        if not window:  # a record was just written: keep the save out of the next window
            window_start = time.perf_counter()
        if out_of_time:
            break
    return LoopEnd(done, out_of_time, time.perf_counter() - run_start)
