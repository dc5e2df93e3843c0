"""The moving-target reach variant: its seeded path stays in the reach box and moves, the
predicate and observation read the target's current position, and (slow) the scripted expert
chases it in MJX.

The fast tests compile no physics: the path is pure JAX, and the predicate is checked on
`mjx.Data` whose fingertip site is placed by hand.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from psi0_jax.configs.base import ConfigError
from psi0_jax.configs.tasks import MovingReachTaskConfig, ReachDemoConfig, get_task_config
from psi0_jax.envs.base import State
from psi0_jax.envs.tasks import MovingReachTask, ReachTask, make_task
from psi0_jax.envs.tasks.reach_moving import draw_path, target_on_path

NUM_PATHS = 64


@pytest.fixture(scope="module")
def config() -> ReachDemoConfig:
    return get_task_config("reach_moving_debug")


@pytest.fixture(scope="module")
def task(config) -> MovingReachTask:
    return make_task(config)


def _box(cfg):
    return jnp.array([[cfg.target_forward[0], cfg.target_outward[0], cfg.target_height[0]],
                      [cfg.target_forward[1], cfg.target_outward[1], cfg.target_height[1]]])


@pytest.mark.parametrize("path", ["circle", "oscillate"])
def test_path_stays_in_the_reach_box_and_moves(path):
    cfg = dataclasses.replace(get_task_config("reach_moving").task, target_path=path)
    box = _box(cfg)
    centre, axes, phase = jax.vmap(lambda k: draw_path(k, cfg, box))(
        jax.random.split(jax.random.PRNGKey(0), NUM_PATHS))
    times = jnp.linspace(0.0, cfg.path_period_s, 97)  # one full period, both ends
    points = jax.vmap(lambda t: target_on_path(centre, axes, phase, cfg.path_angular_rate,
                                               jnp.full((NUM_PATHS,), t)))(times)  # [T, P, 3]
    points = np.asarray(points)
    assert np.all(points >= np.asarray(box[0]) - 1e-6) and np.all(
        points <= np.asarray(box[1]) + 1e-6)
    # It moves: each path sweeps its full diameter (circle) or stroke (oscillation) ...
    extent = np.linalg.norm(points.max(axis=0) - points.min(axis=0), axis=-1)
    assert np.all(extent > 1.2 * cfg.path_radius)
    # ... smoothly, at no more than its peak speed, and returns to its start after a period.
    speed = np.linalg.norm(np.diff(points, axis=0), axis=-1) / float(times[1] - times[0])
    assert speed.max() <= cfg.path_peak_speed * 1.01
    np.testing.assert_allclose(points[-1], points[0], atol=1e-5)
    if path == "circle":  # in the frontal plane, at the radius from its centre
        np.testing.assert_allclose(points[..., 0], np.broadcast_to(centre[:, 0], points.shape[:2]),
                                   atol=1e-6)
        np.testing.assert_allclose(np.linalg.norm(points - np.asarray(centre), axis=-1),
                                   cfg.path_radius, atol=1e-5)
        turns = np.sign(np.asarray(axes[:, 1, 2]))
        assert set(turns.tolist()) == {-1.0, 1.0}  # both directions are drawn


def test_config_refuses_a_path_that_leaves_the_box():
    get_task_config("reach_moving").validate()
    with pytest.raises(ConfigError, match="task.path_radius.*target_outward"):
        MovingReachTaskConfig(path_radius=0.2).validate()
    with pytest.raises(ConfigError, match="task.target_path"):
        MovingReachTaskConfig(target_path="spiral").validate()
    with pytest.raises(ConfigError, match="task.path_period_s"):
        MovingReachTaskConfig(path_period_s=0.0).validate()
    # The circle moves on outward and height only; the oscillation needs the forward range too.
    narrow = {"target_forward": (0.30, 0.35), "path_radius": 0.05}
    MovingReachTaskConfig(**narrow).validate()
    with pytest.raises(ConfigError, match="target_forward"):
        MovingReachTaskConfig(target_path="oscillate", **narrow).validate()


def test_registry_and_make_task(task, config):
    assert type(task) is MovingReachTask and isinstance(task, ReachTask)
    debug = get_task_config("debug").task
    # The debug physics and sizes, the moving target on top.
    for field in ("robot", "episode_length", "success_radius", "success_hold_steps"):
        assert getattr(config.task, field) == getattr(debug, field), field
    assert type(make_task(debug)) is ReachTask
    assert task.scene_dim == 3  # position only: a static-reach System-1 reads it


def _episode_state(task, step: int) -> State:
    """A hand-made state at control step `step` of an episode whose left hand reaches for a
    target circling the point `centre`."""
    centre = jnp.array([0.3, 0.2, 1.0])
    axes = jnp.array([[0.0, 0.05, 0.0], [0.0, 0.0, 0.05]])
    info = {"hand": jnp.zeros((), jnp.int32), "step": jnp.asarray(step, jnp.int32),
            "touch_steps": jnp.zeros((), jnp.int32), "target_centre": centre,
            "target_axes": axes, "target_phase": jnp.zeros(())}
    info["target_world"] = task.target_at(info, jnp.asarray(step))
    data = mjx.make_data(task.sys)
    return State(pipeline_state=data, obs={}, reward=jnp.zeros(()), done=jnp.zeros(()),
                 metrics={}, info=info)


def _with_fingertip(task, state: State, tip) -> mjx.Data:
    data = state.pipeline_state
    site = int(task.fingertip_sites[0])
    return data.replace(site_xpos=data.site_xpos.at[site].set(tip))


def test_step_moves_the_target_first_and_the_predicate_reads_its_current_position(task):
    # Step 59 of a 120-step turn: the step ends half a turn from the reset position.
    state = _episode_state(task, step=59)
    before = state.info["target_world"]
    moved = task.advance_target(state)
    after = moved.info["target_world"]
    np.testing.assert_allclose(after, task.target_at(state.info, jnp.asarray(60)), atol=1e-6)
    assert float(jnp.linalg.norm(after - before)) > 1e-3  # 7.9 cm/s * 33 ms = 2.6 mm
    mocap = moved.pipeline_state.mocap_pos[task._target_mocap]
    np.testing.assert_allclose(mocap, after, atol=1e-7)
    # Where the step's predicate looks: a fingertip on the current target touches, one on
    # where the target was at reset (a diameter away) does not.
    at_reset = task.target_at(state.info, jnp.asarray(0))
    assert float(jnp.linalg.norm(at_reset - after)) > 2 * task.config.success_radius
    fallen = jnp.zeros((), bool)
    on_now = task._progress(_with_fingertip(task, moved, after), moved.info, fallen)
    on_old = task._progress(_with_fingertip(task, moved, at_reset), moved.info, fallen)
    assert int(on_now.info["touch_steps"]) == 1 and int(on_old.info["touch_steps"]) == 0
    # The distance and the observation after the step read the same current position.
    data = _with_fingertip(task, moved, after + jnp.array([0.0, 0.0, 0.01]))
    assert float(task._distance(data, moved.info)) == pytest.approx(0.01, abs=1e-6)


def test_interface_traced(task):
    """reset and step traced abstractly (no compile): the path's info rides in the state."""
    state = jax.eval_shape(task.reset, jax.random.PRNGKey(0))
    assert state.info["target_centre"].shape == (3,)
    assert state.info["target_axes"].shape == (2, 3)
    assert state.info["target_phase"].shape == ()
    state = jax.eval_shape(task.step, state, jax.ShapeDtypeStruct((36,), jnp.float32))
    assert state.obs["target"].shape == (3,) and state.info["target_world"].shape == (3,)


@pytest.mark.slow  # the moving task's expert rollout: an MJX compile of its own
def test_expert_chases_the_moving_target(task, config):
    from psi0_jax.envs.tasks.reach_expert import record_demonstrations

    demos = record_demonstrations(task, 4, config.recording.episode_steps,
                                  jax.random.PRNGKey(3))
    assert demos["success"].any(), "the scripted expert should touch some moving targets"
    scene = demos["scene_states"]  # the target in the robot frame, every frame
    step_moves = np.linalg.norm(np.diff(scene, axis=1), axis=-1)
    assert np.all(step_moves.max(axis=1) > 1e-3)  # the observed target moves
