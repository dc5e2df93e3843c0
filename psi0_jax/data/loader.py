"""Action-chunk batches from demonstrations, on the host, in numpy.

A sample is a window of one episode starting at frame t: the proprioceptive state at t and an
action chunk of H = `chunk_len` vectors, both normalised and zero-padded to MAX_ACTION_DIM with a
mask marking the layout's dims. Two kinds of data give the chunk differently:
- task space (EgoDex, egodex48): there are only poses, so the actions are the next H states
  (t+1 .. t+H) and one NormStats fits proprio and actions (they are the same kind of vector).
  Only windows whose H + 1 frames all reach `min_confidence` are kept, so a tracking dropout
  never appears as proprio or as an action target;
- joint space (LeRobot, e.g. g1_36): the actions are the recorded commands `actions[t .. t+H-1]`
  (a command shares its state's timestamp), and states and commands get a NormStats each, since
  a measured joint position and a commanded target are different quantities.

Scene token (`data.scene_token`): the episode's `environment_state` at frame t (targets, objects),
normalised with its own NormStats and projected by the frozen `SceneProjection`, is appended to
the window's text tokens as one more context token, so the context follows the scene frame by
frame while the instruction tokens stay per episode.

Images (`data.images`): the egocentric camera frame of each window's proprio frame t, read
once from the MP4 beside each EgoDex file or from a LeRobot dataset's head camera video column
(`observation.images.head`), resized to `data.image_height` x `data.image_width`, and kept as
uint8 rows aligned with the states, so a batch indexes them like the proprio. Depth
(`data.depth`, with images): the same camera's z-depth of the same frame (LeRobot's
`observation.images.head_depth`), in metres at the frames' size, the same way.

Broken files (`data.on_error`, psi0_jax.data.broken_files): in an EgoDex folder of several
files a broken one is skipped with a warning by default and listed in `skipped_files`; a
single file, or `on_error="raise"`, raises at the first.

Order: the sample sequence is an endless concatenation of per-epoch permutations, each drawn
from (seed, epoch) alone, and step s takes positions s*B .. s*B+B-1 of it. A batch is therefore a
pure function of (seed, step, batch size): a resumed run at `start_step` sees exactly the
batches an uninterrupted run would have seen, and batches may straddle an epoch boundary
instead of dropping the remainder. Batches are global: on several hosts every process computes
the same global batch and places only the rows its own devices hold (`put_batch`).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import queue
import threading
import warnings
from collections.abc import Iterable, Iterator
from typing import Any

import jax
import numpy as np
from jaxtyping import Bool, Float, Int, UInt8

from psi0_jax.configs.base import ConfigError
from psi0_jax.configs.system1 import DataConfig
from psi0_jax.data.broken_files import (
    SkippedFile,
    iter_files,
    read_files,
    skipped_summary,
    write_skipped_files,
)
from psi0_jax.data.egodex import Episode, find_episode_files, read_episode
from psi0_jax.data.episodes import JointEpisode
from psi0_jax.data.feature_cache import FeatureCache, FrameContext, summarize_dataset
from psi0_jax.data.layouts import G1_36, MAX_ACTION_DIM, ActionLayout, get_layout
from psi0_jax.data.lerobot import (
    HEAD_DEPTH_KEY,
    HEAD_IMAGE_KEY,
    INFO_PATH,
    image_keys,
    iter_lerobot_dataset,
    read_lerobot_dataset,
)
from psi0_jax.data.normalize import NormStats, StreamingStats, normalize
from psi0_jax.data.synthetic_egodex import write_synthetic_dataset
from psi0_jax.data.synthetic_g1 import write_synthetic_g1_dataset
from psi0_jax.envs.g1.hand_kinematics import default_hand_kinematics, hand_positions_of_g1_36
from psi0_jax.system2.scene_features import SceneProjection
from psi0_jax.system2.text_features import FeatureSource

BATCH_KEYS = ("context_tokens", "context_mask", "proprio", "actions", "action_mask",
              "action_weight")
IMAGES_KEY = "images"  # one more key with data.images: uint8 [B, H, W, 3]
DEPTH_KEY = "depth"  # and with data.depth: float32 [B, H, W], metres (0: nothing hit)
# With data.feature_source='qwen3_vl' the loader gives no context: each window's instruction as
# int32 [B], a row of `ChunkDataset.instruction_table`, which the trainer's System-2 step turns
# into context tokens together with the window's frame (system1.vision_context).
INSTRUCTION_IDS_KEY = "instruction_ids"
# With `hand_positions` (System-1's model.rope_3d): both hands' positions in the torso link's
# frame at each window's proprio frame, float32 [B, 2, 3] (left, right), from the frame's raw
# arm joint angles (`envs.g1.hand_kinematics`).
HAND_POSITIONS_KEY = "hand_positions"
# What System-2 points3d adds with them (on device, or from its feature cache): each context
# token's 3D position, [B, N, 3].
CONTEXT_POSITIONS_KEY = "context_positions"
# Rows of raw states per forward-kinematics call on the host.
HAND_KINEMATICS_ROWS = 65_536
SYNTHETIC_MARKER = "synthetic_dataset.json"

Batch = dict[str, np.ndarray]


class ChunkDataset:
    """Every valid (proprio, action chunk) window of a set of episodes, ready to batch."""

    def __init__(
        self,
        frames: Float[np.ndarray, "F D"],  # normalised states of all episodes, concatenated
        action_frames: Float[np.ndarray, "F D"],  # normalised actions, row-aligned with frames
        window_starts: Int[np.ndarray, " W"],  # row in `frames` of each window's proprio state
        window_episode: Int[np.ndarray, " W"],  # episode index of each window
        # Per-episode System-2 tokens; None when System-2 encodes on device from the frames
        # (batches then carry INSTRUCTION_IDS_KEY instead).
        context_tokens: Float[np.ndarray, "E N C"] | None,
        context_mask: Bool[np.ndarray, "E N"] | None,
        state_stats: NormStats,
        action_stats: NormStats,
        layout: ActionLayout,
        chunk_len: int,
        action_offset: int,  # chunk of window t is action_frames[t+offset .. t+offset+H-1]
        normalization: str,
        episode_paths: tuple[str, ...],
        instructions: tuple[str, ...],
        # Scene token (all three or none): normalised environment states, row-aligned with
        # `frames`, their stats, and the frozen projection that makes them a token.
        scene_frames: Float[np.ndarray, "F S"] | None = None,
        scene_stats: NormStats | None = None,
        scene_projection: SceneProjection | None = None,
        # Last row of each window's episode: chunk rows past it repeat it (padding at the
        # episode's end). None: every window's chunk lies inside its episode.
        window_last_rows: Int[np.ndarray, " W"] | None = None,
        # Camera frame per row of `frames` (data.images), or None.
        image_frames: UInt8[np.ndarray, "F H W 3"] | None = None,
        # The camera's z-depth per row of `frames` (data.depth), or None.
        depth_frames: Float[np.ndarray, "F H W"] | None = None,
        # Loss weight per row of `action_frames` (0: a frame without tracking confidence);
        # None: all ones.
        frame_weights: Float[np.ndarray, " F"] | None = None,
        # Cached System-2 tokens per row of `frames` (data.feature_cache): batches then carry
        # their frame's context (and, opened with positions, CONTEXT_POSITIONS_KEY), and
        # neither frames nor instructions go to System-2.
        frame_context: FrameContext | None = None,
        # Both hands' positions per row of `frames` (for model.rope_3d), or None.
        hand_frames: Float[np.ndarray, "F 2 3"] | None = None,
    ):
        if len(window_starts) == 0:
            raise ValueError("ChunkDataset needs at least one window")
        if frames.shape != action_frames.shape:
            raise ValueError(f"frames {frames.shape} and action_frames {action_frames.shape} "
                             "must be row-aligned")
        self.frames = frames
        self.action_frames = action_frames
        self.window_starts = window_starts
        self.window_episode = window_episode
        self.window_last_rows = window_last_rows
        if image_frames is not None and image_frames.shape[0] != frames.shape[0]:
            raise ValueError(f"image_frames {image_frames.shape} must be row-aligned with "
                             f"frames {frames.shape}")
        self.image_frames = image_frames
        if depth_frames is not None and (image_frames is None or depth_frames.shape
                                         != image_frames.shape[:3]):
            raise ValueError(f"depth_frames {depth_frames.shape} must match image_frames "
                             f"{None if image_frames is None else image_frames.shape} "
                             "frame for frame and pixel for pixel")
        self.depth_frames = depth_frames
        if hand_frames is not None and hand_frames.shape != (frames.shape[0], 2, 3):
            raise ValueError(f"hand_frames {hand_frames.shape} must be [F, 2, 3], row-aligned "
                             f"with frames {frames.shape}")
        self.hand_frames = hand_frames
        if frame_weights is None:
            frame_weights = np.ones(frames.shape[0], np.float32)
        if frame_weights.shape != (frames.shape[0],):
            raise ValueError(f"frame_weights {frame_weights.shape} must be row-aligned with "
                             f"frames {frames.shape}")
        self.frame_weights = frame_weights.astype(np.float32)
        if (context_tokens is None) != (context_mask is None):
            raise ValueError("context_tokens and context_mask go together")
        if frame_context is not None and (context_tokens is not None
                                          or frame_context.num_frames != frames.shape[0]):
            raise ValueError(f"frame_context ({frame_context.num_frames} frames) must be "
                             f"row-aligned with frames {frames.shape}, without context_tokens")
        if (context_tokens is None and frame_context is None
                and (image_frames is None or scene_frames is not None)):
            raise ValueError("without host context tokens System-2 reads the frames: needs "
                             "image_frames and no scene token")
        self.frame_context = frame_context
        self.context_tokens = context_tokens
        self.context_mask = context_mask
        # Distinct instructions in first-seen order, and each episode's row in that table.
        self.instruction_table = tuple(dict.fromkeys(instructions))
        self.episode_instruction = np.asarray(
            [self.instruction_table.index(text) for text in instructions], np.int32)
        self.state_stats = state_stats
        self.action_stats = action_stats
        self.layout = layout
        self.chunk_len = chunk_len
        self.normalization = normalization
        self.episode_paths = episode_paths
        self.instructions = instructions
        if len({scene_frames is None, scene_stats is None, scene_projection is None}) != 1:
            raise ValueError("scene_frames, scene_stats and scene_projection go together")
        self.scene_frames = scene_frames
        self.scene_stats = scene_stats
        self.scene_projection = scene_projection
        self.action_mask = np.zeros(MAX_ACTION_DIM, bool)
        self.action_mask[: layout.dim] = True
        self._chunk_offsets = np.arange(chunk_len) + action_offset
        self._permutations: dict[tuple[int, int], np.ndarray] = {}
        # Broken files left out when reading (data.on_error="skip"); from_config sets it.
        self.skipped_files: tuple[SkippedFile, ...] = ()

    @property
    def stats(self) -> NormStats:
        """The one NormStats of task-space data (proprio and actions share it)."""
        if self.state_stats is not self.action_stats:
            raise AttributeError("joint-space data has separate state_stats and action_stats")
        return self.state_stats

    @classmethod
    def from_config(
        cls,
        config: DataConfig,
        root: str | os.PathLike,
        feature_source: FeatureSource | None,
        stats: NormStats | None = None,
        action_stats: NormStats | None = None,
        num_workers: int = 4,
        scene_stats: NormStats | None = None,
        scene_seed: int = 0,
        skipped_files_path: str | None = None,
        feature_cache: FeatureCache | None = None,
        hand_positions: bool = False,
    ) -> ChunkDataset:
        """Read every episode under `root`, cut windows, and (unless given) compute NormStats.

        `stats` normalises the states (proprio), and in task space the actions too;
        `action_stats` normalises joint-space actions (give both or neither). Pass the
        checkpoint's stats when resuming, so the model keeps seeing the scale it was trained on.
        With a `feature_cache` (System-2 on device, `data.feature_cache`), each window's context
        is its frame's cached tokens, checked against the episodes read here, and no video is
        decoded. With `config.scene_token`, `scene_stats` (computed unless given) normalises the
        episodes' environment states, and `scene_seed` seeds their frozen projection.
        Broken files are skipped or raise as `config.on_error` says; the skipped ones are in
        `dataset.skipped_files` and, given `skipped_files_path`, written there as JSON.
        With `hand_positions` (a System-1 with model.rope_3d; g1_36 data only) every frame's
        hand positions are computed once here, from its raw arm joints, and batches carry
        each window's proprio frame's under HAND_POSITIONS_KEY.
        """
        config.validate()
        layout = get_layout(config.action_layout)
        if hand_positions and layout.name != G1_36.name:
            raise ConfigError(f"config field 'model.rope_3d': hand positions come from g1_36 "
                              f"arm joints, but data.action_layout={layout.name!r}")
        if feature_source is None and not config.images:
            raise ConfigError("config field 'data.images': System-2 features computed from the "
                              "frames need data.images=True")
        if feature_source is not None and feature_source.num_tokens != config.num_context_tokens:
            raise ConfigError(
                f"config field 'data.num_context_tokens': {config.num_context_tokens} but the "
                f"feature source {feature_source.name!r} gives {feature_source.num_tokens} tokens"
            )
        if config.joint_space and (stats is None) != (action_stats is None):
            raise ValueError("joint-space data needs both state and action NormStats, or neither")
        if not config.joint_space and action_stats is not None:
            raise ValueError("task-space actions are future states: pass `stats` alone")
        for given in (stats, action_stats):
            if given is not None:
                given.check_layout(layout)

        cached = feature_cache is not None
        episodes, skipped = _read_episodes(
            dataclasses.replace(config, images=config.images and not cached,
                            depth=config.depth and not cached), root, layout,
            num_workers, skipped_files_path)
        frame_context = None if feature_cache is None else feature_cache.frame_context(
            summarize_dataset(root, [e.path for e in episodes], [e.num_frames for e in episodes],
                              [e.instruction for e in episodes]))
        window_frames = config.window_frames
        action_offset = window_frames - config.chunk_len
        # With padding a window may run this many frames past its episode's last one; they
        # repeat the last frame (and its confidence). Its first action must still be real.
        overhang = window_frames - 1 - action_offset if config.pad_episode_end else 0
        min_frames = window_frames - overhang
        starts, owners, last_rows, offset = [], [], [], 0
        too_short = []
        for index, episode in enumerate(episodes):
            confidences = np.concatenate(
                [episode.confidences, np.repeat(episode.confidences[-1:], overhang)])
            valid = _valid_window_starts(confidences, window_frames, config.min_confidence)
            if episode.num_frames < min_frames:
                too_short.append(episode)
            starts.append(valid + offset)
            owners.append(np.full(valid.size, index, np.int64))
            last_rows.append(np.full(valid.size, offset + episode.num_frames - 1, np.int64))
            offset += episode.num_frames
        window_starts = np.concatenate(starts)
        window_episode = np.concatenate(owners)
        window_last_rows = np.concatenate(last_rows) if overhang else None
        if window_starts.size == 0:
            longest = max(episodes, key=lambda e: e.num_frames)
            reason = (
                f"chunk_len={config.chunk_len} needs episodes of at least {min_frames} "
                f"frames; the longest, {longest.path}, has {longest.num_frames}"
                if len(too_short) == len(episodes)
                else f"every window of {window_frames} frames contains a frame with confidence "
                f"below data.min_confidence={config.min_confidence}"
            )
            raise ConfigError(f"config field 'data.chunk_len': no action chunk fits: {reason}")
        if too_short:
            warnings.warn(
                f"{len(too_short)} episode(s) shorter than {min_frames} frames "
                f"give no windows, e.g. {too_short[0].path} ({too_short[0].num_frames})",
                stacklevel=2,
            )
        if config.max_samples:
            window_starts = window_starts[: config.max_samples]
            window_episode = window_episode[: config.max_samples]
            if window_last_rows is not None:
                window_last_rows = window_last_rows[: config.max_samples]

        raw_states = np.concatenate([episode.states for episode in episodes])
        if stats is None:
            confident = np.concatenate([e.confidences for e in episodes]) >= config.min_confidence
            stats = compute_stats(raw_states[confident], layout)
        # Default clipping (QUANTILE_CLIP in quantile mode), the same as inference applies.
        frames = normalize(raw_states, stats, config.normalization).astype(np.float32)
        if config.joint_space:
            raw_actions = np.concatenate([episode.actions for episode in episodes])
            if action_stats is None:
                action_stats = compute_stats(raw_actions, layout)
            action_frames = normalize(raw_actions, action_stats,
                                      config.normalization).astype(np.float32)
        else:
            action_stats, action_frames = stats, frames

        scene = {}
        if config.scene_token:
            scene = _scene_inputs(episodes, root, config, feature_source.feature_dim, scene_stats,
                                  scene_seed)
        if feature_source is None:
            context_tokens = context_mask = None
        else:
            features = [feature_source(episode.instruction) for episode in episodes]
            context_tokens = np.stack([f.tokens for f in features]).astype(np.float32)
            context_mask = np.stack([f.mask for f in features]).astype(bool)
        dataset = cls(
            frames=frames,
            action_frames=action_frames,
            window_starts=window_starts,
            window_episode=window_episode,
            context_tokens=context_tokens,
            context_mask=context_mask,
            state_stats=stats,
            action_stats=action_stats,
            layout=layout,
            chunk_len=config.chunk_len,
            action_offset=action_offset,
            normalization=config.normalization,
            episode_paths=tuple(e.path for e in episodes),
            instructions=tuple(e.instruction for e in episodes),
            **scene,
            window_last_rows=window_last_rows,
            image_frames=(np.concatenate([e.images for e in episodes])
                          if config.images and not cached else None),
            depth_frames=(np.concatenate([e.depth for e in episodes])
                          if config.depth and not cached else None),
            frame_weights=np.concatenate([e.frame_weights for e in episodes]),
            frame_context=frame_context,
            hand_frames=g1_36_hand_positions(raw_states) if hand_positions else None,
        )
        dataset.skipped_files = tuple(skipped)
        return dataset

    def __len__(self) -> int:
        return int(self.window_starts.size)

    @property
    def num_episodes(self) -> int:
        return len(self.episode_paths)

    def _permutation(self, seed: int, epoch: int) -> np.ndarray:
        key = (seed, epoch)
        if key not in self._permutations:
            if len(self._permutations) > 4:  # only the current and next epoch are ever hot
                self._permutations.clear()
            rng = np.random.default_rng([seed % (1 << 64), epoch])
            self._permutations[key] = rng.permutation(len(self))
        return self._permutations[key]

    def window_indices(self, step: int, batch_size: int, seed: int) -> Int[np.ndarray, " B"]:
        """Which windows batch `step` holds (a pure function of its arguments)."""
        positions = step * batch_size + np.arange(batch_size)
        epochs, within = np.divmod(positions, len(self))
        out = np.empty(batch_size, np.int64)
        for epoch in np.unique(epochs):
            sel = epochs == epoch
            out[sel] = self._permutation(seed, int(epoch))[within[sel]]
        return out

    def batch_at(self, step: int, batch_size: int, seed: int) -> Batch:
        """Batch number `step` of the run seeded by `seed`; keys and shapes as BATCH_KEYS:

        context_tokens f32 [B, N, C] (N = data.model_context_tokens), context_mask bool [B, N],
        proprio f32 [B, MAX_ACTION_DIM],
        actions f32 [B, H, MAX_ACTION_DIM], action_mask bool [B, MAX_ACTION_DIM],
        action_weight f32 [B, H], the loss weight of each action's frame (1 unless its
        tracking confidence is missing; always sent, so one train step serves every dataset);
        with images, also images uint8 [B, H, W, 3], the camera frame of each proprio state,
        and with depth, depth float32 [B, H, W], its z-depth in metres; with hand frames,
        hand_positions float32 [B, 2, 3] (HAND_POSITIONS_KEY).
        Without host context tokens (System-2 on device) context_tokens and context_mask are
        left out and instruction_ids int32 [B] given instead; from a feature cache they are
        the frames' cached ones, with context_positions float32 [B, N, 3] where the cache
        was opened with positions (CONTEXT_POSITIONS_KEY).
        """
        if batch_size <= 0 or step < 0:
            raise ValueError(f"need batch_size > 0 and step >= 0, got {batch_size}, {step}")
        windows = self.window_indices(step, batch_size, seed)
        starts = self.window_starts[windows]
        episode = self.window_episode[windows]
        dim = self.layout.dim
        proprio = np.zeros((batch_size, MAX_ACTION_DIM), np.float32)
        actions = np.zeros((batch_size, self.chunk_len, MAX_ACTION_DIM), np.float32)
        proprio[:, :dim] = self.frames[starts]
        rows = starts[:, None] + self._chunk_offsets
        if self.window_last_rows is not None:
            rows = np.minimum(rows, self.window_last_rows[windows][:, None])
        actions[:, :, :dim] = self.action_frames[rows]
        if self.frame_context is not None:
            cached = self.frame_context.gather(starts)
            batch = {"context_tokens": cached.tokens, "context_mask": cached.mask}
            if cached.positions is not None:
                batch[CONTEXT_POSITIONS_KEY] = cached.positions
        elif self.context_tokens is None:
            batch = {INSTRUCTION_IDS_KEY: self.episode_instruction[episode]}
        else:
            context_tokens = self.context_tokens[episode]
            context_mask = self.context_mask[episode]
            if self.scene_projection is not None:
                scene_token = self.scene_projection(self.scene_frames[starts])[:, None]
                context_tokens = np.concatenate([context_tokens, scene_token], axis=1)
                context_mask = np.concatenate([context_mask, np.ones((batch_size, 1), bool)],
                                              axis=1)
            batch = {"context_tokens": context_tokens.astype(np.float32),
                     "context_mask": context_mask}
        batch.update({
            "proprio": proprio,
            "actions": actions,
            "action_mask": np.broadcast_to(self.action_mask, (batch_size, MAX_ACTION_DIM)).copy(),
            "action_weight": self.frame_weights[rows],
        })
        if self.image_frames is not None:
            batch[IMAGES_KEY] = self.image_frames[starts]
        if self.depth_frames is not None:
            batch[DEPTH_KEY] = self.depth_frames[starts]
        if self.hand_frames is not None:
            batch[HAND_POSITIONS_KEY] = self.hand_frames[starts]
        return batch

    def batches(self, batch_size: int, seed: int, start_step: int = 0) -> Iterator[Batch]:
        """Endless batches from `start_step` on; resuming at k repeats an unbroken run's k-th."""
        step = start_step
        while True:
            yield self.batch_at(step, batch_size, seed)
            step += 1


def g1_36_hand_positions(raw_states: Float[np.ndarray, "F 36"]) -> Float[np.ndarray, "F 2 3"]:
    """Both hands' positions in the torso link's frame for raw g1_36 states, float32: the
    same function of the arm joints the closed loop applies to the robot's state."""
    kinematics = default_hand_kinematics()
    forward = jax.jit(functools.partial(hand_positions_of_g1_36, kinematics))
    parts = [np.asarray(forward(np.asarray(raw_states[begin:begin + HAND_KINEMATICS_ROWS],
                                           np.float32)))
             for begin in range(0, raw_states.shape[0], HAND_KINEMATICS_ROWS)]
    return np.concatenate(parts).astype(np.float32)


@dataclasses.dataclass(frozen=True, eq=False)
class _Recording:
    """What windowing needs of an episode of either kind."""

    path: str
    states: Float[np.ndarray, "T D"]
    actions: Float[np.ndarray, "T D"] | None  # recorded commands; None in task space
    confidences: Float[np.ndarray, " T"]  # all ones where the source records none
    instruction: str
    frame_weights: Float[np.ndarray, " T"] | None = None  # loss weight per frame; None: ones
    environment_state: Float[np.ndarray, "T S"] | None = None  # joint-space data may have it
    images: UInt8[np.ndarray, "T H W 3"] | None = None  # camera frames, with data.images
    depth: Float[np.ndarray, "T H W"] | None = None  # their z-depth (metres), with data.depth

    def __post_init__(self) -> None:
        if self.frame_weights is None:
            object.__setattr__(self, "frame_weights", np.ones(self.num_frames, np.float32))

    @property
    def num_frames(self) -> int:
        return int(self.states.shape[0])


def read_recordings(config: DataConfig, root: str | os.PathLike,
                    num_workers: int = 4) -> list[_Recording]:
    """Every episode under `root` as the loader reads it (states, actions, instruction and,
    with `config.images`, the camera frames at `config.image_height` x `image_width`), in the
    loader's order: what a feature cache is checked against."""
    return _read_episodes(config, root, get_layout(config.action_layout), num_workers)[0]


def iter_recordings(config: DataConfig, root: str | os.PathLike) -> Iterator[_Recording]:
    """`read_recordings`' episodes one at a time, in the same order, each with its frames
    decoded when it is reached (a feature cache is built from these: memory holds one
    episode's frames, not the dataset's). Broken EgoDex files are skipped or raise as
    `data.on_error` says, each warned about when it is met."""
    layout = get_layout(config.action_layout)
    if config.joint_space:
        check_camera_columns(config, root)
        episodes = iter_lerobot_dataset(root, expected_layout=layout.name, images=config.images,
                                        image_size=(config.image_height, config.image_width),
                                        depth=config.images and config.depth,
                                        tolerance_s=config.frame_tolerance_s or None)
        return map(_joint_recording, episodes)
    read = functools.partial(read_episode, images=config.images,
                             image_size=(config.image_height, config.image_width))
    # map, not a generator: it holds no reference to an episode once it has handed it over.
    return map(_egodex_recording, iter_files(read, find_episode_files(root), config.on_error))


def check_camera_columns(config: DataConfig, root: str | os.PathLike) -> None:
    """A LeRobot dataset has the video columns `config` reads (the head camera with
    data.images, its depth with data.depth), or a ConfigError names the column and how to
    record it. Checked from meta/info.json alone, before any video is decoded."""
    if not config.joint_space:
        return
    if config.images and config.depth and HEAD_DEPTH_KEY not in image_keys(root):
        needs = ("data.feature_source='points3d' unprojects the head camera's depth"
                 if config.feature_source == "points3d" else "data.depth reads it")
        raise ConfigError(
            f"config field 'data.depth': the dataset at {os.fspath(root)!r} "
            f"({os.path.join(os.fspath(root), INFO_PATH)}) has no {HEAD_DEPTH_KEY!r} video "
            f"column (its video features: {image_keys(root)}); {needs}, so record it: make "
            "demos ARGS=\"--camera --depth\"")
    if config.images and HEAD_IMAGE_KEY not in image_keys(root):
        needs = ("data.feature_source='qwen3_vl' encodes the head camera's frames, so "
                 "record them (make demos ARGS=\"--camera\")"
                 if config.feature_source == "qwen3_vl" else
                 "record the head camera (make demos ARGS=\"--camera\") or set "
                 "data.images=False")
        raise ConfigError(
            f"config field 'data.images': the dataset at {os.fspath(root)!r} has no "
            f"{HEAD_IMAGE_KEY!r} video column (its video features: {image_keys(root)}); "
            + needs)


def _joint_recording(e: JointEpisode) -> _Recording:
    # Recorded joint data carries no tracking confidence: every frame counts.
    return _Recording(e.path, e.states, e.actions, np.ones(e.num_frames, np.float32),
                      e.instruction, environment_state=e.environment_state, images=e.images,
                      depth=e.depth)


def _egodex_recording(e: Episode) -> _Recording:
    return _Recording(e.path, e.states, None, e.confidences, e.instruction,
                      frame_weights=e.frame_weights, images=e.images)


def _read_episodes(config: DataConfig, root: str | os.PathLike, layout: ActionLayout,
                   num_workers: int, skipped_files_path: str | None = None,
                   ) -> tuple[list[_Recording], list[SkippedFile]]:
    """The episodes under `root` and the broken files left out (`data.on_error`)."""
    if config.joint_space:
        check_camera_columns(config, root)
        episodes = read_lerobot_dataset(root, expected_layout=layout.name, images=config.images,
                                        image_size=(config.image_height, config.image_width),
                                        depth=config.images and config.depth,
                                        tolerance_s=config.frame_tolerance_s or None)
        return [_joint_recording(e) for e in episodes], []
    files = find_episode_files(root)
    read = functools.partial(read_episode, images=config.images,
                             image_size=(config.image_height, config.image_width))
    episodes: list[Episode]
    episodes, skipped = read_files(read, files, config.on_error, num_workers)
    if skipped:
        if skipped_files_path is not None and jax.process_index() == 0:
            # Every process reads the same files and skips the same ones; one writes the list.
            write_skipped_files(skipped_files_path, skipped, len(files))
        warnings.warn(skipped_summary(skipped, len(files), skipped_files_path), stacklevel=3)
    return [_egodex_recording(e) for e in episodes], skipped


def _scene_inputs(episodes: list[_Recording], root: str | os.PathLike, config: DataConfig,
                  feature_dim: int, scene_stats: NormStats | None, seed: int) -> dict[str, Any]:
    """ChunkDataset's scene arguments, after checking every episode records the scene state."""
    missing = [e for e in episodes if e.environment_state is None]
    if missing:
        raise ConfigError(
            f"config field 'data.scene_token': the dataset at {os.fspath(root)!r} records no "
            f"observation.environment_state (e.g. {missing[0].path}); record it (make demos "
            "does) or set data.scene_token=False")
    raw = np.concatenate([e.environment_state for e in episodes])
    if scene_stats is None:
        accumulator = StreamingStats(raw.shape[1])
        accumulator.update(raw)
        scene_stats = accumulator.finalize()
    elif scene_stats.dim != raw.shape[1]:
        raise ConfigError(
            f"config field 'data.scene_token': the checkpoint's scene statistics have "
            f"{scene_stats.dim} dims, the dataset's environment_state has {raw.shape[1]}")
    return {
        "scene_frames": normalize(raw, scene_stats, config.normalization).astype(np.float32),
        "scene_stats": scene_stats,
        "scene_projection": SceneProjection(raw.shape[1], feature_dim, seed),
    }


def _valid_window_starts(
    confidences: Float[np.ndarray, " T"], window_frames: int, min_confidence: float
) -> Int[np.ndarray, " W"]:
    """Starts t whose frames t .. t+window_frames-1 all exist and all reach min_confidence."""
    num_windows = confidences.size - window_frames + 1
    if num_windows <= 0:
        return np.zeros(0, np.int64)
    bad = np.concatenate([[0], np.cumsum(confidences < min_confidence)])
    t = np.arange(num_windows)
    return t[bad[t + window_frames] - bad[t] == 0].astype(np.int64)


def compute_stats(
    states: Float[np.ndarray, "F D"], layout: ActionLayout, batch_rows: int = 65_536
) -> NormStats:
    """NormStats of a stack of state vectors, streamed in slices (bounded extra memory)."""
    if states.shape[0] == 0:
        raise ValueError("no frames to compute normalisation statistics from")
    accumulator = StreamingStats(layout.dim)
    for begin in range(0, states.shape[0], batch_rows):
        accumulator.update(states[begin:begin + batch_rows])
    return accumulator.finalize(layout)


def resolve_data_root(config: DataConfig, run_dir: str, seed: int = 0) -> str:
    """The dataset folder for `config`, writing the synthetic set first if needed.

    Synthetic data (EgoDex files, or a g1_36 LeRobot dataset) goes to `config.path` or
    `<run_dir>/data`; a marker file records the generator and its arguments so that a folder
    generated otherwise is never silently reused.
    """
    if config.source in ("egodex", "lerobot"):
        return config.path
    root = config.path or os.path.join(run_dir, "data")
    params: dict[str, Any] = {
        "num_episodes": config.num_synthetic_episodes,
        "episode_len": config.synthetic_episode_len,
        "seed": seed,
    }
    if config.source == "synthetic_g1":
        params = {"generator": "synthetic_g1", **params}
    marker = os.path.join(root, SYNTHETIC_MARKER)
    if os.path.exists(marker):
        with open(marker) as f:
            found = json.load(f)
        if found != params:
            raise ConfigError(
                f"config field 'data.path': {root!r} holds a synthetic dataset made with "
                f"{found}, not {params}; delete it or point data.path elsewhere"
            )
        return root
    if config.source == "synthetic_g1":
        if os.path.isdir(root) and os.listdir(root):
            raise ConfigError(
                f"config field 'data.path': {root!r} already holds files that the synthetic g1 "
                "generator did not write"
                + ("; use data.source='lerobot'" if os.path.exists(os.path.join(root, INFO_PATH))
                   else "; point data.path elsewhere")
            )
        write_synthetic_g1_dataset(root, config.num_synthetic_episodes,
                                   config.synthetic_episode_len, seed)
    else:
        if os.path.isdir(root) and any(n.endswith(".hdf5") for _, _, ns in os.walk(root)
                                       for n in ns):
            raise ConfigError(
                f"config field 'data.path': {root!r} already holds .hdf5 files that the "
                "synthetic generator did not write; use data.source='egodex' or another folder"
            )
        write_synthetic_dataset(root, config.num_synthetic_episodes,
                                config.synthetic_episode_len, seed)
    partial = marker + ".partial"
    with open(partial, "w") as f:
        json.dump(params, f)
    os.replace(partial, marker)  # the marker appears only once every episode is written
    return root


class _Failure:
    def __init__(self, error: BaseException):
        self.error = error


_END = object()


def _put_unless_stopped(out: queue.Queue, stop: threading.Event, item: Any) -> bool:
    # Polling put, so a stopped consumer never leaves the producer blocked on a full queue.
    while not stop.is_set():
        try:
            out.put(item, timeout=0.05)
            return True
        except queue.Full:
            continue
    return False


def put_batch(batch: Any, sharding: Any) -> Any:
    """`jax.device_put(batch, sharding)`, also when `sharding` spans other processes' devices.

    Since a batch is a pure function of (seed, step, batch size), every process already holds
    the whole global batch; each one hands over just the slices its local devices own. This
    needs no communication, unlike `device_put`, which on a multi-process sharding first checks
    with a collective that all processes passed equal values (a collective per batch, and one
    issued from the prefetch thread while the train step runs its own). Loading only the local
    rows would save host work, but building a whole batch costs little next to a train step.
    """
    if sharding is None or sharding.is_fully_addressable:
        return jax.device_put(batch, sharding)
    return jax.tree.map(
        lambda x: jax.make_array_from_callback(np.shape(x), sharding, lambda index: x[index]),
        batch,
    )


def _produce(source: Iterator[Any], sharding: Any, out: queue.Queue,
             stop: threading.Event) -> None:
    # A free function holding no reference to the DevicePrefetcher: when the consumer drops
    # the prefetcher, its __del__ runs and sets `stop`, which ends this thread.
    try:
        for batch in source:
            if stop.is_set() or not _put_unless_stopped(out, stop,
                                                        put_batch(batch, sharding)):
                return
        _put_unless_stopped(out, stop, _END)
    except BaseException as error:  # noqa: B036 - handed to the consumer, not swallowed
        _put_unless_stopped(out, stop, _Failure(error))


class DevicePrefetcher(Iterator[Any]):
    """Moves batches to device from a background thread, keeping up to `size` ready.

    Errors raised while producing a batch re-raise in the consumer at the batch where they
    happened. `close()`, leaving a `with` block, or dropping the last reference stops the
    thread; it is a daemon, so it never keeps the process alive either.
    """

    def __init__(self, iterator: Iterable[Any], size: int, sharding: Any = None):
        if size < 0:
            raise ValueError(f"prefetch size must be >= 0, got {size}")
        self._source = iter(iterator)
        self._sharding = sharding
        self._done = False
        self._stop = threading.Event()
        self._queue: queue.Queue = queue.Queue(maxsize=max(size, 1))
        self.thread: threading.Thread | None = None
        if size > 0:
            self.thread = threading.Thread(
                target=_produce, args=(self._source, sharding, self._queue, self._stop),
                name="device-prefetch", daemon=True,
            )
            self.thread.start()

    def __next__(self) -> Any:
        if self._done:
            raise StopIteration
        if self.thread is None:
            try:
                batch = next(self._source)
            except StopIteration:
                self._done = True
                raise
            return put_batch(batch, self._sharding)
        while True:
            try:
                item = self._queue.get(timeout=0.1)
                break
            except queue.Empty:
                if not self.thread.is_alive() and self._queue.empty():
                    self._done = True
                    raise RuntimeError("device prefetch thread ended without a result") from None
        if item is _END or isinstance(item, _Failure):
            self.close()
            if isinstance(item, _Failure):
                raise item.error
            raise StopIteration
        return item

    def close(self) -> None:
        """Stop the producer thread and drop the batches it had ready."""
        self._done = True
        self._stop.set()
        if self.thread is not None:
            self.thread.join(timeout=5.0)
        while True:
            try:
                self._queue.get_nowait()
            except queue.Empty:
                break

    def __enter__(self) -> DevicePrefetcher:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __del__(self) -> None:
        stop = getattr(self, "_stop", None)  # absent if __init__ failed early
        if stop is not None:
            stop.set()


def prefetch_to_device(
    iterator: Iterable[Any], size: int, sharding: Any = None
) -> DevicePrefetcher:
    """Iterator of `put_batch(batch, sharding)` results, `size` batches ahead (0: inline)."""
    return DevicePrefetcher(iterator, size, sharding)
