"""Domain randomisation of the G1 model: one pure function, vmapped over worlds.

`randomize(model, rng)` follows brax's `randomization_fn(sys, rng) -> (sys_batch, in_axes)`
contract, so brax's `wrappers.training.wrap(..., randomization_fn=...)` and brax's PPO take it
as is. Per-step randomisation (pushes, observation noise, action latency) lives in the env.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jaxtyping import Array, Key
from mujoco import mjx

from psi0_jax.configs.envs import RandomizationConfig
from psi0_jax.envs.g1 import constants as c

RANDOMIZED_FIELDS = ("pair_friction", "body_mass", "body_inertia", "actuator_gainprm",
                     "actuator_biasprm")
# The RandomizationConfig fields `randomize` reads: models drawn under other values of these
# are other worlds (the rest of that config acts per step, in the env).
CONFIG_FIELDS = ("friction", "mass_scale", "torso_added_mass", "kp_scale", "kd_scale")


def _floor_pairs(model: mjx.Model) -> np.ndarray:
    floor = mjx.name2id(model, mujoco.mjtObj.mjOBJ_GEOM, c.FLOOR_GEOM)
    if floor < 0:
        raise KeyError(f"model has no geom named {c.FLOOR_GEOM!r}")
    geom1, geom2 = np.asarray(model.pair_geom1), np.asarray(model.pair_geom2)
    pairs = np.flatnonzero((geom1 == floor) | (geom2 == floor))
    if pairs.size == 0:
        raise ValueError("model has no contact pair with the floor to randomise")
    return pairs


def randomize(
    model: mjx.Model | mujoco.MjModel,
    rng: Key[Array, " worlds"],
    config: RandomizationConfig | None = None,
) -> tuple[mjx.Model, mjx.Model]:
    """One randomised model per key in `rng` (shape [worlds] of keys, or [worlds, 2] raw).

    Randomises the foot-floor friction (one value per world, both feet), each body's mass with
    its inertia (so radii of gyration stay put), an extra payload on the torso, and each
    actuator's kp and kd. Returns (model with a leading worlds axis on those fields, in_axes:
    a model-shaped tree with 0 on the randomised fields and None elsewhere).
    """
    config = RandomizationConfig() if config is None else config
    if isinstance(model, mujoco.MjModel):
        model = mjx.put_model(model)
    pairs = _floor_pairs(model)
    torso = mjx.name2id(model, mujoco.mjtObj.mjOBJ_BODY, c.TORSO_BODY)
    nbody, nu = model.body_mass.shape[0], model.actuator_gainprm.shape[0]

    @jax.vmap
    def one_world(key):
        k_friction, k_mass, k_payload, k_kp, k_kd = jax.random.split(key, 5)
        friction = jax.random.uniform(k_friction, (), minval=config.friction[0],
                                      maxval=config.friction[1])
        # Pair friction overrides the geoms' in MuJoCo; slide and the tangential twin change.
        pair_friction = model.pair_friction.at[pairs, 0].set(friction).at[pairs, 1].set(friction)
        scale = jax.random.uniform(k_mass, (nbody,), minval=config.mass_scale[0],
                                   maxval=config.mass_scale[1])
        scale = scale.at[0].set(1.0)  # the world body has no mass to scale
        payload = jax.random.uniform(k_payload, (), minval=config.torso_added_mass[0],
                                     maxval=config.torso_added_mass[1])
        body_mass = (model.body_mass * scale).at[torso].add(payload)
        body_mass = jnp.maximum(body_mass, 0.0)
        body_inertia = model.body_inertia * scale[:, None]
        kp = jax.random.uniform(k_kp, (nu,), minval=config.kp_scale[0], maxval=config.kp_scale[1])
        kd = jax.random.uniform(k_kd, (nu,), minval=config.kd_scale[0], maxval=config.kd_scale[1])
        gainprm = model.actuator_gainprm.at[:, 0].multiply(kp)
        biasprm = model.actuator_biasprm.at[:, 1].multiply(kp).at[:, 2].multiply(kd)
        return pair_friction, body_mass, body_inertia, gainprm, biasprm

    rng = jnp.asarray(rng)
    values = one_world(rng)
    model_batch = model.tree_replace(dict(zip(RANDOMIZED_FIELDS, values, strict=True)))
    in_axes = jax.tree.map(lambda _: None, model)
    in_axes = in_axes.tree_replace({field: 0 for field in RANDOMIZED_FIELDS})
    return model_batch, in_axes


def make_randomization_fn(config: RandomizationConfig):
    """`randomize` bound to a config, in the `fn(sys, rng=keys)` form brax's wrap and PPO call."""
    return functools.partial(randomize, config=config)
