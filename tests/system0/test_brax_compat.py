"""The `jax.device_put_replicated` stand-in brax's training loops need on newer jax."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psi0_jax.system0 import brax_compat


def _tree():
    return {
        "w": jnp.arange(6.0).reshape(2, 3),
        "b": np.zeros(3, np.float32),
        "count": jnp.asarray(7, jnp.int32),
        "nested": (jnp.ones(()), 2.5),  # a Python float leaf too
    }


def test_replicates_onto_one_device_with_a_leading_device_axis():
    devices = jax.local_devices()[:1]
    tree = _tree()
    out = brax_compat.device_put_replicated(tree, devices)

    assert jax.tree.structure(out) == jax.tree.structure(tree)
    for before, after in zip(jax.tree.leaves(tree), jax.tree.leaves(out), strict=True):
        before = np.asarray(before)
        assert after.shape == (1,) + before.shape
        assert after.dtype == jnp.asarray(before).dtype
        np.testing.assert_array_equal(np.asarray(after)[0], before)
        assert after.devices() == set(devices)
        # brax reads results back as `addressable_shards[0].data.squeeze(0)`.
        shard = after.addressable_shards[0].data
        assert shard.shape == (1,) + before.shape
        np.testing.assert_array_equal(np.asarray(shard.squeeze(0)), before)


def test_output_feeds_a_pmap_over_the_leading_axis():
    devices = jax.local_devices()[:1]
    out = brax_compat.device_put_replicated({"x": jnp.arange(3.0)}, devices)
    total = jax.pmap(lambda t: jax.lax.psum(jnp.sum(t["x"]), "i"), axis_name="i")(out)
    np.testing.assert_allclose(np.asarray(total), [3.0])


def test_rejects_an_empty_device_list():
    with pytest.raises(ValueError, match="at least one device"):
        brax_compat.device_put_replicated({"x": jnp.zeros(2)}, [])


def test_ensure_defines_it_only_where_missing(monkeypatch):
    # Recorded first, so teardown restores jax exactly as it was (attribute absent or not).
    monkeypatch.setattr(jax, "device_put_replicated", None, raising=False)
    monkeypatch.delattr(jax, "device_put_replicated")
    brax_compat.ensure_brax_compat()
    assert jax.device_put_replicated is brax_compat.device_put_replicated

    def existing(tree, devices):
        return tree

    monkeypatch.setattr(jax, "device_put_replicated", existing, raising=False)
    brax_compat.ensure_brax_compat()
    assert jax.device_put_replicated is existing


def test_layout_matches_what_pmap_returns():
    # brax feeds pmap's outputs back into the same pmapped function; if the first input were
    # laid out differently, that second call would compile the whole program again.
    devices = jax.local_devices()[:1]
    state = brax_compat.device_put_replicated({"x": jnp.arange(3.0), "n": jnp.int32(0)}, devices)
    stepped = jax.pmap(lambda s: jax.tree.map(lambda v: v + 1, s), axis_name="i")(state)
    for before, after in zip(jax.tree.leaves(state), jax.tree.leaves(stepped), strict=True):
        assert before.sharding == after.sharding
