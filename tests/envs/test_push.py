"""The push task: scene, success and failure predicates, the scripted push expert.

MJX compiles cost tens of seconds on a CPU, so the fast tests share three compiled programs,
all on one batch of NUM_WORLDS worlds: the vmapped reset, the vmapped step and the vmapped
expert (module-scoped fixtures). The expert's episodes run as a Python loop over the shared
step rather than through the demo recorder's own scan, which would compile the step again;
the recorder's path is the slow test. The interface's shapes come from that step's trace
(`eval_shape` of the jitted step reuses it). Pure pieces (predicates, the walk controller, the palm
waypoints, the scene sampler) are checked on hand-computed cases without physics.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from psi0_jax.configs.base import ConfigError
from psi0_jax.configs.envs import G1RobotConfig
from psi0_jax.configs.tasks import (
    TASK_CONFIGS,
    PushExpertConfig,
    PushTaskConfig,
    get_task_config,
)
from psi0_jax.data.layouts import G1_36, G1_UPPER_BODY
from psi0_jax.envs.g1 import constants as c
from psi0_jax.envs.tasks import (
    PUSH_INSTRUCTION_TEMPLATES,
    PUSH_INSTRUCTIONS,
    G1ManipulationTask,
    LocoManipulationTask,
    PushTask,
    ReachTask,
    make_task,
    push_predicate,
)
from psi0_jax.envs.tasks.push import (
    BOX_GEOM,
    BOX_JOINT,
    BOX_TABLE_PAIR,
    SPOT_SITE,
    TABLE_BODY,
    TABLE_GEOM,
    hand_box_pair_name,
    push_failure,
)
from psi0_jax.envs.tasks.push_expert import (
    make_push_expert,
    palm_waypoint,
    standoff_reached,
    walk_velocity,
)

NUM_WORLDS = 4
EXPERT_STEPS = 130  # the expert succeeds within ~110 control steps (3.7 s) at the debug scale
VELOCITY = G1_36.slice("base_velocity")  # vx, vy, yaw rate among the 8 commands


@pytest.fixture(scope="module")
def config():
    return get_task_config("push_debug")


@pytest.fixture(scope="module")
def task(config):
    return PushTask(config.task)


@pytest.fixture(scope="module")
def compiled(task):
    reset = jax.jit(jax.vmap(task.reset))
    step = jax.jit(jax.vmap(task.step))
    state = reset(jax.random.split(jax.random.PRNGKey(0), NUM_WORLDS))
    return reset, step, state


@pytest.fixture(scope="module")
def expert(task, config):
    return jax.jit(jax.vmap(make_push_expert(task, config.expert)))


@pytest.fixture(scope="module")
def expert_rollout(compiled, expert, task):
    """NUM_WORLDS expert episodes from the stand-off pose, the scripted stance on the legs."""
    _, step, state = compiled

    # Jitted: run op by op, these small reads cost more per step than the physics.
    @jax.jit
    def box_and_palm(state):
        return (jax.vmap(task.box_pos)(state.pipeline_state),
                jax.vmap(task.palm_pos)(state.pipeline_state, state.info["hand"]))

    records = {"box": [], "success": [], "fallen": [], "dropped": [], "distance": [],
               "actions": [], "palm": []}
    start = state
    for _ in range(EXPERT_STEPS):
        action = expert(state)
        state = step(state, action)
        box, palm = box_and_palm(state)
        records["box"].append(box)
        records["palm"].append(palm)
        records["success"].append(state.info["success"])
        records["fallen"].append(state.info["fallen"])
        records["dropped"].append(state.info["box_dropped"])
        records["distance"].append(state.metrics["distance"])
        records["actions"].append(action)
    out = {k: np.stack(jax.device_get(v), axis=1) for k, v in records.items()}
    out["start"] = jax.device_get(start)
    out["final"] = jax.device_get(state)
    return out


def _hold(state):
    return state.info["last_action"]


def _assert_finite(tree):
    for leaf in jax.tree.leaves(tree):
        if jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating):
            assert np.all(np.isfinite(np.asarray(leaf)))


# ---------------------------------------------------------------------------- configs
def test_configs_validate_and_reject_bad_fields(task):
    for name in ("push", "push_debug"):
        assert name in TASK_CONFIGS.names()
        get_task_config(name).validate()
    assert get_task_config("push_debug").task.start_at_standoff
    full = get_task_config("push").task
    assert full.table_distance == (0.8, 1.4) and not full.start_at_standoff
    bad = {
        "task.table_distance": PushTaskConfig(table_distance=(1.4, 0.8)),
        "task.box_along": PushTaskConfig(box_along=(-0.5, 0.5)),
        "task.hand_box_parts": PushTaskConfig(hand_box_parts=("foot",)),
        "task.success_radius": PushTaskConfig(success_radius=0.0),
        "task.robot.hand_colliders": PushTaskConfig(
            robot=G1RobotConfig(ctrl_dt=1 / 30, n_substeps=10, hand_colliders=False)),
        "task.box_setback": PushTaskConfig(box_setback=(0.1, 0.25)),
    }
    for field, cfg in bad.items():
        with pytest.raises(ConfigError, match=field):
            cfg.validate("task")
    with pytest.raises(ConfigError, match="expert.push_step"):
        PushExpertConfig(push_step=0.05).validate()
    with pytest.raises(ConfigError, match="fist_curl"):
        PushExpertConfig(fist_curl=(("index_0", 0.5),)).validate()
    # The push reference must stay behind the box centre: lead < box half size + palm radius.
    with pytest.raises(ConfigError, match="push_lead"):
        make_push_expert(task, PushExpertConfig(push_lead=0.07, stop_tolerance=0.01))
    with pytest.raises(TypeError, match="PushTaskConfig"):
        PushTask(get_task_config("debug").task)


def test_make_task_and_protocol(task, config):
    assert isinstance(task, LocoManipulationTask) and isinstance(task, G1ManipulationTask)
    assert issubclass(ReachTask, G1ManipulationTask)
    again = task.with_lower_body_policy(task.lower_body_policy)
    assert isinstance(again, PushTask) and again.mj_model is task.mj_model
    assert isinstance(make_task(config), PushTask)
    with pytest.raises(TypeError, match="no task takes"):
        make_task(object())


# ---------------------------------------------------------------------------- model
def test_model_has_the_expected_pairs_and_no_mesh_colliders(task, config):
    m = task.mj_model
    cfg = config.task

    def name(obj, i):
        return mujoco.mj_id2name(m, obj, int(i))

    pairs = {name(mujoco.mjtObj.mjOBJ_PAIR, i) for i in range(m.npair)}
    feet = {f"{g}_floor" for side in c.SIDES
            for g in c.foot_collider_names(side, cfg.robot.foot_collider)}
    hands = {hand_box_pair_name(side, part) for side in c.SIDES for part in cfg.hand_box_parts}
    legs = set(c.self_collision_pair_names())
    assert pairs == feet | hands | {BOX_TABLE_PAIR} | legs
    for i in range(m.npair):
        if name(mujoco.mjtObj.mjOBJ_PAIR, i) in legs:
            continue  # the robot's legs against each other (tests/envs/test_g1_model.py)
        geoms = {name(mujoco.mjtObj.mjOBJ_GEOM, m.pair_geom1[i]),
                 name(mujoco.mjtObj.mjOBJ_GEOM, m.pair_geom2[i])}
        assert (c.FLOOR_GEOM in geoms or BOX_GEOM in geoms), geoms
        for g in (m.pair_geom1[i], m.pair_geom2[i]):
            assert m.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH
    # Nothing collides outside the pairs, and the scene's colliders are primitives.
    assert not np.any(m.geom_contype) and not np.any(m.geom_conaffinity)
    table, box = c.geom_ids(m, [TABLE_GEOM, BOX_GEOM])
    assert m.geom_type[table] == m.geom_type[box] == mujoco.mjtGeom.mjGEOM_BOX
    np.testing.assert_allclose(m.geom_size[box], cfg.box_half_size)
    assert m.body_mocapid[m.geom_bodyid[table]] >= 0  # fixed in the world, placed at reset
    assert m.body(TABLE_BODY).mocapid[0] >= 0
    assert m.jnt_type[c.joint_ids(m, [BOX_JOINT])[0]] == mujoco.mjtJoint.mjJNT_FREE
    assert m.body_mass[m.geom_bodyid[box]] == pytest.approx(cfg.box_mass)
    # The spot is a site: drawn, never in contact.
    assert c.site_ids(m, [SPOT_SITE]).shape == (1,)


# ---------------------------------------------------------------------------- instructions
def test_instruction_variants_name_their_hand_and_are_drawn(task, compiled):
    assert len(PUSH_INSTRUCTIONS) == len(c.SIDES) * len(PUSH_INSTRUCTION_TEMPLATES)
    assert len(set(PUSH_INSTRUCTIONS)) == len(PUSH_INSTRUCTIONS)
    assert "walk to the table and push the box to the marked spot with your left hand" in \
        PUSH_INSTRUCTIONS
    for instruction_id, text in enumerate(PUSH_INSTRUCTIONS):
        side = task.instruction_hand(instruction_id)
        other = next(s for s in c.SIDES if s != side)
        words = text.replace(",", "").split()
        assert side in words and other not in words, text
        assert "table" in words and "box" in words
    # Drawn per episode; only the instruction id is kept, so the physics is compiled away.
    def drawn(key):
        info = task.reset(key).info
        return info["instruction_id"], info["hand"]

    draw = jax.jit(jax.vmap(drawn))
    ids, hands = jax.device_get(draw(jax.random.split(jax.random.PRNGKey(3), 256)))
    assert len(set(ids.tolist())) == len(PUSH_INSTRUCTIONS)
    np.testing.assert_array_equal(ids // len(PUSH_INSTRUCTION_TEMPLATES), hands)
    _, _, state = compiled
    assert [task.instruction(i) for i in np.asarray(state.info["instruction_id"])]


# ---------------------------------------------------------------------------- predicates
def test_predicate_on_hand_computed_cases():
    radius, hold, rest, tol = 0.04, 3, 0.04, 0.02
    spot = jnp.array([1.0, -0.2, 0.82])  # on the table top
    on_spot = spot + jnp.array([0.01, -0.02, rest])  # 2.2 cm off, resting on the top
    beyond = spot + jnp.array([radius + 0.05, 0.0, rest])  # 5 cm beyond the radius
    off_table = spot + jnp.array([0.0, 0.0, rest - 0.3])  # right above the spot's xy, fallen
    lifted = spot + jnp.array([0.0, 0.0, rest + 0.05])  # carried above the spot
    count, no = jnp.zeros((), jnp.int32), jnp.zeros((), bool)
    successes = []
    for _ in range(hold):
        count, success = push_predicate(on_spot, spot, count, no, radius, hold, rest, tol)
        successes.append(bool(success))
    assert successes == [False, False, True] and int(count) == hold
    for box in (beyond, off_table, lifted):
        count_out, success = push_predicate(box, spot, count, no, radius, hold, rest, tol)
        assert int(count_out) == 0 and not bool(success)
    count_fell, success = push_predicate(on_spot, spot, count, jnp.ones((), bool), radius,
                                         hold, rest, tol)
    assert int(count_fell) == 0 and not bool(success)
    # Broadcasts over worlds.
    boxes = jnp.stack([on_spot, beyond, off_table])
    counts, success = push_predicate(boxes, spot, jnp.full(3, hold - 1), jnp.zeros(3, bool),
                                     radius, hold, rest, tol)
    np.testing.assert_array_equal(np.asarray(counts), [hold, 0, 0])
    np.testing.assert_array_equal(np.asarray(success), [True, False, False])
    # Failure: the box left the table top, or the robot fell.
    dropped, failed = push_failure(boxes, 0.82, rest, 0.05, jnp.array([False, False, False]))
    np.testing.assert_array_equal(np.asarray(dropped), [False, False, True])
    _, failed = push_failure(boxes, 0.82, rest, 0.05, jnp.array([True, False, False]))
    np.testing.assert_array_equal(np.asarray(failed), [True, False, True])


# ---------------------------------------------------------------------------- scene
def test_scene_geometry(task, config):
    """Sampled scenes (pure, no physics): the ranges, the spot on the hand's side along the
    table, both on its top, and the stand-off pose's view of the path."""
    cfg = config.task
    keys = jax.random.split(jax.random.PRNGKey(5), 256)
    hands = jnp.arange(256) % 2
    scenes = jax.device_get(jax.jit(jax.vmap(
        lambda k, h: task.sample_scene(k, h, jnp.zeros(2), jnp.zeros(())))) (keys, hands))
    table_xy, box, spot = scenes["table_pos"][:, :2], scenes["box_pos"], scenes["spot_pos"]
    near_edge = table_xy[:, 0] - cfg.table_depth / 2  # debug: the table faces the start
    lo, hi = cfg.table_distance
    assert np.all((near_edge >= lo - 1e-5) & (near_edge <= hi + 1e-5))
    setback = box[:, 0] - near_edge
    assert np.all((setback >= cfg.box_setback[0] - 1e-5) & (setback <= cfg.box_setback[1] + 1e-5))
    np.testing.assert_allclose(box[:, 2], cfg.table_height + cfg.box_half_size, atol=1e-6)
    np.testing.assert_allclose(spot[:, 2], cfg.table_height, atol=1e-6)
    along = spot[:, :2] - box[:, :2]
    np.testing.assert_allclose(along[:, 0], 0.0, atol=1e-5)  # along the table (its y axis)
    sign = np.where(np.asarray(hands) == 0, 1.0, -1.0)  # left hand pushes to the left (+y)
    distance = along[:, 1] * sign
    assert np.all((distance >= cfg.spot_distance[0] - 1e-5)
                  & (distance <= cfg.spot_distance[1] + 1e-5))
    half_length = cfg.table_length / 2 - cfg.box_half_size
    for point in (box, spot):
        assert np.all(np.abs(point[:, 1] - table_xy[:, 1]) <= half_length + 1e-5)
    middle = 0.5 * (box[:, :2] + spot[:, :2])
    standoff = scenes["standoff"]
    np.testing.assert_allclose(middle[:, 0] - standoff[:, 0], cfg.standoff_forward, atol=1e-5)
    np.testing.assert_allclose((middle[:, 1] - standoff[:, 1]) * sign, cfg.standoff_outward,
                               atol=1e-5)
    np.testing.assert_allclose(standoff[:, 2], scenes["table_yaw"], atol=1e-6)


# ---------------------------------------------------------------------------- walk phase
def test_walk_velocity_by_hand():
    cfg = PushExpertConfig()
    far_ahead = walk_velocity(jnp.zeros(2), jnp.zeros(()), jnp.array([1.0, 0.0, 0.0]), cfg)
    np.testing.assert_allclose(np.asarray(far_ahead), [cfg.max_forward_speed, 0.0, 0.0],
                               atol=1e-6)
    # Facing +y (yaw pi/2), a goal 0.1 m along +y is straight ahead; 0.2 rad of heading left.
    turned = walk_velocity(jnp.array([1.0, 1.0]), jnp.asarray(math.pi / 2),
                           jnp.array([1.0, 1.1, math.pi / 2 + 0.2]), cfg)
    np.testing.assert_allclose(np.asarray(turned),
                               [cfg.walk_position_gain * 0.1, 0.0, cfg.walk_yaw_gain * 0.2],
                               atol=1e-5)
    # A goal to the right and behind, wrapped heading error: clipped, sign-correct.
    back = walk_velocity(jnp.zeros(2), jnp.zeros(()), jnp.array([-1.0, -1.0, -3.0]), cfg)
    np.testing.assert_allclose(np.asarray(back), [-cfg.max_forward_speed,
                                                  -cfg.max_lateral_speed, -cfg.max_yaw_rate],
                               atol=1e-6)
    assert bool(standoff_reached(jnp.array([0.01, 0.02]), jnp.asarray(0.05),
                                 jnp.array([0.0, 0.0, 0.0]), cfg))
    assert not bool(standoff_reached(jnp.zeros(2), jnp.asarray(0.0),
                                     jnp.array([0.2, 0.0, 0.0]), cfg))
    assert not bool(standoff_reached(jnp.zeros(2), jnp.asarray(0.0),
                                     jnp.array([0.0, 0.0, 0.3]), cfg))


def test_palm_waypoints_by_hand():
    cfg = PushExpertConfig()
    contact = 0.065
    box = jnp.array([1.0, 0.0, 0.86])
    spot = jnp.array([1.0, 0.2, 0.82])  # push along +y
    n, toward = jnp.array([0.0, 1.0, 0.0]), jnp.array([-1.0, 0.0, 0.0])
    standoff = contact + cfg.approach_clearance
    behind = box - standoff * n
    corner = behind + (standoff + cfg.corner_clearance) * toward
    # Hanging arm, beside the box on the push side: go round by the corner first.
    target, pushing = palm_waypoint(jnp.array([0.75, 0.2, 0.62]), box, spot, n, toward,
                                    contact, cfg)
    np.testing.assert_allclose(np.asarray(target), np.asarray(corner), atol=1e-6)
    assert not bool(pushing)
    # At the corner (behind the rear face): slide in behind the box.
    target, pushing = palm_waypoint(corner, box, spot, n, toward, contact, cfg)
    np.testing.assert_allclose(np.asarray(target), np.asarray(behind), atol=1e-6)
    assert not bool(pushing)
    # In line behind it: push, the reference push_lead past contact.
    target, pushing = palm_waypoint(behind, box, spot, n, toward, contact, cfg)
    np.testing.assert_allclose(np.asarray(target),
                               np.asarray(box + (cfg.push_lead - contact) * n), atol=1e-6)
    assert bool(pushing)
    # A box drifted 5 mm toward the robot is leaned back toward the spot's line (-toward).
    drifted = box + 0.005 * toward
    target, _ = palm_waypoint(behind, drifted, spot, n, toward, contact, cfg)
    assert float((target - drifted) @ toward) == pytest.approx(-0.005, abs=1e-6)
    # On the spot: stop pushing and back off in line.
    on_spot = jnp.array([1.0, 0.2 - 0.5 * cfg.stop_tolerance, 0.86])
    target, pushing = palm_waypoint(on_spot - contact * n, on_spot, spot, n, toward, contact,
                                    cfg)
    np.testing.assert_allclose(np.asarray(target), np.asarray(on_spot - standoff * n),
                               atol=1e-6)
    assert not bool(pushing)


# ---------------------------------------------------------------------------- task under jit
def test_interface_shapes(task, compiled):
    # The shared vmapped step's shapes (one leading world axis): its trace is the one the
    # expert's rollout runs, so this checks the interface without tracing the physics again.
    _, step, state = compiled
    state = step.eval_shape(state, jax.ShapeDtypeStruct((NUM_WORLDS, G1_36.dim), jnp.float32))
    assert task.action_size == G1_36.dim == 36
    assert {k: v.shape[1:] for k, v in state.obs.items()} == {"state": (36,), "target": (3,),
                                                               "box": (3,)}
    assert {v.shape[0] for v in jax.tree.leaves(state)} == {NUM_WORLDS}
    assert task.observation_size == {"state": (36,), "target": (3,), "box": (3,)}
    assert state.reward.shape == state.done.shape == (NUM_WORLDS,)
    for key, shape in (("target_world", (3,)), ("box_start", (3,)), ("standoff", (3,)),
                       ("last_action", (36,)), ("lower_target", (len(c.LOWER_BODY_JOINTS),)),
                       ("success", ()),
                       ("fallen", ()), ("box_dropped", ()), ("on_spot_steps", ())):
        assert state.info[key].shape == (NUM_WORLDS, *shape), key
    assert set(state.metrics) == {"distance", "success", "nonfinite_resets"}


@pytest.mark.slow
def test_reset_and_step_under_jit(task, compiled, config):
    _, step, state = compiled
    cfg = config.task
    states = [state]
    for _ in range(3):
        states.append(step(states[-1], _hold(states[-1])))
    assert step._cache_size() == 1  # the step's output pytree matches its input: no recompile
    for s in states:
        assert s.obs["state"].shape == (NUM_WORLDS, 36)
        assert s.obs["target"].shape == s.obs["box"].shape == (NUM_WORLDS, 3)
        _assert_finite((s.obs, s.reward, s.metrics, s.pipeline_state.qpos))
    last = states[-1]
    assert not np.any(np.asarray(last.done)) and not np.any(np.asarray(last.info["fallen"]))
    assert np.all(np.asarray(last.metrics["nonfinite_resets"]) == 0)
    # The box rests on the table top, untouched.
    box = np.asarray(jax.vmap(task.box_pos)(last.pipeline_state))
    np.testing.assert_allclose(box, np.asarray(state.info["box_start"]), atol=2e-3)
    # Started at the stand-off pose: the box's path is in front of the pushing hand.
    root = np.asarray(state.pipeline_state.qpos[:, :2])
    np.testing.assert_allclose(root, np.asarray(state.info["standoff"][:, :2]), atol=1e-6)
    sign = np.where(np.asarray(state.info["hand"]) == 0, 1.0, -1.0)
    middle = 0.5 * (np.asarray(state.obs["box"]) + np.asarray(state.obs["target"]))
    np.testing.assert_allclose(middle[:, 0], cfg.standoff_forward, atol=1e-4)
    np.testing.assert_allclose(middle[:, 1] * sign, cfg.standoff_outward, atol=1e-4)
    np.testing.assert_allclose(np.asarray(state.metrics["distance"]),
                               np.linalg.norm(np.asarray(state.obs["box"])[:, :2]
                                              - np.asarray(state.obs["target"])[:, :2], axis=1),
                               atol=1e-5)


# Slow: the push env's own step compile; the predicate's cases are checked by hand above.
@pytest.mark.slow
def test_box_on_the_spot_succeeds_in_sim(task, compiled, config):
    """World 0's box is moved onto its spot, world 1's 5 cm outside the radius, world 2's off the
    table (in front of the robot, below the top); world 3 is left alone. Holding still, only
    world 0 succeeds, after exactly success_hold_steps steps; world 2 fails at once."""
    _, step, state = compiled
    cfg = config.task
    hold = cfg.success_hold_steps
    spot = state.info["target_world"]
    rest = jnp.array([0.0, 0.0, cfg.box_half_size])
    sign = jnp.where(state.info["hand"] == 0, 1.0, -1.0)
    # Short of the spot, toward the box's start: still on the table top.
    beyond = spot[1] + rest - jnp.array([0.0, sign[1] * (cfg.success_radius + 0.05), 0.0])
    pelvis = state.pipeline_state.qpos[2, :3]
    below_top = cfg.table_height + cfg.box_half_size - cfg.box_drop_height - 0.02
    off_table = jnp.array([pelvis[0] + 0.08, pelvis[1], below_top])  # table yaw 0 in debug
    qpos = state.pipeline_state.qpos
    box = slice(task.box_qpos, task.box_qpos + 3)
    qpos = qpos.at[0, box].set(spot[0] + rest).at[1, box].set(beyond).at[2, box].set(off_table)
    state = state.replace(pipeline_state=state.pipeline_state.replace(qpos=qpos))
    successes, dropped, done = [], [], []
    for _ in range(hold):
        state = step(state, _hold(state))
        successes.append(np.asarray(state.info["success"]).tolist())
        dropped.append(np.asarray(state.info["box_dropped"]).tolist())
        done.append(np.asarray(state.done).tolist())
    assert [s[0] for s in successes] == [False] * (hold - 1) + [True]
    assert not any(s[1] or s[2] or s[3] for s in successes)
    assert all(d[2] for d in dropped) and not any(d[0] or d[1] or d[3] for d in dropped)
    assert done[0][2] == 1.0 and done[-1][0] == 0.0
    distance = np.asarray(state.metrics["distance"])
    assert distance[0] < cfg.success_radius < distance[1]


# ---------------------------------------------------------------------------- expert
def test_expert_walks_toward_a_distant_standoff(compiled, expert, task):
    """Moved 1 m behind its stand-off pose, the expert walks (vx > 0 toward it, arms default)
    instead of reaching: what a trained System-0 executes."""
    _, _, state = compiled
    standoff = state.info["standoff"]
    yaw = standoff[:, 2]
    ahead = standoff.at[:, 0].add(jnp.cos(yaw)).at[:, 1].add(jnp.sin(yaw))
    far = state.replace(info=dict(state.info, standoff=ahead))
    actions = np.asarray(expert(far))
    velocity = actions[:, VELOCITY]
    cfg = PushExpertConfig()
    np.testing.assert_allclose(velocity[:, 0], cfg.max_forward_speed, atol=1e-5)
    np.testing.assert_allclose(velocity[:, 1:], 0.0, atol=1e-3)
    upper = actions[:, G1_UPPER_BODY]
    arms = [list(c.UPPER_BODY_JOINTS_G1_36).index(j) for j in c.ARM_JOINTS]
    assert np.abs(upper[:, arms] - task.default_upper[arms]).max() < 0.2  # + gravity offsets
    # At the stand-off pose it stands still and reaches.
    near = np.asarray(expert(state))
    np.testing.assert_allclose(near[:, VELOCITY], 0.0)
    assert np.abs(near[:, G1_UPPER_BODY] - actions[:, G1_UPPER_BODY]).max() > 1e-3


def test_expert_pushes_the_box_onto_the_spot(expert_rollout, config):
    """From the stand-off pose, the scripted stance holding the legs, the push phase moves the
    box onto the spot and the task's predicate holds, in every parallel episode."""
    cfg = config.task
    rollout = expert_rollout
    success = rollout["success"].any(axis=1)
    final_distance = rollout["distance"][:, -1]
    detail = {"final_distance": final_distance.round(3).tolist(),
              "start_distance": np.asarray(rollout["start"].metrics["distance"]).round(3).tolist(),
              "box_final": rollout["box"][:, -1].round(3).tolist()}
    assert success.all(), detail
    assert not rollout["fallen"].any() and not rollout["dropped"].any(), detail
    assert np.all(final_distance < cfg.success_radius), detail
    assert np.asarray(rollout["final"].info["success"]).all()
    # The box moved the whole way, and stayed on the table top (never lifted or tipped).
    start = np.asarray(rollout["start"].info["box_start"])
    moved = np.linalg.norm(rollout["box"][:, -1, :2] - start[:, :2], axis=1)
    assert np.all(moved > config.task.spot_distance[0] - cfg.success_radius), detail
    height = rollout["box"][..., 2] - cfg.table_height
    assert np.all(np.abs(height - cfg.box_half_size) < cfg.box_height_tolerance), detail
    # Standing at the stand-off pose the whole time: no walking commands.
    np.testing.assert_allclose(rollout["actions"][..., VELOCITY], 0.0)
    _assert_finite(rollout["actions"])


# ---------------------------------------------------------------------------- slow
@pytest.mark.slow
def test_demo_recorder_records_push_demonstrations(task, config):
    from psi0_jax.envs.tasks.reach_expert import demonstrations_to_episodes, record_demonstrations

    demos = record_demonstrations(task, 4, EXPERT_STEPS, jax.random.PRNGKey(11))
    assert demos["states"].shape == (4, EXPERT_STEPS, G1_36.dim)
    assert demos["success"].mean() >= 0.75, demos["success_step"]
    assert not demos["fell"].any() and demos["nonfinite_resets"].sum() == 0
    assert all(text in PUSH_INSTRUCTIONS for text in demos["instructions"])
    episodes = demonstrations_to_episodes(demos, config.recording, source="sim:push")
    assert len(episodes) == int(demos["success"].sum())
    # The scene state (spot, then box, robot frame) is recorded per frame; the box moves.
    assert task.scene_state_names == ("target_x", "target_y", "target_z", "box_x", "box_y",
                                      "box_z")
    scene = demos["scene_states"]
    assert scene.shape == (4, EXPERT_STEPS, 6) and np.isfinite(scene).all()
    for episode in episodes:
        assert episode.environment_state.shape == (episode.num_frames, 6)
    box_travel = np.linalg.norm(scene[:, -1, 3:5] - scene[:, 0, 3:5], axis=-1)
    assert (box_travel[demos["success"]] > 0.02).all()


@pytest.mark.slow
def test_full_config_resets_far_from_the_table_and_steps(config):
    full = dataclasses.replace(get_task_config("push").task, episode_length=60)
    task = PushTask(full)
    state = jax.jit(task.reset)(jax.random.PRNGKey(2))
    step = jax.jit(task.step)
    for _ in range(3):
        state = step(state, _hold(state))
    _assert_finite((state.obs, state.pipeline_state.qpos))
    assert not bool(state.info["fallen"]) and not bool(state.info["box_dropped"])
    box_ahead = float(state.obs["box"][0])
    assert box_ahead > full.table_distance[0]  # the table is out of reach: walk first
    action = jax.jit(make_push_expert(task))(state)
    assert float(action[VELOCITY][0]) > 0.0
