"""Test helpers for System-1 params."""

from __future__ import annotations

import jax


def perturb(params, seed: int = 1, scale: float = 0.05):
    """Init params plus Gaussian noise of `scale`, so that zero-initialised gates and outputs
    are live and every path through the network shows in its output."""
    leaves, treedef = jax.tree_util.tree_flatten(params)
    keys = jax.random.split(jax.random.key(seed), len(leaves))
    return jax.tree_util.tree_unflatten(treedef, [
        leaf + scale * jax.random.normal(k, leaf.shape, leaf.dtype)
        for leaf, k in zip(leaves, keys, strict=True)])
