"""Device mesh and shardings: one code path for 1 or N devices (and N hosts).

The mesh has two axes. `data` splits the batch; `fsdp` splits the batch too and additionally
shards each large parameter (and its optimizer moments) along its biggest divisible axis, so
memory per device falls as devices are added. With fsdp=1 this is plain data parallelism.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from psi0_jax.configs.base import ConfigError
from psi0_jax.configs.system1 import MeshConfig

DATA_AXES = ("data", "fsdp")  # the batch dim is split over both axes
# Parameters smaller than this stay replicated: sharding them saves nothing and costs gathers.
MIN_FSDP_SIZE = 4 * 1024


def make_mesh(config: MeshConfig, devices: list[jax.Device] | None = None) -> Mesh:
    devices = list(jax.devices() if devices is None else devices)
    fsdp = config.fsdp
    data = len(devices) // fsdp if config.data == -1 else config.data
    if data * fsdp != len(devices):
        raise ConfigError(
            f"config field 'mesh': data={config.data} x fsdp={config.fsdp} does not match the "
            f"{len(devices)} available devices"
        )
    return Mesh(np.asarray(devices).reshape(data, fsdp), ("data", "fsdp"))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec(DATA_AXES))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def check_batch_divisible(batch_size: int, mesh: Mesh) -> None:
    num_shards = mesh.shape["data"] * mesh.shape["fsdp"]
    if batch_size % num_shards:
        raise ConfigError(
            f"config field 'data.batch_size': {batch_size} is not divisible by the "
            f"{num_shards} data shards of the device mesh"
        )


def _fsdp_spec(shape: tuple[int, ...], fsdp_size: int) -> PartitionSpec:
    if fsdp_size == 1 or int(np.prod(shape, dtype=np.int64)) < MIN_FSDP_SIZE:
        return PartitionSpec()
    # Shard the largest axis that divides evenly; ties go to the later axis (output features).
    for axis in sorted(range(len(shape)), key=lambda a: (shape[a], a), reverse=True):
        if shape[axis] % fsdp_size == 0:
            spec = [None] * len(shape)
            spec[axis] = "fsdp"
            return PartitionSpec(*spec)
    return PartitionSpec()


def tree_shardings(mesh: Mesh, abstract_tree: Any) -> Any:
    """Shardings for a pytree of arrays (params, optimizer state, a whole train state)."""
    fsdp_size = mesh.shape["fsdp"]
    return jax.tree.map(
        lambda leaf: NamedSharding(mesh, _fsdp_spec(tuple(leaf.shape), fsdp_size)), abstract_tree
    )
