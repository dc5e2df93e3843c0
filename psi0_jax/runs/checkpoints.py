"""Orbax checkpoints with three items, as DESIGN.md asks:

- `train_state`: everything a resume needs (step, params, EMA, optimizer moments);
- `params`: the EMA weights alone, what inference loads;
- `assets`: JSON with the resolved config, normalisation statistics and action layout, so that
  evaluation rebuilds the model from the checkpoint directory alone. `norm_stats` normalises
  the states (proprio) and `action_norm_stats` the actions (equal for task-space data).

Orbax writes each step into a temporary folder and renames it when complete, so a kill in the
middle of a save leaves the previous checkpoint as the newest one that restores.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import jax
import orbax.checkpoint as ocp

from psi0_jax.configs.base import from_dict
from psi0_jax.configs.system1 import MMDiTConfig, TrainConfig
from psi0_jax.data.normalize import NormStats
from psi0_jax.system2.scene_features import SceneProjection

ITEMS = ("train_state", "params", "assets")


class CheckpointError(ValueError):
    """A checkpoint is missing, incomplete, or does not match what the caller expects (a bad
    input, like a broken data file: the commands report it in one line)."""


class Checkpointer:
    def __init__(self, directory: str, keep: int = 3, read_only: bool = False):
        self.directory = os.path.abspath(directory)
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep, create=not read_only, read_only=read_only,
            enable_async_checkpointing=False,
        )
        self._manager = ocp.CheckpointManager(self.directory, options=options, item_names=ITEMS)

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self._manager.all_steps())

    def save(self, step: int, train_state: Any, params: Any, assets: dict[str, Any]) -> None:
        self._manager.save(
            step,
            args=ocp.args.Composite(
                train_state=ocp.args.StandardSave(train_state),
                params=ocp.args.StandardSave(params),
                assets=ocp.args.JsonSave(assets),
            ),
        )
        self._manager.wait_until_finished()

    def _step_or_latest(self, step: int | None) -> int:
        step = self.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no complete checkpoint in {self.directory}")
        return step

    @staticmethod
    def _restore(abstract: Any) -> ocp.args.StandardRestore:
        # Leaves without a sharding take the saved one; where the saving devices do not exist
        # here (a checkpoint of a multi-process run, evaluated in one process), they land on
        # this process's first device instead of failing.
        return ocp.args.StandardRestore(
            abstract, fallback_sharding=jax.sharding.SingleDeviceSharding(jax.local_devices()[0]))

    def restore_assets(self, step: int | None = None) -> dict[str, Any]:
        step = self._step_or_latest(step)
        restored = self._manager.restore(step, args=ocp.args.Composite(assets=ocp.args.JsonRestore()))
        return dict(restored["assets"])

    def restore_train_state(self, abstract_state: Any, step: int | None = None) -> Any:
        """Restore onto `abstract_state` (shapes, dtypes and shardings from jax.eval_shape)."""
        return self._restore_item("train_state", abstract_state, step)

    def restore_params(self, abstract_params: Any, step: int | None = None) -> Any:
        return self._restore_item("params", abstract_params, step)

    def has_item(self, item: str, step: int | None = None) -> bool:
        """Whether a step holds `item` (an export keeps the policy params alone)."""
        return os.path.isdir(os.path.join(self.directory, str(self._step_or_latest(step)), item))

    def restore_as_saved(self, item: str, step: int | None = None) -> Any:
        """`item` in the saved tree's own structure (nested dicts of arrays), for callers that
        take only part of it into a tree of their own."""
        step = self._step_or_latest(step)
        # The target comes from the saved metadata, on this process's first device: a restore
        # without one refuses a checkpoint saved on other devices (a GPU run read on a CPU).
        metadata = self._saved_metadata(item, step)
        device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        abstract = jax.tree.map(
            lambda leaf: jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=device), metadata)
        restored = self._manager.restore(
            step, args=ocp.args.Composite(**{item: ocp.args.StandardRestore(abstract)}))
        return restored[item]

    def _saved_metadata(self, item: str, step: int) -> Any:
        """The saved tree of `item` with array metadata (shape, dtype) at its leaves."""
        return ocp.StandardCheckpointer().metadata(
            os.path.join(self.directory, str(step), item)).item_metadata.tree

    def _restore_item(self, item: str, abstract: Any, step: int | None) -> Any:
        step = self._step_or_latest(step)
        try:
            restored = self._manager.restore(
                step, args=ocp.args.Composite(**{item: self._restore(abstract)}))
        except ValueError as error:
            # Orbax's word for a tree or shape that differs from the saved one.
            raise CheckpointError(
                f"{self.directory}: step {step}'s {item!r} does not fit what this program "
                f"expects ({self._mismatch(item, abstract, step) or _first_line(error)})"
            ) from error
        return restored[item]

    def _mismatch(self, item: str, abstract: Any, step: int) -> str | None:
        """Which arrays differ between the saved `item` and `abstract`, by name; None where
        the saved tree's metadata cannot be read."""
        try:
            saved_tree = self._saved_metadata(item, step)
        except Exception:  # noqa: BLE001 - a best-effort message only
            return None
        saved, wanted = _shapes_by_name(saved_tree), _shapes_by_name(abstract)
        parts = []
        if missing := sorted(set(wanted) - set(saved)):
            parts.append("not in the checkpoint: " + ", ".join(missing[:5]))
        if extra := sorted(set(saved) - set(wanted)):
            parts.append("only in the checkpoint: " + ", ".join(extra[:5]))
        parts += [f"{name}: saved {saved[name]}, expected {wanted[name]}"
                  for name in sorted(set(saved) & set(wanted)) if saved[name] != wanted[name]][:5]
        return "; ".join(parts) or None

    def close(self) -> None:
        self._manager.close()


def _shapes_by_name(tree: Any) -> dict[str, tuple[int, ...]]:
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {jax.tree_util.keystr(path, simple=True, separator="."): tuple(leaf.shape)
            for path, leaf in leaves if hasattr(leaf, "shape")}


def _first_line(error: Exception) -> str:
    text = str(error).strip()
    return text.splitlines()[0] if text else repr(error)


def checkpoint_dir_of(path: str) -> str:
    """Accept a run directory or its `checkpoints/` folder."""
    candidate = os.path.join(path, "checkpoints")
    return candidate if os.path.isdir(candidate) else path


def config_from_assets(assets: dict[str, Any], source: str) -> TrainConfig:
    if "config" not in assets:
        raise CheckpointError(f"{source}: assets item has no 'config' entry")
    return from_dict(TrainConfig, assets["config"])


def check_model_matches(saved: MMDiTConfig, wanted: MMDiTConfig, source: str) -> None:
    """Shape-relevant fields must agree before restoring weights onto a model."""
    numerics = {"dtype", "attention_impl", "remat"}  # may differ between train and eval
    diffs = [
        f"model.{f.name}: checkpoint has {getattr(saved, f.name)!r}, config asks {getattr(wanted, f.name)!r}"
        for f in dataclasses.fields(MMDiTConfig)
        if f.name not in numerics and getattr(saved, f.name) != getattr(wanted, f.name)
    ]
    if diffs:
        raise CheckpointError(f"{source}: checkpoint does not match the model config:\n  " +
                              "\n  ".join(diffs))


def check_layout_matches(assets: dict[str, Any], expected_layout: str, source: str) -> None:
    saved = assets.get("action_layout")
    if saved != expected_layout:
        raise CheckpointError(
            f"{source}: checkpoint was trained on action layout {saved!r}, but {expected_layout!r} "
            "was asked for; post-train it on that layout first"
        )


def stats_from_assets(assets: dict[str, Any], source: str) -> tuple[NormStats, NormStats]:
    """(state_stats, action_stats) of a checkpoint."""
    for field in ("norm_stats", "action_norm_stats"):
        if field not in assets:
            raise CheckpointError(f"{source}: assets item has no {field!r} entry")
    try:
        state = NormStats.from_json_dict(assets["norm_stats"])
        action = NormStats.from_json_dict(assets["action_norm_stats"])
    except ValueError as err:
        raise CheckpointError(f"{source}: unreadable normalisation statistics: {err}") from err
    return state, action


def scene_from_assets(assets: dict[str, Any], source: str
                      ) -> tuple[NormStats | None, SceneProjection | None]:
    """(scene_stats, scene_projection) of a checkpoint trained with a scene token, else
    (None, None)."""
    if assets.get("scene") is None:
        return None, None
    try:
        stats = NormStats.from_json_dict(assets["scene"]["stats"])
        projection = SceneProjection.from_json_dict(assets["scene"]["projection"])
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"{source}: unreadable scene-token assets: {err!r}") from err
    if stats.dim != projection.scene_dim:
        raise CheckpointError(f"{source}: scene statistics have {stats.dim} dims, its "
                              f"projection takes {projection.scene_dim}")
    return stats, projection
