"""Load a System-1 checkpoint from its directory alone and act with it.

Everything needed (config, normalisation statistics, action layout, feature source) comes from
the checkpoint's `assets` item, so a checkpoint moved to another machine still evaluates. States
go in with the state statistics and actions come out with the action statistics (the same ones
for task-space checkpoints).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from psi0_jax.configs.base import from_dict
from psi0_jax.configs.system1 import TrainConfig
from psi0_jax.configs.system2_source import System2Config
from psi0_jax.data.layouts import ActionLayout, get_layout
from psi0_jax.data.normalize import NormStats, normalize, unnormalize
from psi0_jax.runs import checkpoints
from psi0_jax.system1.action_expert import ActionExpert, Observation
from psi0_jax.system2.scene_features import SceneProjection
from psi0_jax.system2.text_features import FeatureSource, make_feature_source


@dataclasses.dataclass(frozen=True)
class LoadedExpert:
    expert: ActionExpert
    params: Any
    config: TrainConfig
    state_stats: NormStats  # normalises the proprio states fed in
    action_stats: NormStats  # un-normalises the sampled actions
    layout: ActionLayout
    # The host text stand-in; None for a checkpoint trained on a System-2 that reads the camera
    # (`system2` then says which), whose context only the closed loop can compute.
    features: FeatureSource | None
    step: int
    # The scene token (both or neither): environment-state stats and the frozen projection.
    scene_stats: NormStats | None = None
    scene: SceneProjection | None = None
    # The System-2 config trained on with data.feature_source='qwen3_vl' and the fingerprint of
    # its weights (both or neither): the closed loop rebuilds it and checks the weights.
    system2: System2Config | None = None
    system2_fingerprint: str | None = None

    @property
    def context_dim(self) -> int:
        """Width of the context tokens this System-1 was trained on."""
        return self.expert.model_config.context_dim

    @property
    def chunk_len(self) -> int:
        return self.config.data.chunk_len

    def observe(self, instructions: list[str], states: Float[np.ndarray, "b d"],
                scene_states: Float[np.ndarray, "b s"] | None = None) -> Observation:
        """Raw states in this checkpoint's layout + instructions (+ raw scene states, for a
        checkpoint trained with the scene token) -> a model observation."""
        if states.shape[-1] != self.layout.dim:
            raise ValueError(f"states have {states.shape[-1]} dims; layout {self.layout.name!r} "
                             f"has {self.layout.dim}")
        if self.features is None:
            raise ValueError(f"this checkpoint was trained on System-2 "
                             f"{self.system2.source!r} features of the head camera's frames, "
                             "which host instructions alone cannot give; run it in the closed "
                             "loop (--system2 qwen3_vl)")
        tokens, masks = zip(*(self.features(text) for text in instructions), strict=True)
        tokens, masks = np.stack(tokens), np.stack(masks)
        if self.scene is not None:
            if scene_states is None:
                raise ValueError("this checkpoint was trained with a scene token: pass "
                                 f"scene_states [b, {self.scene.scene_dim}]")
            scene_token = self.scene_token(np.asarray(scene_states, np.float32))
            tokens = np.concatenate([tokens, scene_token[:, None]], axis=1)
            masks = np.concatenate([masks, np.ones((len(masks), 1), bool)], axis=1)
        proprio = np.zeros((len(states), self.expert.model_config.proprio_dim), np.float32)
        proprio[:, : self.layout.dim] = normalize(states, self.state_stats,
                                                   self.config.data.normalization)
        return {"context_tokens": jnp.asarray(tokens, jnp.float32),
                "context_mask": jnp.asarray(masks), "proprio": jnp.asarray(proprio)}

    def scene_token(self, scene_states):
        """Raw scene states [..., S] (numpy or jax) -> the scene context token [..., C]."""
        if self.scene is None:
            raise ValueError("this checkpoint was trained without a scene token")
        return self.scene(normalize(scene_states, self.scene_stats,
                                    self.config.data.normalization))

    def act(self, observation: Observation, key: jax.Array,
            num_steps: int | None = None) -> Float[Array, "b h d"]:
        """Sample a chunk and return it in the layout's physical units."""
        normalised = self.sample_normalised(observation, key, num_steps)
        return self.to_physical(normalised)

    def sample_normalised(self, observation: Observation, key: jax.Array,
                          num_steps: int | None = None) -> Float[Array, "b h a"]:
        return _sample(self.expert, self.params, observation, key, self.chunk_len,
                       self.config.flow.num_sample_steps if num_steps is None else num_steps)

    def to_physical(self, normalised: Float[Array, "b h a"]) -> Float[np.ndarray, "b h d"]:
        real = np.asarray(normalised)[..., : self.layout.dim]
        return unnormalize(real, self.action_stats, self.config.data.normalization)


@functools.partial(jax.jit, static_argnums=(0, 4))
def _sample(expert, params, observation, key, chunk_len, num_steps):
    return expert.sample(params, observation, key, chunk_len, num_steps)


def load_action_expert(
    path: str, expected_layout: str | None = None, step: int | None = None,
    paired_streams: bool | None = None,
) -> LoadedExpert:
    """`path` is a run directory or its checkpoints folder; with `expected_layout`, a checkpoint
    trained on another action layout is refused (CheckpointError naming both).

    The weights come back in the layout sampling runs (`ActionExpert.sampling_layout`: blocks
    unrolled and, with paired-stream sampling, the streams stacked), converted once here rather
    than per chunk. `paired_streams` overrides the checkpoint's `model.paired_stream_sampling`
    (the same function either way: pairing halves the kernels of batch-1 sampling, and pads the
    action tokens to the context's length, which costs FLOPs at large batch)."""
    ckpt = checkpoints.Checkpointer(checkpoints.checkpoint_dir_of(path), read_only=True)
    try:
        assets = ckpt.restore_assets(step)
        if expected_layout is not None:
            checkpoints.check_layout_matches(assets, expected_layout, ckpt.directory)
        config = checkpoints.config_from_assets(assets, ckpt.directory)
        expert = ActionExpert(config.model, config.flow)
        abstract = jax.eval_shape(
            lambda k: expert.init(k, config.data.chunk_len, config.data.model_context_tokens),
            jax.random.key(0),
        )
        params = ckpt.restore_params(abstract, step)
        if paired_streams is not None:
            expert = dataclasses.replace(expert, model_config=dataclasses.replace(
                config.model, paired_stream_sampling=paired_streams))
        expert, params = expert.sampling_layout(params)
        state_stats, action_stats = checkpoints.stats_from_assets(assets, ckpt.directory)
        scene_stats, scene = checkpoints.scene_from_assets(assets, ckpt.directory)
        feature_info = assets["feature_source"]
        features, system2, fingerprint = None, None, None
        if "system2" in feature_info:
            try:
                system2 = from_dict(System2Config, feature_info["system2"])
                fingerprint = str(feature_info["fingerprint"])
            except (KeyError, TypeError, ValueError) as err:
                raise checkpoints.CheckpointError(
                    f"{ckpt.directory}: unreadable System-2 asset feature_source: {err!r}"
                ) from err
        else:
            features = make_feature_source(feature_info["name"], feature_info["num_tokens"],
                                           feature_info["feature_dim"], seed=feature_info["seed"])
        return LoadedExpert(
            expert=expert, params=params, config=config,
            state_stats=state_stats, action_stats=action_stats,
            layout=get_layout(assets["action_layout"]), features=features,
            step=int(assets.get("step", ckpt.latest_step())),
            scene_stats=scene_stats, scene=scene, system2=system2,
            system2_fingerprint=fingerprint,
        )
    finally:
        ckpt.close()
