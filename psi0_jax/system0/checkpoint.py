"""System-0's policy artefacts: what a PPO checkpoint holds and how a policy comes back out.

A run directory's `checkpoints/` folder (orbax, via `psi0_jax.runs.checkpoints.Checkpointer`)
holds, for every saved update, three items:

- `train_state`: the whole `ppo.TrainState` (params, optimiser moments, observation statistics,
  every world's env state and the run key), so a resumed run continues exactly where it stopped;
  its traced hyperparameters' names are listed in the assets (`hparams_fields`), and a
  checkpoint whose list differs from this code's is refused by name; with domain
  randomisation each world's model rides in its env state (`info["world_model"]`);
- `params`: the deployment `PolicyParams` (actor weights + the actor input's mean/std);
- `assets`: JSON with the resolved `RLConfig`, the env's name, observation shapes, action size
  and, for the G1, everything a task needs to run the policy as the env did: the controlled
  joints in action order with their default pose, the per-joint action scales, clip and
  reference pose (what an action means), the control period, the actor frame's layout and
  history, and the gait clock (frequency and the speed above which it runs).

`restore_policy(path)` rebuilds the networks from the assets alone (no env is constructed) and
returns the pure, deterministic `policy(params, obs) -> action`; `load_policy(path)` binds the
params into a jitted `policy_fn(obs) -> action`.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import flax
import jax
import jax.numpy as jnp
from brax.envs.base import Env
from brax.training.acme import running_statistics
from jaxtyping import Array

from psi0_jax.configs.base import from_dict, to_dict
from psi0_jax.configs.rl import RLConfig
from psi0_jax.envs.g1 import constants as c
from psi0_jax.envs.g1.interface import ACTOR_FRAME, COMMANDS
from psi0_jax.envs.g1.model import default_qpos, upper_body_pose
from psi0_jax.envs.g1.randomize import CONFIG_FIELDS
from psi0_jax.envs.wrappers import WORLD_MODEL, carries_world_models
from psi0_jax.runs.checkpoints import Checkpointer, CheckpointError, checkpoint_dir_of
from psi0_jax.runs.provenance import git_revision
from psi0_jax.system0.networks import ActorCritic, Observation, PolicyParams, make_actor_critic
from psi0_jax.system0.ppo import PPOHParams

ASSETS_FORMAT = "psi0_jax.system0.v1"  # bump when the assets' meaning changes

Policy = Callable[[PolicyParams, Observation], Array]

# The traced hyperparameters in the saved tree, recorded in the assets.
HPARAMS_FIELDS = tuple(f.name for f in dataclasses.fields(PPOHParams))


# ----------------------------------------------------------------------------------------------
# Assets
# ----------------------------------------------------------------------------------------------


def observation_shapes(env: Env) -> dict[str, list[int]] | list[int]:
    """One unbatched observation's shapes, traced abstractly (no compile, no physics)."""
    obs = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs
    if isinstance(obs, Mapping):
        return {name: list(leaf.shape) for name, leaf in obs.items()}
    return list(obs.shape)


def obs_spec_from_shapes(shapes: Mapping[str, Any] | list[int]) -> Observation:
    if isinstance(shapes, Mapping):
        return {name: jax.ShapeDtypeStruct(tuple(shape), jnp.float32)
                for name, shape in shapes.items()}
    return jax.ShapeDtypeStruct(tuple(shapes), jnp.float32)


def _g1_assets(env: Any) -> dict[str, Any]:
    """What a task needs to run the policy as the env does, by joint name (never by index):
    the actor's observation (frame layout, history, gait clock, the poses its joint positions
    are relative to) and what its actions mean (`interface.LowerBodyActions`)."""
    config = env.config
    addr = c.g1_addresses(env.mj_model)
    qpos0 = default_qpos(env.mj_model, config.robot)
    actions, clock = env.actions, env.gait_clock
    assets = {
        "controlled_joints": list(c.LOWER_BODY_JOINTS),
        "default_joint_pos": [float(x) for x in qpos0[addr.lower_qpos]],
        # g1_36 order, welded fingers included: a policy trained with robot.lock_fingers reads
        # the same 28 entries, so it runs on the full model.
        "default_upper_body_pos": [float(x) for x in upper_body_pose(env.mj_model, qpos0)[0]],
        # target = reference_pose(command) + action_scales * clip(action, +-action_clip).
        "action_scales": [float(x) for x in actions.scales],
        "action_clip": float(actions.clip),
        "reference_pose": actions.reference_kind,
        "ctrl_dt": float(env.dt),
        "obs_history": int(config.obs_history),
        "actor_frame": [[name, width] for name, width in ACTOR_FRAME.fields],
        "commands": [[name, width] for name, width in COMMANDS.fields],
        "gait_frequency": float(clock.frequency),
        "moving_threshold": float(clock.moving_threshold),
    }
    if actions.reference is not None:
        # Pelvis height of each tabulated squat: a task rebuilds the reference from its own
        # model and must find the same table, or its squats would differ from the trained ones.
        assets["reference_squat_heights"] = [float(x) for x in actions.reference.squat_heights]
    return assets


def make_assets(config: RLConfig, env: Env) -> dict[str, Any]:
    assets: dict[str, Any] = {
        "format": ASSETS_FORMAT,
        "config": to_dict(config),
        "env_name": config.env_name,
        "obs_shapes": observation_shapes(env),
        "action_size": int(env.action_size),
        "actor_obs_key": config.ppo.actor_obs_key,
        "hparams_fields": list(HPARAMS_FIELDS),
        "git_revision": git_revision(),  # of the code that saved this checkpoint
    }
    if config.env_name == "g1_locomotion":
        assets.update(_g1_assets(env))
    else:
        # The point mass has no joints; its two action dims are forces along x and y.
        assets["controlled_joints"] = ["force_x", "force_y"]
    return assets


def config_from_assets(assets: Mapping[str, Any], source: str) -> RLConfig:
    if assets.get("format") != ASSETS_FORMAT:
        raise CheckpointError(f"{source}: assets format is {assets.get('format')!r}, expected "
                              f"{ASSETS_FORMAT!r} (not a System-0 checkpoint?)")
    if "config" not in assets:
        raise CheckpointError(f"{source}: assets item has no 'config' entry")
    return from_dict(RLConfig, assets["config"])


# Fields that shape the saved arrays: a resume (or a restore) with different values cannot work.
_STRUCTURAL_PPO_FIELDS = ("num_envs", "actor_hidden_sizes", "critic_hidden_sizes",
                          "normalize_observations", "actor_obs_key", "critic_obs_key")


def _layout_diffs(saved: Mapping[str, Any], wanted: Mapping[str, Any],
                  ppo_fields: Sequence[str]) -> list[str]:
    """How two runs' assets differ in env, observation and action layout and `ppo_fields`."""
    diffs = [f"{key}: checkpoint has {saved.get(key)!r}, this run has {wanted.get(key)!r}"
             for key in ("env_name", "obs_shapes", "action_size")
             if saved.get(key) != wanted.get(key)]
    saved_ppo, wanted_ppo = saved["config"]["ppo"], wanted["config"]["ppo"]
    return diffs + [f"ppo.{name}: checkpoint has {saved_ppo.get(name)!r}, this run has "
                    f"{wanted_ppo.get(name)!r}" for name in ppo_fields
                    if _as_tuple(saved_ppo.get(name)) != _as_tuple(wanted_ppo.get(name))]


def check_resume_compatible(saved: Mapping[str, Any], wanted: Mapping[str, Any], source: str
                            ) -> None:
    """A resume may change cadence, length and loss weights, but not what the arrays mean."""
    diffs = _layout_diffs(saved, wanted, _STRUCTURAL_PPO_FIELDS)
    saved_ppo, wanted_ppo = saved["config"]["ppo"], wanted["config"]["ppo"]
    if wanted.get("env_name") == "g1_locomotion":
        # Welded fingers change the shape of every world's physics state.
        locks = [assets["config"]["g1"]["robot"].get("lock_fingers", False)
                 for assets in (saved, wanted)]
        if locks[0] != locks[1]:
            diffs.append(f"g1.robot.lock_fingers: checkpoint has {locks[0]!r}, this run has "
                         f"{locks[1]!r}")
    # The KL-adaptive schedule keeps its step size in the optimiser state; the others do not.
    adaptive = [cfg.get("lr_schedule") == "adaptive_kl" for cfg in (saved_ppo, wanted_ppo)]
    if adaptive[0] != adaptive[1]:
        diffs.append(f"ppo.lr_schedule: checkpoint has {saved_ppo.get('lr_schedule')!r}, this "
                     f"run has {wanted_ppo.get('lr_schedule')!r} (only one keeps its step size "
                     "in the optimiser state)")
    if diffs:
        raise CheckpointError(f"{source}: cannot resume, the checkpoint was made for another "
                              "setup:\n  " + "\n  ".join(diffs))


def model_draw_changes(saved: Mapping[str, Any], wanted: Mapping[str, Any]) -> list[str]:
    """How this run would draw its worlds' randomised models differently from the run that
    saved `saved` (both assets): models restored from that checkpoint are then not this run's."""
    if saved.get("env_name") != "g1_locomotion" or wanted.get("env_name") != "g1_locomotion":
        return []  # the toy envs' randomisation has no settings

    ranges = [assets["config"]["g1"]["randomization"] for assets in (saved, wanted)]
    return [f"g1.randomization.{name}: checkpoint has {ranges[0].get(name)!r}, this run has "
            f"{ranges[1].get(name)!r}"
            for name in CONFIG_FIELDS
            if _as_tuple(ranges[0].get(name)) != _as_tuple(ranges[1].get(name))]


def _as_tuple(value: Any) -> Any:
    return tuple(value) if isinstance(value, list) else value


# ----------------------------------------------------------------------------------------------
# Saving and restoring the train state
# ----------------------------------------------------------------------------------------------


def _without_empty_arrays(tree: Any) -> Any:
    """Zero-size leaves as None (an empty subtree). Orbax refuses to save zero-size arrays, and
    an mjx.Data has several (`act`, `mocap_pos`, ... on a model without them)."""
    return jax.tree.map(lambda leaf: None if leaf.size == 0 else leaf, tree)


def _with_empty_arrays(stored: Any, abstract: Any) -> Any:
    """Put zeros back where `_without_empty_arrays` left None. Flattening skips None, so the
    stored leaves line up with the non-empty leaves of `abstract`, in order."""
    leaves, treedef = jax.tree.flatten(abstract)
    stored_leaves = iter(jax.tree.leaves(stored))
    # Placed like the restored leaves, so a sharded train state stays on one mesh.
    full = [jnp.zeros(leaf.shape, leaf.dtype, device=getattr(leaf, "sharding", None))
            if leaf.size == 0 else next(stored_leaves)
            for leaf in leaves]
    return treedef.unflatten(full)


def save_checkpoint(ckpt: Checkpointer, update: int, train_state: Any, policy_params: Any,
                    assets: dict[str, Any], with_worlds: bool = True) -> None:
    """Save one update. `with_worlds=False` leaves the worlds' env state out of `train_state`
    (recorded as `assets["worlds_saved"]`), so the checkpoint holds the learner alone."""
    if not with_worlds:
        train_state = train_state.replace(env_state=None)
    models = with_worlds and carries_world_models(train_state.env_state)
    ckpt.save(update, _without_empty_arrays(train_state), policy_params,
              {**assets, "worlds_saved": with_worlds, "world_models_in_state": models})


def worlds_saved(assets: Mapping[str, Any]) -> bool:
    """Whether a checkpoint's train state holds the worlds (False: the learner alone)."""
    return bool(assets["worlds_saved"])


def _target_for_saved_worlds(directory: str, abstract_state: Any, assets: Mapping[str, Any],
                             fresh_worlds: Callable[[], Any] | None,
                             models_changed: Sequence[str]) -> tuple[Any, bool]:
    """The restore target for what the checkpoint holds of the worlds, and whether its worlds
    are this program's (False: the caller supplies `fresh_worlds()`)."""
    with_worlds = worlds_saved(assets)
    saved_models = bool(assets["world_models_in_state"])
    wanted_models = carries_world_models(abstract_state.env_state)
    if with_worlds and saved_models and not wanted_models:
        raise CheckpointError(f"{directory}: the checkpoint's worlds carry randomised models "
                              f"(info[{WORLD_MODEL!r}]) and this program's do not; resume with "
                              "domain randomisation on, or from a checkpoint saved without its "
                              "worlds")
    models_missing = wanted_models and not saved_models
    models_stale = with_worlds and saved_models and wanted_models and bool(models_changed)
    if with_worlds and not models_missing and not models_stale:
        return abstract_state, True
    if fresh_worlds is None:
        if not with_worlds:
            what = "the checkpoint holds the learner without its worlds"
        elif models_missing:
            what = ("the checkpoint's worlds were saved without their randomised models "
                    f"(info[{WORLD_MODEL!r}])")
        else:
            what = ("the checkpoint's worlds were drawn under other randomisation settings ("
                    + "; ".join(models_changed) + ")")
        raise CheckpointError(f"{directory}: {what}; pass fresh_worlds to start new episodes")
    if not with_worlds:
        return abstract_state.replace(env_state=None), False
    if models_stale:
        # The saved models came from the old ranges: new worlds, drawn from this run's.
        warnings.warn(f"{directory}: the randomisation settings changed ("
                      + "; ".join(models_changed) + "); restoring the learner into new worlds "
                      "drawn under this run's settings", stacklevel=3)
        return abstract_state, False  # the saved worlds are read, then replaced
    # Saved without randomisation: the worlds lack the models this program carries in them,
    # so only the learner carries over.
    warnings.warn(f"{directory}: the checkpoint's worlds carry no randomised models (saved "
                  "without domain randomisation); restoring the learner into new episodes",
                  stacklevel=3)
    info = abstract_state.env_state.info
    return abstract_state.replace(env_state=abstract_state.env_state.replace(
        info={key: value for key, value in info.items() if key != WORLD_MODEL})), False


def restore_train_state(ckpt: Checkpointer, abstract_state: Any, step: int | None = None,
                        fresh_worlds: Callable[[], Any] | None = None,
                        assets: Mapping[str, Any] | None = None,
                        models_changed: Sequence[str] = ()) -> Any:
    """The train state onto `abstract_state` (ShapeDtypeStructs with shardings). For a
    checkpoint saved without its worlds, or whose worlds lack the randomised models this
    program carries in them (saved without randomisation), or whose models were drawn under other
    settings (`models_changed`, from `model_draw_changes`), `fresh_worlds()` must supply their
    env state. `assets` are that checkpoint's, where the caller has read them already."""
    assets = ckpt.restore_assets(step) if assets is None else assets
    abstract_state, worlds_restored = _target_for_saved_worlds(
        ckpt.directory, abstract_state, assets, fresh_worlds, models_changed)
    saved_fields = tuple(assets["hparams_fields"])
    if saved_fields != HPARAMS_FIELDS:
        raise CheckpointError(f"{ckpt.directory}: assets field hparams_fields is "
                              f"{list(saved_fields)}, expected {list(HPARAMS_FIELDS)}")
    stored = ckpt.restore_train_state(_without_empty_arrays(abstract_state), step)
    state = _with_empty_arrays(stored, abstract_state)
    return state if worlds_restored else state.replace(env_state=fresh_worlds())


# What the learner's arrays are shaped by: a warm start may change everything else.
_LEARNER_PPO_FIELDS = ("actor_hidden_sizes", "critic_hidden_sizes", "activation",
                       "normalize_observations", "actor_obs_key", "critic_obs_key")
_LEARNER_FIELDS = ("params", "obs_stats")


def warm_start(state: Any, source: str, wanted: Mapping[str, Any]) -> Any:
    """`state`, a fresh run's train state, with the actor, critic and observation statistics
    of the newest checkpoint under `source` (a run directory or its `checkpoints/` folder);
    its optimiser, update count, worlds and key stay the fresh run's. `wanted`: this run's
    assets, against which the checkpoint's observation and action layout and network shapes
    are checked. A policy export holds no critic and is refused."""
    directory = checkpoint_dir_of(source)
    if not os.path.isdir(directory):
        raise CheckpointError(f"init_from: {source} is not a directory")
    ckpt = Checkpointer(directory, read_only=True)
    try:
        step = ckpt.latest_step()
        if step is None:
            raise CheckpointError(f"init_from: no complete checkpoint in {directory}")
        saved = ckpt.restore_assets(step)
        diffs = _layout_diffs(saved, wanted, _LEARNER_PPO_FIELDS)
        if diffs:
            raise CheckpointError(f"init_from: {directory} step {step} was trained with other "
                                  "networks or observations:\n  " + "\n  ".join(diffs))
        if not ckpt.has_item("train_state", step):
            raise CheckpointError(f"init_from: {directory} step {step} holds a policy only (an "
                                  "export); a warm start needs a training run's checkpoint, "
                                  "which also holds the critic")
        stored = ckpt.restore_as_saved("train_state", step)
    finally:
        ckpt.close()
    return state.replace(**{name: _fit_saved(getattr(state, name), stored[name],
                                             f"{directory} step {step}: train_state.{name}")
                            for name in _LEARNER_FIELDS})


def _fit_saved(target: Any, stored: Any, source: str) -> Any:
    """`stored` (the saved tree as dicts) in `target`'s structure, shapes and shardings."""
    try:
        restored = flax.serialization.from_state_dict(target, stored)
    except (KeyError, ValueError) as error:
        raise CheckpointError(f"{source} does not fit this run's tree ({error})") from error
    paths = jax.tree_util.tree_flatten_with_path(target)[0]
    for (path, want), got in zip(paths, jax.tree.leaves(restored), strict=True):
        if tuple(want.shape) != tuple(jnp.shape(got)):
            raise CheckpointError(f"{source}{jax.tree_util.keystr(path)}: saved shape "
                                  f"{tuple(jnp.shape(got))}, this run expects {tuple(want.shape)}")
    return jax.tree.map(lambda want, got: jax.device_put(jnp.asarray(got, want.dtype),
                                                         want.sharding), target, restored)


# ----------------------------------------------------------------------------------------------
# Restoring the policy
# ----------------------------------------------------------------------------------------------


def networks_from_assets(assets: Mapping[str, Any], source: str = "assets") -> ActorCritic:
    config = config_from_assets(assets, source)
    return make_actor_critic(obs_spec_from_shapes(assets["obs_shapes"]),
                             int(assets["action_size"]), config.ppo)


def abstract_policy_params(networks: ActorCritic, obs_spec: Observation) -> PolicyParams:
    """Shapes and dtypes of the deployment params, placed on the default device (orbax needs a
    sharding to restore onto)."""

    def build(key):
        zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), obs_spec)
        params = networks.init(key, zeros)
        stats = running_statistics.init_state(networks.normalizer_inputs(obs_spec))
        return networks.policy_params(params, stats)

    sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return jax.tree.map(lambda leaf: jax.ShapeDtypeStruct(leaf.shape, leaf.dtype,
                                                          sharding=sharding),
                        jax.eval_shape(build, jax.random.PRNGKey(0)))


def make_policy(networks: ActorCritic) -> Policy:
    """The pure deployment function: deterministic action tanh(loc) in [-1, 1]."""

    def policy(params: PolicyParams, obs: Observation) -> Array:
        return networks.policy(params, obs, deterministic=True)

    return policy


# Trained policies that ship inside the package (`system0.export` output, one folder per name),
# so that a machine without a GPU runs a walking System-0 without training one.
SHIPPED_POLICIES_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "policies")
# The shipped policy the demo's closed loop walks on, and the `--system0` word that asks for
# the tasks' scripted stance instead of a policy.
DEFAULT_POLICY = "g1_walk"
STANCE = "stance"


def lower_body_choice(value: str | None) -> str | None:
    """A `--system0` value as the pipeline takes it: None for the scripted stance (`STANCE`),
    else the run directory, export or shipped name to load."""
    return None if value in (None, STANCE) else value


def shipped_policies() -> tuple[str, ...]:
    """Names of the policies shipped with the package (`--system0 NAME`)."""
    if not os.path.isdir(SHIPPED_POLICIES_DIR):
        return ()
    return tuple(sorted(name for name in os.listdir(SHIPPED_POLICIES_DIR)
                        if os.path.isdir(os.path.join(SHIPPED_POLICIES_DIR, name))
                        and not name.startswith((".", "_"))))


def policy_path(path_or_name: str) -> str:
    """A run or export directory as given, else the shipped policy of that name; refuses a
    string that is neither, listing the shipped names."""
    if os.path.exists(path_or_name):
        return path_or_name
    if path_or_name in shipped_policies():
        return os.path.join(SHIPPED_POLICIES_DIR, path_or_name)
    raise CheckpointError(f"System-0 policy {path_or_name!r} is neither a directory nor a "
                          f"shipped policy (shipped: {list(shipped_policies())})")


def restore_policy(path: str, step: int | None = None
                   ) -> tuple[Policy, PolicyParams, dict[str, Any]]:
    """(pure `policy(params, obs)`, its params, the assets) from a run directory, its
    `checkpoints/` folder, an export or the name of a shipped policy (`shipped_policies`);
    `step=None` takes the newest complete checkpoint."""
    directory = checkpoint_dir_of(policy_path(path))
    ckpt = Checkpointer(directory, read_only=True)
    try:
        step = ckpt.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no complete checkpoint in {directory}")
        assets = ckpt.restore_assets(step)
        networks = networks_from_assets(assets, directory)
        abstract = abstract_policy_params(networks, obs_spec_from_shapes(assets["obs_shapes"]))
        params = ckpt.restore_params(abstract, step)
    finally:
        ckpt.close()
    return make_policy(networks), params, {**assets, "checkpoint_step": int(step)}


def load_policy(path: str, step: int | None = None
                ) -> tuple[Callable[[Observation], Array], dict[str, Any]]:
    """(`policy_fn(obs) -> action`, jitted with the params bound; the assets). `obs` may be one
    observation or a batch (the networks broadcast over leading axes)."""
    policy, params, assets = restore_policy(path, step)
    return functools.partial(jax.jit(policy), params), assets
