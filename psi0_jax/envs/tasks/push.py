"""Walk to the table and push the box along it, with the left or right hand, onto a marked spot.

The scene, on top of the G1 of `build_g1_spec` (every collider a primitive, contacts only
through explicit pairs):
- a table: a solid box block from the floor to `table_height`, on a mocap body (fixed in the
  world, placed per episode) `table_distance` ahead of the robot's start and `table_lateral`
  to its side, turned `table_yaw` from the start heading;
- a cube of `box_half_size` with a free joint, resting on the table top `box_setback` behind
  its near edge and `box_along` along it;
- the spot: a flat disc site (sites never collide) on the table top, `spot_distance` from the
  box along the table, toward the side of the hand the episode names: the right hand pushes
  toward the robot's right (outward), the left hand toward its left;
- contact pairs: box-table, box against each hand collider in `hand_box_parts` (both hands),
  and the model builder's feet-floor pairs. Nothing else touches: the legs would pass through
  the table, which is why the stand-off pose keeps the table's edge ahead of the toes.

The stand-off pose faces the table with the midpoint of the box's path `standoff_forward` ahead
of the pelvis and `standoff_outward` toward the pushing hand: there the palm reaches the whole
path without crossing the body. `start_at_standoff` starts the robot there (the scripted stance
cannot walk); otherwise it starts at the origin and System-0 must walk it over.

Interface (as `ReachTask`, `tasks.common`): the g1_36 action at 30 Hz (28 upper-body targets,
then the 8 System-0 commands for the pluggable lower-body controller).
- obs: {"state": g1_36 proprioception [36], "target": the spot [3] and "box": the box centre
  [3], both in the robot frame (pelvis origin, heading axes)}.
- info: "hand" (0 left, 1 right), "instruction_id", "target_world" [3] (the spot, on the table
  top), "box_start" [3], "standoff" [3] (x, y, yaw of the stand-off pose, world),
  "on_spot_steps", "success" (latched predicate), "fallen" and "box_dropped" (latched
  failures), "last_action" [36], the lower-body controller's state and "rng".
- metrics: "distance" (box centre to spot in the table plane, m), "success",
  "nonfinite_resets".

Success is a checked predicate (`push_predicate`): the box centre lies within `success_radius`
of the spot in the table plane and at its resting height above the top (it is on the table,
not falling past its edge), the robot has not fallen, for `success_hold_steps` consecutive
steps. Failure (`push_failure`, ends the episode): the robot fell, or the box dropped
`box_drop_height` below its resting height (it left the table).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jaxtyping import Array, Bool, Float, Int, Key
from mujoco import mjx

from psi0_jax.configs.tasks import PushTaskConfig
from psi0_jax.envs.g1 import constants as c
from psi0_jax.envs.g1.interface import rotation_z
from psi0_jax.envs.g1.model import build_g1_spec
from psi0_jax.envs.tasks.common import (
    G1ManipulationTask,
    LowerBodyPolicy,
    TaskProgress,
    checked_config,
    side_instructions,
    side_sign,
    yaw_quat,
)

# What this task adds to the G1 model, by name.
TABLE_BODY = "push_table"  # mocap body: fixed in the world, placed per episode
TABLE_GEOM = "push_table_block"
BOX_BODY = "push_box"
BOX_JOINT = "push_box_joint"  # free joint
BOX_GEOM = "push_box_geom"
SPOT_BODY = "push_spot"  # mocap body of the marker
SPOT_SITE = "push_spot_marker"  # flat disc on the table top (sites never collide)
BOX_TABLE_PAIR = "push_box_table"
# The point the expert steers: the middle of each palm's capsule collider.
PALM_CENTER_SITES = tuple(f"{side}_palm_center" for side in c.SIDES)

PUSH_INSTRUCTION_TEMPLATES = (
    "walk to the table and push the box to the marked spot with your {side} hand",
    "go to the table and slide the box onto the mark using your {side} hand",
    "walk over to the table, then push the box to your {side} until it sits on the spot",
    "approach the table and use your {side} hand to move the box onto the marker",
    "head to the table and shove the box along it to the mark on your {side}",
    "walk up to the table and, with your {side} hand, push the box onto the red disc",
)
# Every template for the left hand first, then for the right (as the reach task's).
PUSH_INSTRUCTIONS = side_instructions(PUSH_INSTRUCTION_TEMPLATES)


def hand_box_pair_name(side: str, part: str) -> str:
    return f"{BOX_GEOM}_{c.hand_collider_name(side, part)}"


def push_predicate(box_pos: Float[Array, "*b 3"], spot_pos: Float[Array, "*b 3"],
                   on_spot_steps: Int[Array, "*b"], fallen: Bool[Array, "*b"], radius: float,
                   hold_steps: int, rest_height: float, height_tolerance: float
                   ) -> tuple[Int[Array, "*b"], Bool[Array, "*b"]]:
    """The success predicate, one control step of it: (on_spot_steps after this step, success).

    A step counts when the box centre lies within `radius` of the spot in the (horizontal)
    table plane, its height above the spot (on the table top) is within `height_tolerance` of
    `rest_height` (the box's half height: it rests on the top), and the robot is upright;
    success is `hold_steps` consecutive such steps. Pure, broadcasts.
    """
    planar = jnp.linalg.norm(box_pos[..., :2] - spot_pos[..., :2], axis=-1)
    on_top = jnp.abs(box_pos[..., 2] - spot_pos[..., 2] - rest_height) < height_tolerance
    on_spot = (planar < radius) & on_top & ~fallen
    on_spot_steps = jnp.where(on_spot, on_spot_steps + 1, 0)
    return on_spot_steps, on_spot_steps >= hold_steps


def push_failure(box_pos: Float[Array, "*b 3"], table_top: float, rest_height: float,
                 drop_height: float, fallen: Bool[Array, "*b"]
                 ) -> tuple[Bool[Array, "*b"], Bool[Array, "*b"]]:
    """(box dropped, failed): the box sank `drop_height` below its resting height on the top
    (it left the table), and that or a fall. Pure, broadcasts."""
    dropped = box_pos[..., 2] < table_top + rest_height - drop_height
    return dropped, dropped | fallen


def build_push_model(config: PushTaskConfig) -> mujoco.MjModel:
    """The G1 of `build_g1_spec` plus the table, the box, the spot, a palm-centre site per hand,
    and the box's contact pairs (module docstring)."""
    config.validate()
    spec, _ = build_g1_spec(config.robot)
    for side, site, palm_body in zip(c.SIDES, PALM_CENTER_SITES, c.PALM_BODIES, strict=True):
        palm = spec.geom(c.hand_collider_name(side, c.PALM_COLLIDER_PART))
        ends = np.asarray(palm.fromto, dtype=np.float64).reshape(2, 3)
        spec.body(palm_body).add_site(name=site, pos=ends.mean(axis=0), size=[0.005, 0, 0],
                                      rgba=[0.1, 0.8, 0.1, 1.0])

    half = config.box_half_size
    # Placeholders: reset places the table, box and spot for each episode.
    table = spec.worldbody.add_body(name=TABLE_BODY, mocap=True,
                                    pos=[1.0, 0.0, config.table_height / 2])
    table_geom = table.add_geom(name=TABLE_GEOM, type=mujoco.mjtGeom.mjGEOM_BOX,
                                size=[config.table_depth / 2, config.table_length / 2,
                                      config.table_height / 2],
                                rgba=[0.55, 0.4, 0.25, 1.0])
    box = spec.worldbody.add_body(name=BOX_BODY, pos=[0.8, 0.0, config.table_height + half])
    box.add_freejoint(name=BOX_JOINT)
    box_geom = box.add_geom(name=BOX_GEOM, type=mujoco.mjtGeom.mjGEOM_BOX, size=[half] * 3,
                            mass=config.box_mass, rgba=[0.2, 0.4, 0.9, 1.0])
    for geom in (table_geom, box_geom):
        geom.contype, geom.conaffinity = 0, 0  # contacts come from the pairs below only
    spot = spec.worldbody.add_body(name=SPOT_BODY, mocap=True,
                                   pos=[0.8, -0.2, config.table_height])
    spot.add_site(name=SPOT_SITE, type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                  size=[config.success_radius, 0.001, 0], rgba=[0.9, 0.1, 0.1, 0.8])

    def torsion_free(sliding: float) -> list[float]:
        # condim 3 reads only the two sliding coefficients; torsion and rolling stay nominal.
        return [sliding, sliding, 0.005, 0.0001, 0.0001]

    spec.add_pair(name=BOX_TABLE_PAIR, geomname1=TABLE_GEOM, geomname2=BOX_GEOM, condim=3,
                  friction=torsion_free(config.box_friction))
    for side in c.SIDES:
        for part in config.hand_box_parts:
            spec.add_pair(name=hand_box_pair_name(side, part), geomname1=BOX_GEOM,
                          geomname2=c.hand_collider_name(side, part), condim=3,
                          friction=torsion_free(config.hand_friction))
    return spec.compile()


class PushTask(G1ManipulationTask):
    """Walk-and-push on the G1: g1_36 actions in, 30 Hz, success as a predicate."""

    instruction_templates = PUSH_INSTRUCTION_TEMPLATES
    instructions = PUSH_INSTRUCTIONS
    scene_keys = ("target", "box")  # the spot and the box: a 6-D scene state

    def __init__(self, config: PushTaskConfig | None = None,
                 lower_body_policy: LowerBodyPolicy | None = None,
                 mj_model: mujoco.MjModel | None = None):
        config = checked_config(config, PushTaskConfig, "PushTask")
        if mj_model is None:
            mj_model = build_push_model(config)
        super().__init__(config, mj_model, lower_body_policy)
        m = mj_model
        self.box_qpos = int(c.joint_indices(m, [BOX_JOINT], "qpos")[0])
        self.box_qvel = int(c.joint_indices(m, [BOX_JOINT], "qvel")[0])
        self._table_mocap = int(m.body_mocapid[c.body_ids(m, [TABLE_BODY])[0]])
        self._spot_mocap = int(m.body_mocapid[c.body_ids(m, [SPOT_BODY])[0]])
        self.palm_sites = c.site_ids(m, PALM_CENTER_SITES)
        self.palm_bodies = m.site_bodyid[self.palm_sites].astype(np.int32)
        self.palm_geoms = c.geom_ids(m, [c.hand_collider_name(side, c.PALM_COLLIDER_PART)
                                         for side in c.SIDES])
        # The box's centre above the table top when it rests on a face.
        self.box_rest_height = float(config.box_half_size)

    # ---------------------------------------------------------------- interface sizes
    @property
    def observation_size(self) -> dict[str, tuple[int, ...]]:
        return {"state": (self.action_size,), "target": (3,), "box": (3,)}

    # ---------------------------------------------------------------- sensing
    def box_pos(self, data: mjx.Data) -> Float[Array, "3"]:
        """The box centre (world), from qpos: current, unlike the positions kinematics left."""
        return data.qpos[self.box_qpos:self.box_qpos + 3]

    def palm_pos(self, data: mjx.Data, hand: Int[Array, ""]) -> Float[Array, "3"]:
        return data.site_xpos[jnp.asarray(self.palm_sites)[hand]]

    # ---------------------------------------------------------------- episodes
    def sample_scene(self, rng: Key[Array, ""], hand: Int[Array, ""],
                     start_xy: Float[Array, "2"], start_yaw: Float[Array, ""]
                     ) -> dict[str, Array]:
        """Table, box, spot and stand-off pose (world) for a robot starting at `start_xy`,
        heading `start_yaw`, pushing with `hand`. Pure; the geometry is the module docstring's."""
        cfg = self.config
        keys = jax.random.split(rng, 7)

        def uniform(key, bounds):
            return jax.random.uniform(key, (), minval=bounds[0], maxval=bounds[1])

        start_rot = rotation_z(start_yaw)[:2, :2]
        table_yaw = start_yaw + uniform(keys[0], cfg.table_yaw)
        table_rot = rotation_z(table_yaw)[:2, :2]  # columns: away from the robot, along
        near_edge = start_xy + start_rot @ jnp.stack([uniform(keys[1], cfg.table_distance),
                                                       uniform(keys[2], cfg.table_lateral)])
        table_xy = near_edge + table_rot @ jnp.array([cfg.table_depth / 2, 0.0])
        box_xy = table_xy + table_rot @ jnp.stack([
            uniform(keys[3], cfg.box_setback) - cfg.table_depth / 2,
            uniform(keys[4], cfg.box_along)])
        push_direction = table_rot @ jnp.stack([0.0, side_sign(hand)])
        spot_xy = box_xy + uniform(keys[5], cfg.spot_distance) * push_direction
        path_middle = 0.5 * (box_xy + spot_xy)
        standoff_xy = path_middle - table_rot @ jnp.stack([
            jnp.asarray(cfg.standoff_forward), side_sign(hand) * cfg.standoff_outward])
        top = cfg.table_height
        return {
            "table_pos": jnp.concatenate([table_xy, jnp.array([top / 2])]),
            "table_yaw": table_yaw,
            "box_pos": jnp.concatenate([box_xy, jnp.array([top + self.box_rest_height])]),
            "box_yaw": table_yaw + uniform(keys[6], cfg.box_yaw),
            "spot_pos": jnp.concatenate([spot_xy, jnp.array([top])]),
            "standoff": jnp.concatenate([standoff_xy, table_yaw[None]]),
        }

    def _new_episode(self, rng: Key[Array, ""]) -> tuple[mjx.Data, dict]:
        """Initial physics and per-episode info."""
        cfg = self.config
        k_hand, k_template, k_scene, k_yaw, k_arm = jax.random.split(rng, 5)
        hand = jax.random.choice(k_hand, jnp.asarray(self._hand_ids))
        template = jax.random.randint(k_template, (), 0, len(PUSH_INSTRUCTION_TEMPLATES))
        yaw = jnp.where(cfg.init_yaw,
                        jax.random.uniform(k_yaw, (), minval=-math.pi, maxval=math.pi), 0.0)
        root = self._addr.root_qpos
        start_xy = jnp.asarray(self._qpos0[root:root + 2])
        scene = self.sample_scene(k_scene, hand, start_xy, yaw)
        if cfg.start_at_standoff:
            start_xy, yaw = scene["standoff"][:2], scene["standoff"][2]
        qpos, upper = self._start_qpos(yaw, k_arm)
        qpos = qpos.at[root:root + 2].set(start_xy)
        qpos = qpos.at[self.box_qpos:self.box_qpos + 3].set(scene["box_pos"])
        qpos = qpos.at[self.box_qpos + 3:self.box_qpos + 7].set(yaw_quat(scene["box_yaw"]))

        mocap_pos = jnp.asarray(self.mocap_pos0)
        mocap_pos = mocap_pos.at[self._table_mocap].set(scene["table_pos"])
        mocap_pos = mocap_pos.at[self._spot_mocap].set(scene["spot_pos"])
        mocap_quat = jnp.asarray(self.mocap_quat0).at[self._table_mocap].set(
            yaw_quat(scene["table_yaw"]))
        data = self._start_data(qpos, upper, mocap_pos=mocap_pos, mocap_quat=mocap_quat)
        info = {
            "hand": hand.astype(jnp.int32),
            "instruction_id": (hand * len(PUSH_INSTRUCTION_TEMPLATES) + template
                               ).astype(jnp.int32),
            "target_world": scene["spot_pos"],
            "box_start": scene["box_pos"],
            "standoff": scene["standoff"],
            "on_spot_steps": jnp.zeros((), jnp.int32),
            "success": jnp.zeros((), bool),
            "fallen": jnp.zeros((), bool),
            "box_dropped": jnp.zeros((), bool),
            **self._start_controller_info(data, upper, self.stand_still_commands(yaw)),
        }
        return data, info

    def _observe(self, data: mjx.Data, info: dict) -> dict[str, Array]:
        return {"state": self.proprioception(data),
                "target": jnp.nan_to_num(self.in_robot_frame(data, info["target_world"])),
                "box": jnp.nan_to_num(self.in_robot_frame(data, self.box_pos(data)))}

    def _distance(self, data: mjx.Data, info: dict) -> Float[Array, ""]:
        return jnp.linalg.norm(self.box_pos(data)[:2] - info["target_world"][:2])

    def _progress(self, data: mjx.Data, info: dict, fallen: Bool[Array, ""]) -> TaskProgress:
        cfg = self.config
        box = self.box_pos(data)
        dropped_now, _ = push_failure(box, cfg.table_height, self.box_rest_height,
                                      cfg.box_drop_height, fallen)
        dropped = info["box_dropped"] | dropped_now
        on_spot_steps, success_now = push_predicate(
            box, info["target_world"], info["on_spot_steps"], fallen, cfg.success_radius,
            cfg.success_hold_steps, self.box_rest_height, cfg.box_height_tolerance)
        return TaskProgress({"on_spot_steps": on_spot_steps, "box_dropped": dropped},
                            success_now, dropped)
