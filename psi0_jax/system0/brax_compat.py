"""What brax 0.14's training loops still call on jax and newer jax releases dropped.

brax's PPO copies its train state onto the local devices with `jax.device_put_replicated` (and
reads it back as `addressable_shards[0].data.squeeze(0)`), which jax removed. `ensure_brax_compat()`
puts back an equivalent, only where jax lacks it, so a jax that still has its own keeps it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

_BRAX_PMAP_AXIS = "i"  # brax.training.agents.{ppo,sac,apg}.train._PMAP_AXIS_NAME


def device_put_replicated(tree: Any, devices: Sequence[jax.Device]) -> Any:
    """Every leaf stacked `len(devices)` times along a new leading axis, slice i on devices[i]:
    the layout `jax.pmap` expects for an argument mapped over those devices."""
    devices = list(devices)
    if not devices:
        raise ValueError("device_put_replicated needs at least one device")
    # The mesh axis is named like brax's pmap axis ('i' in its PPO, SAC and APG): jax's pmap
    # returns arrays sharded over a mesh axis of that name, and an input laid out on a mesh
    # named otherwise is a different sharding, so brax's second `training_epoch` call would
    # compile the whole program again (docs/experiments/ppo_vs_brax.md, "brax on this jax").
    sharding = NamedSharding(Mesh(np.array(devices), (_BRAX_PMAP_AXIS,)),
                             PartitionSpec(_BRAX_PMAP_AXIS))

    def put(leaf):
        leaf = jnp.asarray(leaf)
        return jax.device_put(jnp.broadcast_to(leaf[None], (len(devices),) + leaf.shape), sharding)

    return jax.tree.map(put, tree)


def ensure_brax_compat() -> None:
    """Define `jax.device_put_replicated` if this jax has none (call before brax's trainers)."""
    if not hasattr(jax, "device_put_replicated"):
        jax.device_put_replicated = device_put_replicated
