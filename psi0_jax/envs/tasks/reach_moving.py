"""Reach and touch a target that moves: the reach task with its target on a smooth seeded path.

A static target forgives a policy that acts on old observations: wherever the arm was sent a
few steps ago is still the right place. Here the target travels along a circle in the robot's
frontal plane, or oscillates along a line (`MovingReachTaskConfig.target_path`), so an action
planned on an observation d control steps old aims where the target was d steps ago. The
delay sweep (`pipeline.delay_sweep`) measures what that costs each chunk executor.

Each episode draws, beside the static task's hand, instruction and arm noise (from the same
keys, so the two tasks share them), a path centre inside the reach box shrunk by the path's
radius, the path's axes and its starting phase. At control step n the target is at

    centre + cos(phase + w n dt) axis_a + sin(phase + w n dt) axis_b,

w = 2 pi / `path_period_s` (axis_b = 0 for "oscillate"). Before the physics of each step the
target (its mocap body and info["target_world"]) moves to where it is at the end of that step,
so the predicate, the distance, the reward and the observation after the step all read the
target's current position, and the scripted expert, which reads info["target_world"], chases
it. The observation and the scene token carry the position only, as the static task's do, so a
System-1 trained on either task reads the other.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
from jaxtyping import Array, Float, Int, Key

from psi0_jax.configs.tasks import MovingReachTaskConfig
from psi0_jax.envs.base import State
from psi0_jax.envs.g1.interface import rotation_z
from psi0_jax.envs.tasks.common import LowerBodyPolicy, checked_config
from psi0_jax.envs.tasks.reach import ReachTask

# Heading-frame axes the circle turns in (the reach box's columns: forward, outward, height).
_OUTWARD, _HEIGHT = 1, 2
PATH_INFO_KEYS = ("target_centre", "target_axes", "target_phase")


def target_on_path(centre: Float[Array, "*b 3"], axes: Float[Array, "*b 2 3"],
                   phase: Float[Array, "*b"], angular_rate: float, time_s: Float[Array, "*b"]
                   ) -> Float[Array, "*b 3"]:
    """The target at `time_s` into the episode on the path (centre, axes, phase); pure."""
    angle = (phase + angular_rate * time_s)[..., None]
    return centre + jnp.cos(angle) * axes[..., 0, :] + jnp.sin(angle) * axes[..., 1, :]


def draw_path(key: Key[Array, ""], config: MovingReachTaskConfig, box: Float[Array, "2 3"]
              ) -> tuple[Float[Array, "3"], Float[Array, "2 3"], Float[Array, ""]]:
    """A path in the heading frame with the outward axis as +y: (centre, axes [2, 3], phase).

    The centre is drawn from `box` (rows low, high) shrunk by the radius on every axis the
    path moves along, so every point of the path lies in `box`.
    """
    k_centre, k_phase, k_turn, k_direction = jax.random.split(key, 4)
    radius = config.path_radius
    if config.target_path == "circle":
        moves = jnp.zeros(3).at[_OUTWARD].set(1.0).at[_HEIGHT].set(1.0)
        turn = jnp.where(jax.random.bernoulli(k_turn), 1.0, -1.0)
        axes = jnp.zeros((2, 3)).at[0, _OUTWARD].set(radius).at[1, _HEIGHT].set(turn * radius)
    else:
        moves = jnp.ones(3)
        direction = jax.random.normal(k_direction, (3,))
        direction = direction / jnp.maximum(jnp.linalg.norm(direction), 1e-6)
        axes = jnp.stack([radius * direction, jnp.zeros(3)])
    centre = jax.random.uniform(k_centre, (3,), minval=box[0] + radius * moves,
                                maxval=box[1] - radius * moves)
    phase = jax.random.uniform(k_phase, (), minval=0.0, maxval=2.0 * math.pi)
    return centre, axes, phase


class MovingReachTask(ReachTask):
    """`ReachTask` whose target moves along a seeded path (module doc)."""

    def __init__(self, config: MovingReachTaskConfig | None = None,
                 lower_body_policy: LowerBodyPolicy | None = None,
                 mj_model: mujoco.MjModel | None = None):
        config = checked_config(config, MovingReachTaskConfig, "MovingReachTask")
        super().__init__(config, lower_body_policy, mj_model)

    def _draw_target(self, key: Key[Array, ""], hand: Int[Array, ""], yaw: Float[Array, ""],
                     pelvis: Float[Array, "3"]) -> tuple[Float[Array, "3"], dict[str, Array]]:
        centre, axes, phase = draw_path(key, self.config, self._target_box)
        turn = rotation_z(yaw)
        centre = pelvis + turn @ self._mirror(centre, hand)
        axes = jax.vmap(lambda axis: turn @ self._mirror(axis, hand))(axes)
        info = {"target_centre": centre, "target_axes": axes,
                "target_phase": phase.astype(jnp.float32)}
        return self.target_at(info, jnp.zeros((), jnp.int32)), info

    def target_at(self, info: dict[str, Array], step: Int[Array, "*b"]) -> Float[Array, "*b 3"]:
        """Where the episode's target is at control step `step` (world frame)."""
        time_s = jnp.asarray(step, jnp.float32) * jnp.float32(self.config.robot.ctrl_dt)
        return target_on_path(info["target_centre"], info["target_axes"], info["target_phase"],
                              self.config.path_angular_rate, time_s)

    def advance_target(self, state: State) -> State:
        """The state with its target (mocap and info["target_world"]) where it will be at the
        end of the coming control step."""
        info = state.info
        target = self.target_at(info, info["step"] + 1)
        data = state.pipeline_state
        data = data.replace(mocap_pos=data.mocap_pos.at[self._target_mocap].set(target))
        return state.replace(pipeline_state=data, info={**info, "target_world": target})

    def step(self, state: State, action: Float[Array, "36"]) -> State:
        return super().step(self.advance_target(state), action)
