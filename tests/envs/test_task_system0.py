"""A trained System-0 plugged into the tasks (`tasks.common.make_system0_policy`) observes and
acts exactly as in its locomotion env: a checkpoint of the `debug` RL config (per-joint action
scales around the commanded reference pose, 2 stacked frames) is accepted by the reach task,
its targets and actor frames equal the env's for the same state and command, and a checkpoint
that does not fit is refused by field.

The checkpoint holds a randomly initialised actor (no training) and is written through
`save_checkpoint`. Everything but the one slow test runs eagerly on states built with MuJoCo on
the host (`mjx.put_data`), so nothing compiles an MJX step.
"""

from __future__ import annotations

import copy

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from psi0_jax.data.layouts import G1_LOCOMOTION_COMMANDS
from psi0_jax.envs import gait
from psi0_jax.envs.g1 import constants as c
from psi0_jax.envs.g1.interface import ACTOR_FRAME, COMMANDS
from psi0_jax.envs.tasks import LowerBodyController, make_system0_policy

NUM_LOWER = len(c.LOWER_BODY_JOINTS)


@pytest.fixture(scope="module")
def rl_config(debug_rl_config):
    return debug_rl_config


@pytest.fixture(scope="module")
def env(debug_locomotion_env):
    return debug_locomotion_env


@pytest.fixture(scope="module")
def restored(random_system0_checkpoint):
    return random_system0_checkpoint


def _command(height: float, rpy=(0.0, 0.0, 0.0), velocity=(0.0, 0.0, 0.0), target_yaw=0.0):
    command = jnp.zeros(COMMANDS.dim)
    command = command.at[COMMANDS.slice("torso_rpy")].set(jnp.asarray(rpy))
    command = command.at[COMMANDS.slice("base_height")].set(height)
    command = command.at[COMMANDS.slice("base_velocity")].set(jnp.asarray(velocity))
    return command.at[COMMANDS.slice("target_yaw")].set(target_yaw)


def _robot_state(seed: int) -> dict[str, np.ndarray]:
    """A moving, tilted, crouched robot: root pose and velocity, every actuated joint's
    position (around its default) and velocity."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    angle = 0.3
    quat = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis / np.linalg.norm(axis)])
    joints = len(c.ALL_ACTUATED_JOINTS)
    return {"root_pos": np.array([0.1, -0.2, 0.7]), "root_quat": quat,
            "root_vel": rng.normal(size=6), "joint_offset": 0.2 * rng.normal(size=joints),
            "joint_vel": rng.normal(size=joints)}


def _data_in(mj_model: mujoco.MjModel, qpos0: np.ndarray, state: dict[str, np.ndarray]
             ) -> mjx.Data:
    """`state` in `mj_model`'s qpos/qvel, addressed by joint name, with its kinematics."""
    addr = c.g1_addresses(mj_model)
    data = mujoco.MjData(mj_model)
    data.qpos[:] = qpos0
    data.qpos[addr.root_qpos:addr.root_qpos + 3] = state["root_pos"]
    data.qpos[addr.root_qpos + 3:addr.root_qpos + 7] = state["root_quat"]
    data.qvel[addr.root_qvel:addr.root_qvel + 6] = state["root_vel"]
    qpos = c.joint_indices(mj_model, c.ALL_ACTUATED_JOINTS, "qpos")
    data.qpos[qpos] += state["joint_offset"]
    data.qvel[c.joint_indices(mj_model, c.ALL_ACTUATED_JOINTS, "qvel")] = state["joint_vel"]
    mujoco.mj_kinematics(mj_model, data)
    return mjx.put_data(mj_model, data)


def _env_frame(env, data, command, last_action, step) -> np.ndarray:
    """The env's clean actor frame: the head of its privileged observation."""
    info = {"command": command, "last_action": last_action, "step": jnp.asarray(step)}
    _, privileged = env._observe(data, info, jax.random.PRNGKey(0))
    return np.asarray(privileged[:ACTOR_FRAME.dim])


def _fixed_action(action):
    """A stand-in network that always answers `action` (checks what it was given)."""
    def policy(params, obs):
        del params
        assert set(obs) == {"state"}
        return jnp.asarray(action)
    return policy


# ------------------------------------------------------------------------------------ (a)
def test_a_debug_config_checkpoint_plugs_into_the_reach_task(restored, reach_task, rl_config):
    policy, params, assets = restored
    # The debug config trains what the tasks used to refuse: per-joint scales around the
    # commanded reference pose, with its own history length.
    assert rl_config.g1.per_joint_action_scales and rl_config.g1.reference_pose == "commanded"
    assert assets["reference_pose"] == "commanded" and len(set(assets["action_scales"])) > 1
    assert assets["obs_history"] == rl_config.g1.obs_history == 2
    assert assets["gait_frequency"] == rl_config.g1.gait.frequency
    assert assets["moving_threshold"] == rl_config.g1.commands.moving_threshold
    lower_body = make_system0_policy(reach_task, policy, params, assets)
    assert isinstance(lower_body, LowerBodyController)
    # The task takes it as its controller; its state is the policy's history and last action.
    task = reach_task.with_lower_body_policy(lower_body)
    start = jax.eval_shape(task.reset, jax.random.PRNGKey(0))
    (state,) = start.info["lower_body_state"]
    assert state["history"].shape == (ACTOR_FRAME.dim * 2,)
    assert state["last_action"].shape == (NUM_LOWER,)


# ------------------------------------------------------------------------------------ (b)
COMMANDS_TO_CHECK = (
    _command(0.78),  # standing, full height
    _command(0.62, rpy=(0.2, -0.1, 0.4), velocity=(0.6, -0.2, 0.3)),  # walking in a squat
    _command(0.70, rpy=(-0.3, 0.5, -0.5), velocity=(0.0, 0.0, 0.8), target_yaw=1.0),  # turning
    _command(0.50),  # below the squat table's range
)


def test_b_targets_from_an_action_equal_the_envs(env, restored, reach_task):
    _, _, assets = restored
    state = _robot_state(0)
    data = _data_in(reach_task.mj_model, reach_task._qpos0, state)
    rng = np.random.default_rng(3)
    for command in COMMANDS_TO_CHECK:
        raw = 1.5 * rng.normal(size=NUM_LOWER)  # some beyond the clip
        raw[0] = np.nan  # a diverged output holds the reference
        lower_body = make_system0_policy(reach_task, _fixed_action(raw), None, assets)
        inputs = reach_task.lower_body_inputs(data, jnp.asarray(5))
        target, after = lower_body.act(inputs, command, lower_body.init(inputs, command))
        applied = env.actions.clip_action(jnp.asarray(raw))
        np.testing.assert_allclose(np.asarray(target),
                                   np.asarray(env.lower_body_target(command, applied)),
                                   atol=1e-5)
        np.testing.assert_allclose(np.asarray(after["last_action"]), np.asarray(applied))
    # Zero actions ask for the env's reference pose, squatted and turned as commanded.
    zero = make_system0_policy(reach_task, _fixed_action(np.zeros(NUM_LOWER)), None, assets)
    command = COMMANDS_TO_CHECK[1]
    inputs = reach_task.lower_body_inputs(data, jnp.asarray(0))
    target, _ = zero.act(inputs, command, zero.init(inputs, command))
    np.testing.assert_allclose(np.asarray(target), np.asarray(env.reference_pose(command)),
                               atol=1e-5)
    assert not np.allclose(np.asarray(target), reach_task.default_lower, atol=0.05)


def test_b_a_policy_trained_with_latency_drives_the_legs_one_tick_late(env, restored,
                                                                       reach_task):
    """With `action_delay_steps = 1` in its config, the first tick holds the reference pose and
    each later tick applies the previous tick's action, while the actor reads the newest."""
    _, _, assets = restored
    config = copy.deepcopy(assets["config"])
    config["g1"]["randomization"]["action_delay_steps"] = 1
    delayed_assets = dict(assets, config=config)
    first, second = np.full(NUM_LOWER, 0.5), np.full(NUM_LOWER, -0.25)
    answers = iter([first, second])

    def policy(params, obs):
        del params, obs
        return jnp.asarray(next(answers))

    lower_body = make_system0_policy(reach_task, policy, None, delayed_assets)
    data = _data_in(reach_task.mj_model, reach_task._qpos0, _robot_state(0))
    command = COMMANDS_TO_CHECK[0]
    inputs = reach_task.lower_body_inputs(data, jnp.asarray(0))
    target, state = lower_body.act(inputs, command, lower_body.init(inputs, command))
    np.testing.assert_allclose(np.asarray(target), np.asarray(env.reference_pose(command)),
                               atol=1e-5)
    np.testing.assert_allclose(np.asarray(state["last_action"]), first)
    target, state = lower_body.act(inputs, command, state)
    np.testing.assert_allclose(np.asarray(target), np.asarray(env.lower_body_target(
        command, jnp.asarray(first))), atol=1e-5)
    np.testing.assert_allclose(np.asarray(state["last_action"]), second)

    config["g1"]["randomization"]["action_delay_steps"] = 2
    with pytest.raises(ValueError, match="action_delay_steps 2 must be 0 or 1"):
        make_system0_policy(reach_task, policy, None, delayed_assets)


def test_b_actor_observation_equals_the_envs(env, restored, reach_task):
    """Same robot state (set by joint name in both models), command, last action and
    controller step: the task's stacked observation is the env's frames, gait clock included;
    the real network's action on it gives the env's targets."""
    policy, params, assets = restored
    lower_body = make_system0_policy(reach_task, policy, params, assets)
    rng = np.random.default_rng(4)
    for seed, command, step in ((1, COMMANDS_TO_CHECK[1], 37), (2, COMMANDS_TO_CHECK[0], 11),
                                (3, COMMANDS_TO_CHECK[2], 0)):
        state = _robot_state(seed)
        task_data = _data_in(reach_task.mj_model, reach_task._qpos0, state)
        env_data = _data_in(env.mj_model, env._qpos0, state)
        last_action = jnp.asarray(rng.uniform(-1, 1, NUM_LOWER), jnp.float32)
        inputs = reach_task.lower_body_inputs(task_data, jnp.asarray(step))

        # At reset: the frame with a zero last action, stacked obs_history deep.
        start = lower_body.init(inputs, command)
        env_start = _env_frame(env, env_data, command, jnp.zeros(NUM_LOWER), step)
        np.testing.assert_allclose(np.asarray(start["history"]),
                                   np.tile(env_start, assets["obs_history"]), atol=1e-5)

        # A tick: the newest frame joins the history, with the controller's last action.
        target, after = lower_body.act(inputs, command, dict(start, last_action=last_action))
        env_frame = _env_frame(env, env_data, command, last_action, step)
        history = np.asarray(after["history"]).reshape(assets["obs_history"], ACTOR_FRAME.dim)
        np.testing.assert_allclose(history[-1], env_frame, atol=1e-5)
        np.testing.assert_allclose(history[0], env_start, atol=1e-5)
        phase = env.gait_phase({"step": jnp.asarray(step), "command": command})
        np.testing.assert_allclose(history[-1, ACTOR_FRAME.slice("gait_phase")],
                                   np.asarray(gait.phase_features(phase)), atol=1e-6)
        action = env.actions.clip_action(policy(params, {"state": after["history"]}))
        np.testing.assert_allclose(np.asarray(target),
                                   np.asarray(env.lower_body_target(command, action)), atol=1e-5)
    assert float(np.abs(np.asarray(action)).max()) > 0.1  # the network answers, not zeros


# ------------------------------------------------------------------------------------ (c)
@pytest.mark.parametrize(("change", "message"), [
    ({"ctrl_dt": 0.025}, r"ctrl_dt 0\.025 != 1/task\.system0_hz = 0\.02"),
    ({"controlled_joints": list(reversed(c.LOWER_BODY_JOINTS))},
     r"controlled_joints \['waist_pitch_joint'.* != \['left_hip_pitch_joint'"),
    ({"obs_shapes": {"state": [7]}}, r"obs_shapes\['state'\] \[7\] != \[\d+\]"),
    ({"actor_frame": [["gravity", 3]]}, r"actor_frame \[\['gravity', 3\]\] != \[\['gravity'"),
    ({"commands": [["base_height", 1]]}, r"commands \[\['base_height', 1\]\] != "),
    ({"default_joint_pos": [0.0] * NUM_LOWER},
     r"default_joint_pos \[0\.0, .*\] != the task's default leg/waist pose \[-0\.2"),
    ({"reference_pose": "crouched"}, r"reference_pose 'crouched' is not one of"),
    ({"action_scales": [0.25] * 3}, r"action_scales \[0\.25, 0\.25, 0\.25\] must be 15"),
    ({"reference_squat_heights": [0.5] * 61}, r"reference_squat_heights \[0\.5, .*\] != "),
    ({"gait_frequency": None}, r"assets have no 'gait_frequency'"),
])
def test_c_a_checkpoint_that_does_not_fit_is_refused_by_field(restored, reach_task, change,
                                                              message):
    policy, params, assets = restored
    assets = {key: value for key, value in {**assets, **change}.items() if value is not None}
    with pytest.raises(ValueError, match=message):
        make_system0_policy(reach_task, policy, params, assets)


# ------------------------------------------------------------------------------------ closed
@pytest.mark.slow  # compiles the reach task's reset and step around the policy (minutes on 2 CPUs)
def test_the_reach_task_runs_the_policy_on_its_own_clock(env, restored, reach_task):
    """Under jit, each world's controller state after two control steps holds the frames of
    its last ticks, with the gait clock at the number of ticks so far, and the targets it
    holds are the env's for its last action."""
    policy, params, assets = restored
    task = reach_task.with_lower_body_policy(make_system0_policy(reach_task, policy, params,
                                                                 assets))
    command = _command(0.72, velocity=(0.4, 0.0, 0.0))

    def episode(key):  # reset and two control steps walking forward, arms held: one program
        start = task.reset(key)
        action = start.info["last_action"].at[G1_LOCOMOTION_COMMANDS].set(command)
        return jax.lax.scan(lambda state, _: (task.step(state, action), None), start, None,
                            length=2)[0]

    state = jax.jit(jax.vmap(episode))(jax.random.split(jax.random.PRNGKey(0), 2))
    ticks = -(-2 * task.config.robot.n_substeps // task.config.physics_steps_per_system0)
    (controller,) = state.info["lower_body_state"]
    history = np.asarray(controller["history"]).reshape(2, assets["obs_history"],
                                                        ACTOR_FRAME.dim)
    phase = env.gait_phase({"step": jnp.asarray(ticks - 1), "command": command})
    np.testing.assert_allclose(history[:, -1, ACTOR_FRAME.slice("gait_phase")],
                               np.tile(np.asarray(gait.phase_features(phase)), (2, 1)),
                               atol=1e-5)
    want = jax.vmap(env.lower_body_target, in_axes=(None, 0))(command, controller["last_action"])
    np.testing.assert_allclose(np.asarray(state.info["lower_target"]), np.asarray(want),
                               atol=1e-5)
    assert np.isfinite(np.asarray(state.pipeline_state.qpos)).all()

