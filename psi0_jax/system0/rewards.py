"""Pure reward terms of System-0's locomotion task.

Each term takes plain arrays (no physics state), so a test can check it against a number worked
out by hand. Leading dims are free: every function reduces only its last axis. The env
multiplies each term by its config scale, sums them, and logs each product as reward/<name>.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from psi0_jax.envs.g1.interface import wrap_angle

REWARD_NAMES = (
    "tracking_lin_vel",
    "tracking_yaw_rate",
    "base_height",
    "torso_orientation",
    "feet_air_time",
    "feet_phase",
    "feet_slip",
    "self_collision",
    "stand_still",
    "hip_deviation",
    "feet_clearance",
    "upright",
    "torque",
    "action_rate",
    "joint_limit",
    "termination",
)


def tracking_lin_vel(command_xy: Float[Array, "*b 2"], velocity_xy: Float[Array, "*b 2"],
                     sigma: float) -> Float[Array, "*b"]:
    """exp(-|v_cmd - v|^2 / sigma): 1 at perfect tracking, smooth and bounded everywhere."""
    return jnp.exp(-jnp.sum(jnp.square(command_xy - velocity_xy), axis=-1) / sigma)


def tracking_yaw_rate(command: Float[Array, "*b"], yaw_rate: Float[Array, "*b"],
                      sigma: float) -> Float[Array, "*b"]:
    return jnp.exp(-jnp.square(command - yaw_rate) / sigma)


def tracking_base_height(command: Float[Array, "*b"], height: Float[Array, "*b"],
                         sigma: float) -> Float[Array, "*b"]:
    return jnp.exp(-jnp.square(command - height) / sigma)


def tracking_torso_orientation(command_rpy: Float[Array, "*b 3"], torso_rpy: Float[Array, "*b 3"],
                               sigma: float) -> Float[Array, "*b"]:
    """exp(-|wrap(rpy_cmd - rpy)|^2 / sigma); angles wrap so +pi and -pi agree."""
    error = wrap_angle(command_rpy - torso_rpy)
    return jnp.exp(-jnp.sum(jnp.square(error), axis=-1) / sigma)


def update_air_time(
    air_time: Float[Array, "*b feet"],
    contact: Float[Array, "*b feet"],
    last_contact: Float[Array, "*b feet"],
    dt: float,
) -> tuple[Float[Array, "*b feet"], Float[Array, "*b feet"], Float[Array, "*b feet"]]:
    """Advance each foot's airborne clock by one control step.

    A contact counts if seen now or last step (contact readings flicker at touchdown). Returns
    (new air time, first-contact mask, the air time each foot had at touchdown).
    """
    touching = jnp.maximum(contact, last_contact)
    elapsed = air_time + dt
    first_contact = touching * (air_time > 0)
    return elapsed * (1.0 - touching), first_contact, elapsed * first_contact


def feet_air_time(air_time_at_touchdown: Float[Array, "*b feet"],
                  first_contact: Float[Array, "*b feet"], window: tuple[float, float],
                  moving: Float[Array, "*b"]) -> Float[Array, "*b"]:
    """sum over touchdowns of clip(air time - low, max=high - low): a step shorter than `low`
    costs, one inside the window pays more the longer it is, and nothing pays beyond `high`
    (an unclipped term would reward hopping). Off when the command asks to stand."""
    low, high = window
    per_foot = jnp.minimum(air_time_at_touchdown - low, high - low) * first_contact
    return jnp.sum(per_foot, axis=-1) * moving


def feet_phase(foot_height: Float[Array, "*b feet"], target_height: Float[Array, "*b feet"],
               sigma: float) -> Float[Array, "*b"]:
    """exp(-sum (z - z_clock)^2 / sigma): each foot's height follows the gait clock's swing
    profile (and stays down while the clock stands)."""
    return jnp.exp(-jnp.sum(jnp.square(foot_height - target_height), axis=-1) / sigma)


def feet_slip(contact: Float[Array, "*b feet"], foot_velocity_xy: Float[Array, "*b feet 2"]
              ) -> Float[Array, "*b"]:
    """sum over feet in contact of |v_xy|^2: a planted foot should not slide."""
    return jnp.sum(contact * jnp.sum(jnp.square(foot_velocity_xy), axis=-1), axis=-1)


def self_collision(pairs_in_contact: Float[Array, "*b pairs"]) -> Float[Array, "*b"]:
    """How many of the leg self-collision pairs touch (0/1 each)."""
    return jnp.sum(pairs_in_contact, axis=-1)


def stand_still(joint_pos: Float[Array, "*b n"], reference: Float[Array, "*b n"],
                moving: Float[Array, "*b"]) -> Float[Array, "*b"]:
    """sum |q - q_ref| while the command asks to stand: stand in the reference pose rather
    than fidget (0 while moving)."""
    return jnp.sum(jnp.abs(joint_pos - reference), axis=-1) * (1.0 - moving)


def hip_deviation(hip_roll: Float[Array, "*b 2"], hip_yaw: Float[Array, "*b 2"],
                  reference_roll: Float[Array, "*b 2"], reference_yaw: Float[Array, "*b 2"],
                  lateral: Float[Array, "*b"]) -> Float[Array, "*b"]:
    """sum |q - q_ref| of both hips' yaw, and roll unless the command steps sideways (`lateral`
    1): a gait that twists the pelvis about its hips swings the yaw rate it is asked to track,
    and sideways steps need the roll."""
    yaw = jnp.sum(jnp.abs(hip_yaw - reference_yaw), axis=-1)
    roll = jnp.sum(jnp.abs(hip_roll - reference_roll), axis=-1)
    return yaw + roll * (1.0 - lateral)


def feet_clearance(foot_height: Float[Array, "*b feet"], foot_speed_xy: Float[Array, "*b feet"],
                   target: float) -> Float[Array, "*b"]:
    """sum of (z - target)^2 * |v_xy|: a foot moving sideways should be lifted to the target;
    a planted foot (no speed) costs nothing."""
    return jnp.sum(jnp.square(foot_height - target) * foot_speed_xy, axis=-1)


def upright(gravity_body: Float[Array, "*b 3"]) -> Float[Array, "*b"]:
    """|g_xy|^2 of the unit gravity vector in the pelvis frame: 0 upright, 1 lying flat."""
    return jnp.sum(jnp.square(gravity_body[..., :2]), axis=-1)


def torque(actuator_force: Float[Array, "*b n"]) -> Float[Array, "*b"]:
    return jnp.sum(jnp.square(actuator_force), axis=-1)


def action_rate(action: Float[Array, "*b n"], last_action: Float[Array, "*b n"]) -> Float[Array, "*b"]:
    return jnp.sum(jnp.square(action - last_action), axis=-1)


def joint_limit(qpos: Float[Array, "*b n"], lower: Float[Array, " n"], upper: Float[Array, " n"],
                soft_factor: float) -> Float[Array, "*b"]:
    """Radians beyond the soft limits, which span `soft_factor` of each range about its middle."""
    middle = 0.5 * (lower + upper)
    half = 0.5 * (upper - lower) * soft_factor
    below = jnp.maximum(middle - half - qpos, 0.0)
    above = jnp.maximum(qpos - (middle + half), 0.0)
    return jnp.sum(below + above, axis=-1)


def termination(fell: Float[Array, "*b"]) -> Float[Array, "*b"]:
    """1 on the step the robot falls (time-outs are not falls and do not pay)."""
    return fell.astype(jnp.float32)
