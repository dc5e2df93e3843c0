"""System-2 in the closed loop: which feature source gives System-1 its context tokens, and what
the one jitted rollout needs from the host to run it (`--system2 text | oracle | qwen3_vl |
points3d`).

Every choice goes through the jittable `system2.features.System2Features.encode(params, images,
token_ids, scene)`, so the rollout has one code path for all of them:

- "text": the instruction's words through the checkpoint's own hashed stand-in
  (`TextTokenFeatures` over its `feature_source`), blind;
- "oracle": the same words, then the privileged scene token (`SceneTokenFeatures`): the task's
  scene state (`task.scene_state`: target and object positions) normalised with the checkpoint's
  scene statistics. What a System-1 trained with `data.scene_token` reads; it sees positions no
  camera measures, hence the name;
- "qwen3_vl": the head camera's frame, ray-cast inside the program (`envs.camera`), and the
  instruction through Qwen3-VL (`system2.qwen3_vl_features`);
- "points3d": the same frame and its z-depth, unprojected into 3D scene tokens, after the
  instruction's hashed words (`system2.points3d`).

The camera's visual randomisation (`CameraConfig.randomization`, `--visual-randomization`)
evaluates a camera-based policy on other colours, light and camera mounts than it was trained
on; for "points3d" the depth also carries the sensor's per-frame noise and dropout.

Strings never enter JAX: every instruction the task can draw is tokenized once on the host into a
table [I, L], padded to one of the source's buckets, and the program gathers each episode's row
by its instruction id. Only a source that reads images gets a camera, so the blind ones pay
nothing for it.

A checkpoint records the context it was trained on (its `feature_source` asset and, with a scene
token, its `scene` asset): `trained_choice` reads it back, and is what the loop uses unless told
otherwise. A System-1 trained on Qwen3-VL features (`data.feature_source qwen3_vl`) records the
System-2 config and the fingerprint of its weights; "qwen3_vl" rebuilds that System-2, refuses a
config that differs from it (naming the field) and weights whose fingerprint differs; a System-1
trained on points3d (`data.feature_source points3d`) is treated the same way by "points3d".
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from jaxtyping import Int

from psi0_jax.configs.camera import CameraConfig, VisualRandomizationConfig
from psi0_jax.configs.system2 import System2Config
from psi0_jax.data.normalize import NormStats
from psi0_jax.system1.inference import LoadedExpert
from psi0_jax.system2.features import (
    ConcatFeatures,
    SceneTokenFeatures,
    System2Features,
    TextTokenFeatures,
    params_fingerprint,
    source_needs_depth,
)
from psi0_jax.system2.sources import make_system2
from psi0_jax.system2.text_features import TextProjectionFeatures

SYSTEM2_CHOICES = ("text", "oracle", "qwen3_vl", "points3d")
# The choices that rebuild a System-2 from its config (the others reuse System-1's stand-in).
CONFIGURED_CHOICES = ("qwen3_vl", "points3d")
IMAGE_CHOICES = ("qwen3_vl", "points3d")  # the choices that read the head camera
# Rows the camera casts together (`CameraConfig.rows_per_block`) when the loop sizes the camera
# to the source: the largest divisor of the height up to this.
MAX_ROWS_PER_BLOCK = 8


class System2Error(ValueError):
    """A System-2 choice that the System-1 checkpoint cannot read."""


@dataclasses.dataclass(frozen=True)
class LoopSystem2:
    """A feature source with everything the rollout takes from the host."""

    choice: str  # one of SYSTEM2_CHOICES
    source: System2Features
    params: Any  # the source's arrays, an argument of the jitted rollout (never a constant)
    token_ids: Int[np.ndarray, "I L"]  # per task instruction, padded to one of source's buckets
    # "oracle": normalises the task's scene state as the checkpoint's training data was.
    scene_stats: NormStats | None = None
    normalization: str = "zscore"
    # The head camera's frames, for a source that reads images; None for a blind one. Frames of
    # another size than `source.image_hw` are resized inside the program.
    camera: CameraConfig | None = None

    @property
    def needs_images(self) -> bool:
        return self.camera is not None

    @property
    def needs_depth(self) -> bool:
        """The source also reads the camera's z-depth (points3d)."""
        return self.camera is not None and source_needs_depth(self.source)


def trained_choice(system1: LoadedExpert) -> str:
    """The System-2 a checkpoint was trained on: the source of the System-2 config it recorded
    ("qwen3_vl" or "points3d"), else the text stand-in, plus the scene token ("oracle") when
    `data.scene_token` was on."""
    if system1.system2 is not None:
        return system1.system2.source
    return "oracle" if system1.scene is not None else "text"


# Fields that may differ from the recorded System-2 config: where the weights are read from
# (a snapshot moves between machines; the fingerprint checks what was read) and the text
# stand-in's token count, which the VLM ignores.
UNCHECKED_SYSTEM2_FIELDS = ("model_dir", "num_tokens")


def resolve_system2_config(system1: LoadedExpert, config: System2Config | None = None,
                           model_dir: str = "", source: str = "qwen3_vl") -> System2Config:
    """The Qwen3-VL config the loop builds: the checkpoint's own, when it was trained on one
    (`config`, if given, must agree with it field by field, bar UNCHECKED_SYSTEM2_FIELDS, and
    may point model_dir elsewhere), else `config` or the default tiny preset. A `model_dir`
    (`--system2-model-dir`) then replaces the model_dir of that config and nothing else: the
    layer, image size, buckets, width, preset and prompt the checkpoint recorded stay, so
    only where its weights are read from changes, and the fingerprint check still decides
    whether they are the ones System-1 was trained on."""
    recorded = system1.system2
    if recorded is None:
        resolved = config or System2Config(source=source)
    elif config is None:
        resolved = recorded
    else:
        for field in dataclasses.fields(System2Config):
            if field.name in UNCHECKED_SYSTEM2_FIELDS:
                continue
            given, trained = getattr(config, field.name), getattr(recorded, field.name)
            if given != trained:
                raise System2Error(
                    f"config field 'system2.{field.name}': {given!r}, but System-1 was trained "
                    f"on System-2 with {field.name}={trained!r}; leave it to the checkpoint")
        resolved = dataclasses.replace(recorded, model_dir=config.model_dir or recorded.model_dir)
    return dataclasses.replace(resolved, model_dir=model_dir) if model_dir else resolved


def check_system2_weights(system1: LoadedExpert, params: Any, config: System2Config) -> None:
    """Refuse System-2 weights other than those the checkpoint was trained on."""
    if system1.system2_fingerprint is None:
        return
    found = params_fingerprint(params)
    if found != system1.system2_fingerprint:
        if config.source == "points3d":
            # Its weights are seeded, never loaded: another fingerprint means other code.
            raise System2Error(
                f"points3d System-2 built with system2.seed={config.seed} has fingerprint "
                f"{found}, but System-1 was trained on one with fingerprint "
                f"{system1.system2_fingerprint}: the point encoder changed since training")
        where = (f"system2.model_dir={config.model_dir!r}" if config.model_dir else
                 f"system2.preset={config.preset!r} with system2.seed={config.seed}")
        raise System2Error(
            f"System-2 weights from {where} have fingerprint {found}, but System-1 was trained "
            f"on weights with fingerprint {system1.system2_fingerprint}: point "
            "--system2-model-dir at the weights it was trained on")


def check_context_width(system1: LoadedExpert, source: System2Features, choice: str) -> None:
    """System-1 reads tokens of exactly its `model.context_dim`; refuse another width."""
    context_dim = system1.expert.model_config.context_dim
    if source.feature_dim != context_dim:
        raise System2Error(
            f"System-2 {choice!r} ({source.name}) gives {source.feature_dim}-dim tokens, but "
            f"System-1 reads {context_dim}-dim context (model.context_dim; it was trained on "
            f"{trained_choice(system1)!r} features, {_trained_source_name(system1)}): a System-1 "
            f"cannot read another source's features without retraining on them")


def _trained_source_name(system1: LoadedExpert) -> str:
    return system1.system2.source if system1.features is None else system1.features.name


def camera_for(image_hw: tuple[int, int], base: CameraConfig | None = None) -> CameraConfig:
    """`base` (default `CameraConfig()`) at the source's image size, so no resize is needed."""
    height, width = image_hw
    rows = math.gcd(height, MAX_ROWS_PER_BLOCK)
    return dataclasses.replace(base or CameraConfig(), width=width, height=height,
                               rows_per_block=rows)


def _text_source(system1: LoadedExpert, instructions: Sequence[str]) -> TextTokenFeatures:
    host = system1.features
    if not isinstance(host, TextProjectionFeatures):
        raise System2Error(f"System-1 was trained on {_trained_source_name(system1)!r} features, "
                           "which have no text stand-in; 'text' and 'oracle' need a System-1 "
                           "trained on the text_projection stand-in")
    return TextTokenFeatures(host, instructions)


def make_loop_system2(choice: str, system1: LoadedExpert, instructions: Sequence[str],
                      config: System2Config | None = None, camera: CameraConfig | None = None,
                      model_dir: str = "",
                      visual_randomization: VisualRandomizationConfig | None = None
                      ) -> LoopSystem2:
    """Build `choice` for `system1` over the task's `instructions`. `config` configures
    "qwen3_vl" or "points3d" (default: the checkpoint's recorded System-2, else
    `System2Config(source=choice)`: for qwen3_vl the tiny preset with random weights) and
    `model_dir` points Qwen3-VL at weights in
    another folder (`resolve_system2_config`); `camera` is the head camera's rendering
    (default: `CameraConfig()` at the source's `image_hw`), and `visual_randomization`, if
    given, replaces its `randomization` (refused, when it randomises anything, for a source
    that reads no images). Every refusal comes before the source's weights are loaded."""
    if choice not in SYSTEM2_CHOICES:
        raise System2Error(f"unknown System-2 {choice!r}; choose one of {SYSTEM2_CHOICES}")
    if model_dir and choice != "qwen3_vl":
        raise System2Error(
            f"--system2-model-dir {model_dir!r} gives Qwen3-VL weights, but System-2 is "
            f"{choice!r}, which reads none: pass --system2 qwen3_vl with it")
    if visual_randomization is not None:
        visual_randomization.validate("visual_randomization")
        if visual_randomization.enabled and choice not in IMAGE_CHOICES:
            raise System2Error(
                f"visual randomisation changes the camera's frames, but System-2 {choice!r} "
                f"reads no images: pass --system2 {' or '.join(IMAGE_CHOICES)} with it")
    instructions = tuple(instructions)
    if not instructions:
        raise System2Error("the task has no instructions to tokenize")
    scene_stats = None
    if choice in CONFIGURED_CHOICES:
        config = resolve_system2_config(system1, config, model_dir, source=choice)
        if config.source != choice:
            raise System2Error(f"--system2 {choice} with system2.source={config.source!r}")
        source = make_system2(config, instructions)
    else:
        source = _text_source(system1, instructions)
        if choice == "oracle":
            if system1.scene is None:
                raise System2Error(
                    "System-2 'oracle' appends the scene token, but this System-1 was trained "
                    "without one (data.scene_token off), so it has no scene statistics: use "
                    "'text', or a System-1 trained with data.scene_token")
            source = ConcatFeatures([source, SceneTokenFeatures(system1.scene)])
            scene_stats = system1.scene_stats
    check_context_width(system1, source, choice)
    params = source.init_params()
    if choice in CONFIGURED_CHOICES:
        check_system2_weights(system1, params, config)
    if source.needs_images:
        camera = camera or camera_for(source.image_hw)
        if visual_randomization is not None:
            camera = dataclasses.replace(camera, randomization=visual_randomization)
        camera.validate()
    else:
        camera = None
    return LoopSystem2(choice=choice, source=source, params=params,
                       token_ids=np.asarray(source.tokenize(instructions), np.int32),
                       scene_stats=scene_stats,
                       normalization=system1.config.data.normalization, camera=camera)
