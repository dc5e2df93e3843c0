"""Several processes (hosts) under `jax.distributed`, configured from the environment.

Every entry point calls `initialize_from_env()` first. With none of the variables below set it
does nothing and the run is the ordinary single-process one. With all three set, each process
joins the job before JAX touches a device, so `jax.devices()` then lists every process's devices
and the mesh spans them all:

- `PSI0_COORDINATOR_ADDRESS`: `host:port` of process 0 (it listens there, the others connect);
- `PSI0_NUM_PROCESSES`: how many processes take part;
- `PSI0_PROCESS_ID`: this process's rank, 0 .. num_processes - 1.

Our own names, not JAX's `JAX_COORDINATOR_ADDRESS` & co., because `jax.distributed.initialize()`
reads some of those by itself and a half-set mix would be hard to diagnose; here a missing or
malformed variable fails at once, naming it. On CPU the cross-process collectives are gloo over
TCP, JAX's default (`jax_cpu_collectives_implementation`).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import TypeVar

import jax
from jax.experimental import multihost_utils

ADDRESS_VAR = "PSI0_COORDINATOR_ADDRESS"
NUM_PROCESSES_VAR = "PSI0_NUM_PROCESSES"
PROCESS_ID_VAR = "PSI0_PROCESS_ID"
ENV_VARS = (ADDRESS_VAR, NUM_PROCESSES_VAR, PROCESS_ID_VAR)

T = TypeVar("T")

_initialized = False


class DistributedConfigError(ValueError):
    """The multi-process environment variables are incomplete or malformed."""


def _parse_env(environ: dict[str, str]) -> tuple[str, int, int] | None:
    present = [name for name in ENV_VARS if environ.get(name, "") != ""]
    if not present:
        return None
    missing = [name for name in ENV_VARS if name not in present]
    if missing:
        raise DistributedConfigError(
            f"{', '.join(present)} set but {', '.join(missing)} missing: a multi-process run "
            f"needs all of {', '.join(ENV_VARS)}"
        )
    address = environ[ADDRESS_VAR]
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise DistributedConfigError(f"{ADDRESS_VAR}={address!r} is not host:port")

    def integer(name: str) -> int:
        try:
            return int(environ[name])
        except ValueError:
            raise DistributedConfigError(
                f"{name}={environ[name]!r} is not an integer") from None

    num_processes, process_id = integer(NUM_PROCESSES_VAR), integer(PROCESS_ID_VAR)
    if num_processes < 1:
        raise DistributedConfigError(f"{NUM_PROCESSES_VAR}={num_processes} must be >= 1")
    if not 0 <= process_id < num_processes:
        raise DistributedConfigError(
            f"{PROCESS_ID_VAR}={process_id} must be in 0 .. {NUM_PROCESSES_VAR} - 1 "
            f"= {num_processes - 1}"
        )
    return address, num_processes, process_id


def initialize_from_env(environ: dict[str, str] | None = None) -> bool:
    """Join the multi-process job the environment describes; True if there is one.

    Must run before any other JAX call of the process (the backend is fixed by its first use).
    Calling it again is harmless: the job is joined once.
    """
    global _initialized
    parsed = _parse_env(dict(os.environ if environ is None else environ))
    if parsed is None:
        return False
    if not _initialized:
        address, num_processes, process_id = parsed
        jax.distributed.initialize(coordinator_address=address, num_processes=num_processes,
                                   process_id=process_id, local_device_ids=None)
        _initialized = True
    return True


def is_primary() -> bool:
    """Host-side effects (metrics, plots, config files, run-dir cleanup) happen here only."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Every process waits here until all have arrived; free with one process."""
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(name)


def primary_first(fn: Callable[[], T], name: str) -> T:
    """Run `fn` on the primary, then, once it is done, on every other process.

    For idempotent preparation (generating a dataset, creating a folder): on a shared file
    system the others find the primary's result and reuse it; on separate disks each writes
    its own, identical, copy. Either way no two processes write the same file at once.
    """
    if is_primary():
        result = fn()
        barrier(name)
        return result
    barrier(name)
    return fn()
