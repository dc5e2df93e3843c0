"""How `make test` shares the suite between its two xdist workers.

Every test file is one unit of work (xdist's `loadfile`: a file's module fixtures build once),
except the files of `SHARED_UNITS`, which use a costly session fixture: a session fixture is
built once per worker, so they run as one unit and record the reach demonstrations once.
Units are handed out in the order the workers collected them (`--no-loadscope-reorder`), and
`order_costliest_first` sorts the collection so that the costliest go first (list scheduling,
longest first), which keeps one long file from running alone at the end. Neither changes what
runs, only where and when.
"""

from __future__ import annotations

import warnings

import pytest
from xdist.scheduler import LoadFileScheduling

# Files whose tests use these session fixtures (tests/conftest.py) share one unit.
SHARED_SESSION_FIXTURES = ("reach_task", "reach_demos")
SHARED_UNITS = {
    "reach_demos": (
        "tests/envs/test_reach.py",
        "tests/envs/test_task_system0.py",
        "tests/pipeline/test_closed_loop.py",
        "tests/pipeline/test_record_demos.py",
        "tests/system1/test_rope_3d_training.py",
    ),
}
# Ordered by measured cost in the fast suite on two cores (`--durations=0`, summed per file);
# the files not named follow in collection order.
COSTLIEST_FIRST = (
    "reach_demos",
    "tests/envs/test_push.py",
    "tests/system0/test_locomotion.py",
    "tests/system1/test_mmdit.py",
    "tests/system0/test_rl_run.py",
    "tests/system1/test_action_expert.py",
    "tests/system1/test_posttrain.py",
    "tests/system1/test_rtc_options.py",
    "tests/system0/test_ppo.py",
    "tests/runs/test_mesh.py",
    "tests/system0/test_ppo_sharded.py",
    "tests/system1/test_train.py",
    "tests/system0/test_sweep.py",
    "tests/system1/test_overfit.py",
    "tests/system2/test_feature_cache.py",
    "tests/system1/test_rope_3d.py",
    "tests/system1/test_flow.py",
    "tests/envs/test_camera.py",
    "tests/test_package.py",
    "tests/data/test_lerobot_stream.py",
    "tests/envs/test_wrappers.py",
    "tests/system2/test_points3d.py",
    "tests/bench/test_system1_bench.py",
    "tests/system2/test_features.py",
    "tests/system2/test_points3d_feature_cache.py",
    "tests/system0/test_killed_run.py",
    "tests/bench/test_system0_bench.py",
)

_UNIT_OF_FILE = {path: unit for unit, paths in SHARED_UNITS.items() for path in paths}


def file_of(nodeid: str) -> str:
    return nodeid.split("::", 1)[0]


def unit_of(nodeid: str) -> str:
    return _UNIT_OF_FILE.get(file_of(nodeid), file_of(nodeid))


class SharedFixtureScheduling(LoadFileScheduling):
    """`loadfile`, with the files of a shared unit as one."""

    def _split_scope(self, nodeid: str) -> str:
        return unit_of(nodeid)


def order_costliest_first(items: list[pytest.Item]) -> None:
    """Sort the collected tests by unit rank, keeping each unit's own order; warn about a file
    that uses a shared session fixture without being in its unit (it would build it again)."""
    rank = {unit: k for k, unit in enumerate(COSTLIEST_FIRST)}
    first_seen = {unit: k for k, unit in enumerate(dict.fromkeys(unit_of(i.nodeid)
                                                                for i in items))}
    items.sort(key=lambda i: (rank.get(unit_of(i.nodeid), len(rank)), first_seen[unit_of(i.nodeid)]))
    strays = sorted({file_of(i.nodeid) for i in items
                     if set(SHARED_SESSION_FIXTURES) & set(getattr(i, "fixturenames", ()))
                     and file_of(i.nodeid) not in _UNIT_OF_FILE})
    if strays:
        warnings.warn(pytest.PytestWarning(
            f"tests/scheduling.py: {strays} use a shared session fixture "
            f"{SHARED_SESSION_FIXTURES}; add them to SHARED_UNITS so it is built once"), stacklevel=2)
