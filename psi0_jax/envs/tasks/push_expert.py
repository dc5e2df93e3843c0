"""A scripted whole-body expert for `PushTask`: walk to the stand-off pose, then push the box
onto the spot with one palm. A pure function of the task state, jittable and vmappable, so
`expert.record_demonstrations` records it like the reach expert.

Per 30 Hz control step:
- walk phase (the base is farther than `standoff_tolerance` / `standoff_yaw_tolerance` from the
  stand-off pose in state.info["standoff"], and the arm is not yet working): the 8 commands
  carry a proportional velocity toward the stand-off pose in the heading frame (vx, vy, yaw
  rate, clipped to System-0's ranges) and its heading as target yaw; the arms hold their
  default pose. A trained System-0 walks the robot there; the scripted stance ignores the
  commands, which is why the push tests start at the stand-off pose (`start_at_standoff`).
- push phase: the commands ask to stand still facing the table; the pushing arm's reference
  pose moves by the reach expert's damped-least-squares IK (`arm_ik.ArmIK`, on the reference,
  with gravity compensation), steering the palm centre. Its waypoint is chosen from where the
  reference palm is relative to the box (`palm_waypoint`), so no phase needs to be stored:
  the corner point (behind the box, on the robot's side of it, reached without sweeping
  through the box from the hanging arm), then the point behind the box in line with the push,
  then along the push direction (box start to spot) with the reference `push_lead` ahead of
  contact and moved across onto the spot's line (the palm's friction drags a box that drifted
  sideways back), until the box is `stop_tolerance` short of the spot; then the palm backs
  off in line. A secondary IK task in the position's null space turns the palm capsule's axis
  across the push, so the palm meets the face along its length: touching with one end of the
  capsule, a few centimetres off the face centre, turns the box, which then walks sideways.
  The reference rides in the previous action (state.info["last_action"]), as for reach.
  Once the reference palm is within `engage_radius` of the box the arm keeps working even if
  the base sways past the walk tolerances (no flicking back to walking mid-push).
- the pushing hand closes to a loose fist, so the rigid palm, not the soft fingers (kp 2),
  meets the box; the other arm and hand hold their defaults.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from psi0_jax.configs.base import check
from psi0_jax.configs.tasks import PushExpertConfig
from psi0_jax.data.layouts import G1_36
from psi0_jax.envs.base import State
from psi0_jax.envs.g1.interface import COMMANDS, rotation_z, wrap_angle
from psi0_jax.envs.tasks.arm_ik import ArmIK, ExpertPolicy, curl_pose, g1_36_action
from psi0_jax.envs.tasks.push import PushTask


def walk_velocity(pelvis_xy: Float[Array, "2"], yaw: Float[Array, ""],
                  standoff: Float[Array, "3"], config: PushExpertConfig) -> Float[Array, "3"]:
    """(vx, vy, yaw rate) commands toward the stand-off pose (x, y, yaw; world): the position
    error in the heading frame and the wrapped heading error, each times its gain, clipped."""
    error = rotation_z(yaw)[:2, :2].T @ (standoff[:2] - pelvis_xy)
    yaw_error = wrap_angle(standoff[2] - yaw)
    return jnp.stack([
        jnp.clip(config.walk_position_gain * error[0], -config.max_forward_speed,
                 config.max_forward_speed),
        jnp.clip(config.walk_position_gain * error[1], -config.max_lateral_speed,
                 config.max_lateral_speed),
        jnp.clip(config.walk_yaw_gain * yaw_error, -config.max_yaw_rate, config.max_yaw_rate),
    ])


def standoff_reached(pelvis_xy: Float[Array, "2"], yaw: Float[Array, ""],
                     standoff: Float[Array, "3"], config: PushExpertConfig) -> Bool[Array, ""]:
    return ((jnp.linalg.norm(standoff[:2] - pelvis_xy) < config.standoff_tolerance)
            & (jnp.abs(wrap_angle(standoff[2] - yaw)) < config.standoff_yaw_tolerance))


def palm_waypoint(palm: Float[Array, "3"], box: Float[Array, "3"], spot: Float[Array, "3"],
                  push_direction: Float[Array, "3"], toward_robot: Float[Array, "3"],
                  contact: float, config: PushExpertConfig
                  ) -> tuple[Float[Array, "3"], Bool[Array, ""]]:
    """Where the palm reference goes next, and whether that is the push itself.

    palm: the reference palm centre; box: the box centre; spot: the spot (world).
    push_direction, toward_robot: horizontal unit vectors, along the push and across it toward
    the robot. contact: palm centre to box centre when the palm touches the rear face (box
    half size + palm collider radius). Coordinates are taken from the box centre: s along the
    push (the rear face is at s = -half size), w toward the robot, and height.

    While pushing, the palm also moves across the push onto the spot's line (by at most
    `max_line_correction` from the box centre): the palm lies flat along the face, so the box
    does not turn, and the palm's friction drags a box that drifted sideways back into line.
    """
    relative = palm - box
    s = relative @ push_direction
    w = relative @ toward_robot
    rise = relative[2]
    remaining = (spot - box)[:2] @ push_direction[:2]  # signed: negative once past the spot
    off_line = jnp.clip((spot - box)[:2] @ toward_robot[:2], -config.max_line_correction,
                        config.max_line_correction)
    standoff = contact + config.approach_clearance
    behind = box - standoff * push_direction
    corner = behind + (standoff + config.corner_clearance) * toward_robot
    pushed = (box + (jnp.clip(remaining, 0.0, config.push_lead) - contact) * push_direction
              + off_line * toward_robot)
    is_behind = s <= -standoff + config.line_tolerance
    # The push starts only squarely behind the face centre; once under way, the line
    # correction stays within the line slack.
    slack = jnp.where(is_behind, config.start_tolerance, config.line_tolerance)
    in_line = (s < 0.0) & (jnp.abs(w) < slack) & (jnp.abs(rise) < config.line_tolerance)
    arrived = remaining <= config.stop_tolerance
    target = jnp.where(in_line, jnp.where(arrived, behind, pushed),
                       jnp.where(is_behind, behind, corner))
    return target, in_line & ~arrived


def make_push_expert(task: PushTask, config: PushExpertConfig | None = None) -> ExpertPolicy:
    """`expert_action(state) -> g1_36 action` for `task`: pure, jittable, vmappable."""
    config = PushExpertConfig() if config is None else config
    config.validate()
    contact = task.config.box_half_size + task.config.robot.palm_collider_radius
    check(config.push_lead < contact, "expert.push_lead",
          f"must be below box half size + palm radius = {contact:.3f} m, or the push "
          "reference would pass the box centre")
    ik = ArmIK(task, task.palm_sites, config.ik_damping, config.gravity_compensation)
    palm_geoms = jnp.asarray(task.palm_geoms)
    fist = jnp.asarray(curl_pose(task, config.fist_curl))  # [2, 7]
    height = task.default_height if config.nominal_height is None else config.nominal_height
    velocity_slot = COMMANDS.slice("base_velocity")

    def expert_action(state: State) -> Float[Array, "36"]:
        data, info = state.pipeline_state, state.info
        hand, standoff = info["hand"], info["standoff"]
        offset = ik.gravity_offset(data)  # [2, 7]
        reference = ik.last_reference(state, hand, offset)
        posed, palm = ik.pose(data, hand, reference)

        # The push frame: from the box's start to the spot, and across the table toward the
        # robot (the stand-off pose faces the table).
        box, spot = task.box_pos(data), info["target_world"]
        along = (spot - info["box_start"]).at[2].set(0.0)
        push_direction = along / jnp.maximum(jnp.linalg.norm(along), 1e-6)
        toward_robot = -jnp.stack([jnp.cos(standoff[2]), jnp.sin(standoff[2]), 0.0])
        target, pushing = palm_waypoint(palm, box, spot, push_direction, toward_robot, contact,
                                        config)
        step = jnp.where(pushing, config.push_step, config.approach_step)
        # The palm capsule lies along the face it pushes (its axis across the push): touching
        # along its length, not with one end, the push does not turn the box.
        axis = posed.geom_xmat[palm_geoms[hand]][:, 2]
        pushed_reference = ik.step(posed, palm, hand, reference, target, config.ik_gain, step,
                                   (axis, push_direction, config.palm_axis_damping))

        yaw = state.obs["state"][G1_36.slice("target_yaw")][0]
        pelvis_xy = task.pelvis_pos(data)[:2]
        engaged = jnp.linalg.norm(palm - box) < config.engage_radius
        walking = ~standoff_reached(pelvis_xy, yaw, standoff, config) & ~engaged
        reference = jnp.where(walking, ik.default_arms[hand], pushed_reference)
        hand_pose = jnp.where(walking, ik.default_hands, fist)
        velocity = jnp.where(walking, walk_velocity(pelvis_xy, yaw, standoff, config), 0.0)
        commands = task.stand_still_commands(standoff[2], height).at[velocity_slot].set(velocity)
        return g1_36_action(ik.upper_targets(hand, reference, offset, hand_pose), commands)

    return expert_action
