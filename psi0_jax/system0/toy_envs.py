"""Small pure-JAX environments in the brax `Env` API, for tests and quick PPO checks.

`PointMassReach`: a 2-D point mass pushed by a bounded force must reach a random goal and stay
there, while a constant "wind" force (random per episode) pushes it off. The actor sees the goal
offset and its velocity; the wind is privileged (critic-only), which exercises the asymmetric
actor-critic the way System-0's pushes and contact forces will. Leaving the arena terminates the
episode (a true termination, as opposed to the wrapper's time-limit truncation), so both kinds of
episode end can appear. A step is a handful of flops, and PPO (`PPO_CONFIGS["point_mass"]`)
solves it within about 40k env steps, under ten seconds on CPU including compilation.

`WorldParameterPointMass` gives it a brax-style `sys` (its force scale), which
`randomize_max_accel` randomises per world, so per-world model randomisation can be tested at
the cost of a point mass.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
from brax.envs.base import Env, State
from jaxtyping import Array, Float


@flax.struct.dataclass
class PointMassState:
    """Physical state of one world (brax's `pipeline_state` slot)."""

    pos: Float[Array, "2"]
    vel: Float[Array, "2"]
    goal: Float[Array, "2"]
    wind: Float[Array, "2"]  # constant force for the whole episode; the actor never sees it


class PointMassReach(Env):
    """Reach-and-hold with a hidden disturbance. Reward per step, each term logged as
    `reward/<name>`: proximity exp(-dist / proximity_scale) in (0, 1], minus a small control cost.
    """

    def __init__(
        self,
        dt: float = 0.05,  # seconds per env step
        max_accel: float = 4.0,  # acceleration at |action| = 1
        damping: float = 1.0,  # linear drag, so velocities stay bounded
        wind_scale: float = 0.5,  # wind acceleration is uniform in [-wind_scale, wind_scale]^2
        start_range: float = 1.0,  # start and goal are uniform in [-start_range, start_range]^2
        arena: float = 2.0,  # |pos| beyond this on either axis terminates the episode
        proximity_scale: float = 0.5,  # distance at which the proximity reward falls to 1/e
        control_cost: float = 0.01,  # weight of |action|^2
        dict_obs: bool = True,  # {"state", "privileged_state"} if True, else the state array
    ):
        self.dt = dt
        self.max_accel = max_accel
        self.damping = damping
        self.wind_scale = wind_scale
        self.start_range = start_range
        self.arena = arena
        self.proximity_scale = proximity_scale
        self.control_cost = control_cost
        self.dict_obs = dict_obs

    # --- brax Env API ------------------------------------------------------------------------
    def reset(self, rng: Array) -> State:
        pos_rng, goal_rng, wind_rng = jax.random.split(rng, 3)
        r = self.start_range
        physics = PointMassState(
            pos=jax.random.uniform(pos_rng, (2,), minval=-r, maxval=r),
            vel=jnp.zeros(2),
            goal=jax.random.uniform(goal_rng, (2,), minval=-r, maxval=r),
            wind=jax.random.uniform(wind_rng, (2,), minval=-self.wind_scale,
                                    maxval=self.wind_scale),
        )
        zero = jnp.zeros(())
        metrics = {"reward/proximity": zero, "reward/control": zero, "distance": zero}
        return State(pipeline_state=physics, obs=self._obs(physics), reward=zero, done=zero,
                     metrics=metrics)

    def step(self, state: State, action: Float[Array, "2"]) -> State:
        p: PointMassState = state.pipeline_state
        action = jnp.clip(action, -1.0, 1.0)
        accel = self.max_accel * action + p.wind - self.damping * p.vel
        vel = p.vel + self.dt * accel
        pos = p.pos + self.dt * vel  # semi-implicit Euler: the new velocity moves the point
        physics = p.replace(pos=pos, vel=vel)

        distance = jnp.linalg.norm(pos - p.goal)
        terms = {
            "proximity": jnp.exp(-distance / self.proximity_scale),
            "control": -self.control_cost * jnp.sum(action**2),
        }
        reward = sum(terms.values())
        # Rewards are positive while inside, so leaving early forfeits them: no exit exploit.
        out_of_arena = jnp.any(jnp.abs(pos) > self.arena)
        metrics = {f"reward/{name}": value for name, value in terms.items()}
        metrics["distance"] = distance
        return state.replace(pipeline_state=physics, obs=self._obs(physics), reward=reward,
                             done=out_of_arena.astype(jnp.float32), metrics=metrics)

    @property
    def observation_size(self) -> int | dict[str, tuple[int, ...]]:
        if self.dict_obs:
            return {"state": (4,), "privileged_state": (6,)}
        return 4

    @property
    def action_size(self) -> int:
        return 2

    @property
    def backend(self) -> str:
        return "jax"

    # --- helpers -----------------------------------------------------------------------------
    def _obs(self, p: PointMassState):
        # Goal offset rather than absolute positions: the task is translation invariant, and
        # saying so in the input makes it learnable with a tiny network.
        state = jnp.concatenate([p.goal - p.pos, p.vel])
        if not self.dict_obs:
            return state
        return {"state": state, "privileged_state": jnp.concatenate([state, p.wind])}


class WorldParameterPointMass(PointMassReach):
    """The point mass with a brax-style `sys` (`{"max_accel": ...}`) that its step reads, so a
    domain-randomisation wrapper can give every world its own force scale. Its critic observes
    that scale, as the G1's critic observes its world's friction, masses and gains: the
    observations show which model a reset or step ran in."""

    def __init__(self):
        super().__init__()
        self.sys = {"max_accel": jnp.asarray(self.max_accel)}

    def step(self, state: State, action: Float[Array, "2"]) -> State:
        return super().step(state, action * self.sys["max_accel"] / self.max_accel)

    def _obs(self, p: PointMassState):
        obs = super()._obs(p)
        scale = self.sys["max_accel"][None]
        return {**obs, "privileged_state": jnp.concatenate([obs["privileged_state"], scale])}


def randomize_max_accel(sys: dict[str, Array], rng: Array) -> tuple[dict[str, Array], dict]:
    """brax's `randomization_fn` contract: a force scale in [0.5, 1.5) per key in `rng`."""
    scale = jax.vmap(lambda key: jax.random.uniform(key, (), minval=0.5, maxval=1.5))(rng)
    return {"max_accel": sys["max_accel"] * scale}, {"max_accel": 0}
