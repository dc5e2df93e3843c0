"""A stateless MJX environment that speaks brax's `Env`/`State` interface.

brax's `wrappers.training.wrap` (vmap, domain-randomisation vmap, episode length, auto-reset)
and brax's PPO drive it unchanged: the physics model lives in `self.sys` (an `mjx.Model`),
which brax's domain-randomisation wrapper swaps for one world's model while tracing, and the
physics state is an `mjx.Data` in `State.pipeline_state`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
from brax.envs import base as brax_base
from jaxtyping import Array, Bool, Float
from mujoco import mjx

State = brax_base.State


class MjxEnv(brax_base.Env):
    """Holds the model, steps the physics n substeps per control step, checks for blow-ups."""

    def __init__(self, mj_model: mujoco.MjModel, n_substeps: int):
        self.mj_model = mj_model
        self.sys: mjx.Model = mjx.put_model(mj_model)
        self._n_substeps = int(n_substeps)

    @property
    def dt(self) -> float:
        """Seconds per control step."""
        return float(self.mj_model.opt.timestep) * self._n_substeps

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def observation_size(self) -> int | dict[str, tuple[int, ...]]:
        # Trace reset abstractly rather than run it: no compile, no physics.
        obs = jax.eval_shape(self.reset, jax.random.PRNGKey(0)).obs
        if isinstance(obs, dict):
            return {key: tuple(value.shape) for key, value in obs.items()}
        return obs.shape[-1]

    def physics_step(self, data: mjx.Data, ctrl: Float[Array, " nu"]) -> mjx.Data:
        """Hold `ctrl` for n_substeps physics steps (a zero-order hold at the control rate)."""
        data = data.replace(ctrl=ctrl)

        def substep(d, _):
            return mjx.step(self.sys, d), None

        return jax.lax.scan(substep, data, None, length=self._n_substeps)[0]


def physics_is_healthy(data: mjx.Data, max_joint_velocity: float) -> Bool[Array, ""]:
    """False once the state holds NaN/inf or a joint spins faster than any real robot can:
    the sign of a diverged integration, which must never reach the learner."""
    finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
    bounded = jnp.all(jnp.abs(jnp.nan_to_num(data.qvel)) < max_joint_velocity)
    return finite & bounded


def tree_where(condition: Bool[Array, ""], if_true, if_false):
    """Pick one of two pytrees of the same structure, leaf by leaf."""
    return jax.tree.map(lambda a, b: jnp.where(condition, a, b), if_true, if_false)
