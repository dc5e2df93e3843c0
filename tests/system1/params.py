"""Test helpers for System-1 params."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from psi0_jax.system1.mmdit import MMDiT


def perturb(params, seed: int = 1, scale: float = 0.05):
    """Init params plus Gaussian noise of `scale`, so that zero-initialised gates and outputs
    are live and every path through the network shows in its output."""
    leaves, treedef = jax.tree_util.tree_flatten(params)
    keys = jax.random.split(jax.random.key(seed), len(leaves))
    return jax.tree_util.tree_unflatten(treedef, [
        leaf + scale * jax.random.normal(k, leaf.shape, leaf.dtype)
        for leaf, k in zip(leaves, keys, strict=True)])


def assert_remat_keeps_the_gradients(weights, config, inputs) -> None:
    """The MM-DiT's gradients of a squared-output loss with `config.remat` on equal those with
    it off, and are finite."""
    def loss(p, model_config):
        return jnp.mean(MMDiT(model_config).apply({"params": p}, **inputs) ** 2)

    grads = jax.jit(jax.grad(loss), static_argnums=1)
    plain = grads(weights, dataclasses.replace(config, remat=False))
    remat = grads(weights, dataclasses.replace(config, remat=True))
    for a, b in zip(jax.tree_util.tree_leaves(plain), jax.tree_util.tree_leaves(remat),
                    strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
    assert all(np.isfinite(g).all() for g in jax.tree_util.tree_leaves(plain))
