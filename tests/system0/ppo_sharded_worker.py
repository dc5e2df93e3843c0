"""Run in a subprocess with 8 simulated CPU devices: the toy PPO run loop on 8 devices, stopped
and resumed, against the one-device program; the layout of a sharded train state; per-world
models (as the G1 trains) stepped on 1 and on 8 devices; a learner-only resume's new worlds on
1 and on 8 devices; device counts that must be refused.

Usage: `ppo_sharded_worker.py OUT_DIR`. Writes OUT_DIR/arrays.npz (params, statistics and env
states, keyed by run and tree path) and prints one JSON line of metrics and layouts.
"""

import json
import os
import sys

# Started by tests/system0/test_ppo_sharded.py with the suite's flags; these when run alone.
os.environ.setdefault(
    "XLA_FLAGS",
    "--xla_force_host_platform_device_count=8 --xla_backend_optimization_level=0")

import dataclasses  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import PartitionSpec  # noqa: E402

from psi0_jax.configs.base import ConfigError  # noqa: E402
from psi0_jax.configs.ppo import PPOConfig  # noqa: E402
from psi0_jax.configs.rl import EvalConfig, RLConfig  # noqa: E402
from psi0_jax.envs.wrappers import WORLD_MODEL  # noqa: E402
from psi0_jax.runs.checkpoints import Checkpointer  # noqa: E402
from psi0_jax.runs.metrics import read_metrics  # noqa: E402
from psi0_jax.system0 import checkpoint as rl_checkpoint  # noqa: E402
from psi0_jax.system0 import ppo  # noqa: E402
from psi0_jax.system0 import train as rl_train  # noqa: E402
from psi0_jax.system0.environments import make_env  # noqa: E402
from psi0_jax.system0.toy_envs import (  # noqa: E402
    WorldParameterPointMass,
    randomize_max_accel,
)

SEED = 5
# 16 worlds, 4 updates; episodes of 6 steps end inside every rollout, so fresh resets, time
# limits and the per-episode metrics all take part. The KL-adaptive step size (state in the
# optimiser, adapted from a KL averaged over devices) must stay identical on every device.
CONFIG = PPOConfig(num_envs=16, unroll_length=8, episode_length=6, num_updates=4,
                   update_epochs=2, num_minibatches=2, learning_rate=3e-3, lr_schedule="adaptive_kl",
                   value_clip_eps=0.2, actor_hidden_sizes=(16,), critic_hidden_sizes=(16,))


def flat_tree(prefix, tree):
    return {f"{prefix}/{jax.tree_util.keystr(path)}": np.asarray(leaf)
            for path, leaf in jax.tree_util.tree_leaves_with_path(tree)}


def error_of(fn):
    try:
        fn()
    except ConfigError as error:
        return str(error)
    return None


def layout(leaf):
    return {"shards": len(leaf.addressable_shards),
            "shard_rows": [int(shard.data.shape[0]) if leaf.ndim else 1
                           for shard in leaf.addressable_shards],
            "devices": len(leaf.sharding.device_set),
            "replicated": bool(leaf.sharding.is_fully_replicated)}


def env_rollout(program, num_steps=10):
    """Reset and step the program's wrapped env with a fixed feedback policy (no randomness
    beyond the worlds' own), under `shard_map` when the program has a mesh."""

    def steps(state):
        def step(state, _):
            action = jnp.clip(state.obs["state"][:, :2], -1.0, 1.0)
            state = program.env.step(state, action)
            return state, state.reward

        return jax.lax.scan(step, state, None, length=num_steps)

    reset = program.env.reset
    if program.mesh is not None:
        # Two programs, as in PPO (init, then updates): a reset's constant leaves (zero rewards)
        # are the same on every device until the first step, which a scan carry cannot change.
        worlds = PartitionSpec(ppo.WORLD_AXIS)
        reset = jax.shard_map(reset, mesh=program.mesh, in_specs=(worlds,), out_specs=worlds)
        steps = jax.shard_map(steps, mesh=program.mesh, in_specs=(worlds,),
                              out_specs=(worlds, PartitionSpec(None, ppo.WORLD_AXIS)))
    world_keys = jax.random.split(jax.random.PRNGKey(SEED), CONFIG.num_envs)
    return jax.jit(steps)(jax.jit(reset)(world_keys))


def main():
    out_dir = sys.argv[1]
    assert jax.device_count() == 8, jax.devices()
    arrays, facts = {}, {}

    # 1. The reference: the whole run as one program on one device.
    run_dir = os.path.join(out_dir, "run")
    rl_config = RLConfig(name="sharded", env_name="point_mass", seed=SEED,
                         ppo=dataclasses.replace(CONFIG, num_devices=8),
                         evaluation=EvalConfig(at_end=False), run_dir=run_dir,
                         updates_per_call=1, log_every=1, checkpoint_every=2,
                         tensorboard=False, time_limit_s=1e-6)
    env = make_env(rl_config)
    state, metrics = ppo.make_train(env, CONFIG)(jax.random.PRNGKey(SEED))
    metrics = ppo.metrics_to_numpy(metrics)
    facts["reference_metrics"] = [
        rl_train.summarize_window([{name: value[i:i + 1] for name, value in metrics.items()}])
        for i in range(CONFIG.num_updates)]
    arrays |= flat_tree("reference/params", state.params)
    arrays |= flat_tree("reference/obs_stats", state.obs_stats)
    arrays |= flat_tree("reference/env_state", state.env_state)

    # 2. The run loop on 8 devices, stopped after its first update (any positive time limit is
    # past by then) and resumed to the end.
    facts["stopped_at"] = rl_train.train(rl_config).final_update
    rl_train.train(dataclasses.replace(rl_config, resume=True, time_limit_s=0.0))
    facts["records"] = read_metrics(os.path.join(run_dir, "metrics.jsonl"))
    ckpt = Checkpointer(os.path.join(run_dir, "checkpoints"), read_only=True)
    facts["checkpoint_steps"] = ckpt.all_steps()
    # The checkpoint holds whole arrays: it restores onto the mesh and onto one device alike.
    for devices in (8, 1):
        program = ppo.make_program(env, dataclasses.replace(CONFIG, num_devices=devices))
        abstract = jax.eval_shape(program.init, jax.random.PRNGKey(SEED))
        abstract = rl_train._abstract_on_device(abstract, program.state_shardings(abstract))
        restored = rl_checkpoint.restore_train_state(ckpt, abstract)
        facts[f"restored{devices}"] = {"update_step": int(restored.update_step),
                                       "env_state": layout(restored.env_state.obs["state"])}
        arrays |= flat_tree(f"resumed{devices}/params", restored.params)
        arrays |= flat_tree(f"resumed{devices}/obs_stats", restored.obs_stats)
        arrays |= flat_tree(f"resumed{devices}/env_state", restored.env_state)
    ckpt.close()

    # 3. Where the sharded program puts a fresh train state.
    program = ppo.make_program(env, dataclasses.replace(CONFIG, num_devices=8))
    state = jax.jit(program.init)(jax.random.PRNGKey(SEED))
    facts["init8"] = {"env_state": [layout(leaf) for leaf in jax.tree.leaves(state.env_state)],
                      "learner": [layout(leaf)["replicated"] for leaf in jax.tree.leaves(
                          (state.params, state.opt_state, state.obs_stats, state.key))]}

    # 4. Per-world models (domain randomisation, as the G1 trains): the wrapped env stepped on
    # 1 and on 8 devices; the models ride in the worlds' state, so they shard with them.
    for devices in (1, 8):
        program = ppo.make_program(WorldParameterPointMass(),
                                   dataclasses.replace(CONFIG, num_devices=devices),
                                   randomize_max_accel)
        env_state, rewards = env_rollout(program)
        arrays |= flat_tree(f"randomized{devices}/env_state", env_state)
        arrays[f"randomized{devices}/rewards"] = np.asarray(rewards)
        facts[f"randomized{devices}"] = layout(env_state.info[WORLD_MODEL]["max_accel"])

    # 5. A learner-only resume: new episodes restarted in the run's models, on 1 and on 8
    # devices, then one update run on them.
    for devices in (1, 8):
        program = ppo.make_program(WorldParameterPointMass(),
                                   dataclasses.replace(CONFIG, num_devices=devices),
                                   randomize_max_accel)
        init = jax.jit(program.init)
        key = jax.random.PRNGKey(SEED)
        worlds = rl_train.resume_worlds(program, init, key, 3)
        state, _ = jax.jit(program.run, static_argnums=1)(init(key).replace(env_state=worlds), 1)
        arrays |= flat_tree(f"restarted{devices}/worlds", worlds)
        arrays |= flat_tree(f"restarted{devices}/after_update", state.env_state)
        facts[f"restarted{devices}"] = layout(worlds.info[WORLD_MODEL]["max_accel"])

    # 6. Device counts that cannot work are refused before anything is traced.
    facts["errors"] = {
        "all_devices_uneven": error_of(lambda: ppo.make_program(
            env, dataclasses.replace(CONFIG, num_envs=12, num_devices=0))),
        "too_many": error_of(lambda: ppo.make_program(
            env, dataclasses.replace(CONFIG, num_devices=16))),
    }
    facts["all_devices"] = ppo.make_program(
        env, dataclasses.replace(CONFIG, num_devices=0)).num_devices

    np.savez(os.path.join(out_dir, "arrays.npz"), **arrays)
    print(json.dumps(facts))


if __name__ == "__main__":
    main()
