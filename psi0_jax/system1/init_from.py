"""Start a run from an earlier stage's weights: pretraining -> post-training -> fine-tuning.

`TrainConfig.init_from` names the run directory (or checkpoints folder) of the earlier stage.
Its EMA weights (the `params` item, what that stage would deploy) replace the fresh ones, with
one exception: when its action layout differs from this run's (task-space egodex48 pretraining
before joint-space g1_36 post-training), the layout-specific projections
(`mmdit.LAYOUT_SPECIFIC_PARAMS`) keep their fresh initialisation, because their input and output
dims mean something else now; the transformer trunk is kept as it is. With the same layout
(post-training before fine-tuning) everything is kept. The optimizer starts afresh either way:
a new stage has its own schedule.

The source is opened and checked (complete checkpoint, same model shape) before the new run
writes anything, so a typo in the path never costs a run directory.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax

from psi0_jax.configs.system1 import TrainConfig
from psi0_jax.runs import checkpoints
from psi0_jax.system1.mmdit import LAYOUT_SPECIFIC_PARAMS

Params = Any


@dataclasses.dataclass(frozen=True)
class InitSource:
    """An earlier stage's checkpoint, opened and checked against this run's model."""

    checkpoint_dir: str  # absolute path of the checkpoints folder
    step: int  # the newest complete step, the one whose weights are loaded
    action_layout: str  # layout that stage trained on


def open_init_source(config: TrainConfig) -> InitSource:
    """Find `config.init_from`'s newest checkpoint; refuse another model shape or layout-less
    assets with a CheckpointError naming the folder and the field."""
    directory = checkpoints.checkpoint_dir_of(config.init_from)
    ckpt = checkpoints.Checkpointer(directory, read_only=True)
    try:
        step = ckpt.latest_step()
        if step is None:
            raise checkpoints.CheckpointError(
                f"config field 'init_from': no complete checkpoint in {ckpt.directory}; train "
                "the earlier stage first, or pass --init-from '' to train from scratch"
            )
        assets = ckpt.restore_assets(step)
        saved = checkpoints.config_from_assets(assets, ckpt.directory)
        checkpoints.check_model_matches(saved.model, config.model, ckpt.directory)
        if "action_layout" not in assets:
            raise checkpoints.CheckpointError(f"{ckpt.directory}: assets item has no "
                                              "'action_layout' entry")
        return InitSource(ckpt.directory, step, str(assets["action_layout"]))
    finally:
        ckpt.close()


def _names(path: tuple[Any, ...]) -> tuple[str, ...]:
    return tuple(str(getattr(entry, "key", entry)) for entry in path)


def is_layout_specific(names: tuple[str, ...]) -> bool:
    return any(names[: len(prefix)] == prefix for prefix in LAYOUT_SPECIFIC_PARAMS)


def merge_for_layout(loaded: Params, fresh: Params, same_layout: bool) -> tuple[Params, list[str]]:
    """`loaded` with its layout-specific leaves taken from `fresh` unless `same_layout`;
    returns the merged tree and the "/"-joined paths of the leaves taken from `fresh`."""
    if same_layout:
        return loaded, []
    taken: list[str] = []

    def pick(path, old, new):
        names = _names(path)
        if is_layout_specific(names):
            taken.append("/".join(names))
            return new
        return old

    merged = jax.tree_util.tree_map_with_path(pick, loaded, fresh)
    missing = [p for p in LAYOUT_SPECIFIC_PARAMS
               if not any(t.split("/")[: len(p)] == list(p) for t in taken)]
    if missing:  # a renamed module would otherwise silently keep the old layout's weights
        raise KeyError(f"LAYOUT_SPECIFIC_PARAMS names {missing}, absent from the params tree")
    return merged, sorted(taken)


def initial_params(
    source: InitSource, config: TrainConfig, fresh: Params
) -> tuple[Params, dict[str, Any]]:
    """The params this run starts from, placed like `fresh`, and the record for its assets."""
    abstract = jax.tree.map(
        lambda leaf: jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=leaf.sharding), fresh
    )
    ckpt = checkpoints.Checkpointer(source.checkpoint_dir, read_only=True)
    try:
        loaded = ckpt.restore_params(abstract, source.step)
    finally:
        ckpt.close()
    params, reinitialised = merge_for_layout(
        loaded, fresh, same_layout=source.action_layout == config.data.action_layout
    )
    record = {
        "from": source.checkpoint_dir,
        "step": source.step,
        "action_layout": source.action_layout,
        "reinitialised": reinitialised,
    }
    return params, record
