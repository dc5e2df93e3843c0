"""Action-chunk batches from EgoDex-format episodes, on the host, in numpy.

A sample is a window of one episode starting at frame t: the proprioceptive state at t and the
action chunk of the next H = `chunk_len` states (t+1 .. t+H), both egodex48 vectors normalised
with one shared NormStats (actions and proprio are the same kind of vector) and zero-padded to
MAX_ACTION_DIM with a mask marking the layout's dims. Only windows that lie fully inside an
episode and whose H + 1 frames all reach `min_confidence` are kept, so a tracking dropout never
appears as proprio or as an action target.

Order: the sample sequence is an endless concatenation of per-epoch permutations, each drawn
from (seed, epoch) alone, and step s takes positions s*B .. s*B+B-1 of it. A batch is therefore a
pure function of (seed, step, batch size): a resumed run at `start_step` sees exactly the
batches an uninterrupted run would have seen, and batches may straddle an epoch boundary
instead of dropping the remainder. Batches are global: on several hosts each process would
take its own rows of `window_indices` (not done here yet).
"""

from __future__ import annotations

import json
import os
import queue
import threading
import warnings
from collections.abc import Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import jax
import numpy as np
from jaxtyping import Bool, Float, Int

from psi0_jax.configs.base import ConfigError
from psi0_jax.configs.system1 import DataConfig
from psi0_jax.data.egodex import Episode, find_episode_files, read_episode
from psi0_jax.data.normalize import NormStats, StreamingStats, normalize
from psi0_jax.data.synthetic_egodex import write_synthetic_dataset
from psi0_jax.layouts import MAX_ACTION_DIM, ActionLayout, get_layout
from psi0_jax.system2.text_features import FeatureSource

BATCH_KEYS = ("context_tokens", "context_mask", "proprio", "actions", "action_mask")
SYNTHETIC_MARKER = "synthetic_dataset.json"
# Layouts the EgoDex reader can produce.
_READABLE_LAYOUTS = ("egodex48",)

Batch = dict[str, np.ndarray]


class ChunkDataset:
    """Every valid (proprio, action chunk) window of a set of episodes, ready to batch."""

    def __init__(
        self,
        frames: Float[np.ndarray, "F D"],  # normalised states of all episodes, concatenated
        window_starts: Int[np.ndarray, " W"],  # row in `frames` of each window's proprio state
        window_episode: Int[np.ndarray, " W"],  # episode index of each window
        context_tokens: Float[np.ndarray, "E N C"],  # per-episode System-2 tokens
        context_mask: Bool[np.ndarray, "E N"],
        stats: NormStats,
        layout: ActionLayout,
        chunk_len: int,
        normalization: str,
        episode_paths: tuple[str, ...],
        instructions: tuple[str, ...],
    ):
        if len(window_starts) == 0:
            raise ValueError("ChunkDataset needs at least one window")
        self.frames = frames
        self.window_starts = window_starts
        self.window_episode = window_episode
        self.context_tokens = context_tokens
        self.context_mask = context_mask
        self.stats = stats
        self.layout = layout
        self.chunk_len = chunk_len
        self.normalization = normalization
        self.episode_paths = episode_paths
        self.instructions = instructions
        self.action_mask = np.zeros(MAX_ACTION_DIM, bool)
        self.action_mask[: layout.dim] = True
        self._chunk_offsets = np.arange(1, chunk_len + 1)
        self._permutations: dict[tuple[int, int], np.ndarray] = {}

    @classmethod
    def from_config(
        cls,
        config: DataConfig,
        root: str | os.PathLike,
        feature_source: FeatureSource,
        stats: NormStats | None = None,
        num_workers: int = 4,
    ) -> ChunkDataset:
        """Read every episode under `root`, cut windows, and (unless given) compute NormStats.

        Pass the checkpoint's `stats` when resuming or fine-tuning, so the model keeps seeing
        the scale it was trained on.
        """
        config.validate()
        layout = get_layout(config.action_layout)
        if layout.name not in _READABLE_LAYOUTS:
            raise ConfigError(
                f"config field 'data.action_layout': EgoDex files give {_READABLE_LAYOUTS}, "
                f"got {layout.name!r}"
            )
        if feature_source.num_tokens != config.num_context_tokens:
            raise ConfigError(
                f"config field 'data.num_context_tokens': {config.num_context_tokens} but the "
                f"feature source {feature_source.name!r} gives {feature_source.num_tokens} tokens"
            )
        if stats is not None:
            stats.check_layout(layout)

        files = find_episode_files(root)
        with ThreadPoolExecutor(max_workers=max(1, min(num_workers, len(files)))) as pool:
            episodes: list[Episode] = list(pool.map(read_episode, files))

        chunk_len = config.chunk_len
        starts, owners, offset = [], [], 0
        too_short = []
        for index, episode in enumerate(episodes):
            valid = _valid_window_starts(episode.confidences, chunk_len, config.min_confidence)
            if episode.num_frames <= chunk_len:
                too_short.append(episode)
            starts.append(valid + offset)
            owners.append(np.full(valid.size, index, np.int64))
            offset += episode.num_frames
        window_starts = np.concatenate(starts)
        window_episode = np.concatenate(owners)
        if window_starts.size == 0:
            longest = max(episodes, key=lambda e: e.num_frames)
            reason = (
                f"chunk_len={chunk_len} needs episodes of at least {chunk_len + 1} frames; the "
                f"longest, {longest.path}, has {longest.num_frames}"
                if len(too_short) == len(episodes)
                else f"every window of {chunk_len + 1} frames contains a frame with confidence "
                f"below data.min_confidence={config.min_confidence}"
            )
            raise ConfigError(f"config field 'data.chunk_len': no action chunk fits: {reason}")
        if too_short:
            warnings.warn(
                f"{len(too_short)} episode(s) shorter than data.chunk_len + 1 = {chunk_len + 1} "
                f"frames give no windows, e.g. {too_short[0].path} ({too_short[0].num_frames})",
                stacklevel=2,
            )
        if config.max_samples:
            window_starts = window_starts[: config.max_samples]
            window_episode = window_episode[: config.max_samples]

        raw = np.concatenate([episode.states for episode in episodes])
        if stats is None:
            confident = np.concatenate([e.confidences for e in episodes]) >= config.min_confidence
            stats = compute_stats(raw[confident], layout)
        # Default clipping (QUANTILE_CLIP in quantile mode), the same as inference applies.
        frames = normalize(raw, stats, config.normalization).astype(np.float32)

        features = [feature_source(episode.instruction) for episode in episodes]
        return cls(
            frames=frames,
            window_starts=window_starts,
            window_episode=window_episode,
            context_tokens=np.stack([f.tokens for f in features]).astype(np.float32),
            context_mask=np.stack([f.mask for f in features]).astype(bool),
            stats=stats,
            layout=layout,
            chunk_len=chunk_len,
            normalization=config.normalization,
            episode_paths=tuple(e.path for e in episodes),
            instructions=tuple(e.instruction for e in episodes),
        )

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

        context_tokens f32 [B, N, C], context_mask bool [B, N], proprio f32 [B, MAX_ACTION_DIM],
        actions f32 [B, H, MAX_ACTION_DIM], action_mask bool [B, MAX_ACTION_DIM].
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
        actions[:, :, :dim] = self.frames[starts[:, None] + self._chunk_offsets]
        return {
            "context_tokens": self.context_tokens[episode],
            "context_mask": self.context_mask[episode],
            "proprio": proprio,
            "actions": actions,
            "action_mask": np.broadcast_to(self.action_mask, (batch_size, MAX_ACTION_DIM)).copy(),
        }

    def batches(self, batch_size: int, seed: int, start_step: int = 0) -> Iterator[Batch]:
        """Endless batches from `start_step` on; resuming at k repeats an unbroken run's k-th."""
        step = start_step
        while True:
            yield self.batch_at(step, batch_size, seed)
            step += 1


def _valid_window_starts(
    confidences: Float[np.ndarray, " T"], chunk_len: int, min_confidence: float
) -> Int[np.ndarray, " W"]:
    """Starts t whose frames t .. t+chunk_len all exist and all reach min_confidence."""
    num_windows = confidences.size - chunk_len
    if num_windows <= 0:
        return np.zeros(0, np.int64)
    bad = np.concatenate([[0], np.cumsum(confidences < min_confidence)])
    t = np.arange(num_windows)
    return t[bad[t + chunk_len + 1] - bad[t] == 0].astype(np.int64)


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
    """The folder of episode files for `config`, writing the synthetic set first if needed.

    Synthetic data goes to `config.path` or `<run_dir>/data`; a marker file records the
    generator's arguments so that a folder generated with other arguments is never silently
    reused.
    """
    if config.source == "egodex":
        return config.path
    root = config.path or os.path.join(run_dir, "data")
    params = {
        "num_episodes": config.num_synthetic_episodes,
        "episode_len": config.synthetic_episode_len,
        "seed": seed,
    }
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
    if os.path.isdir(root) and any(n.endswith(".hdf5") for _, _, ns in os.walk(root) for n in ns):
        raise ConfigError(
            f"config field 'data.path': {root!r} already holds .hdf5 files that the synthetic "
            "generator did not write; use data.source='egodex' or another folder"
        )
    write_synthetic_dataset(root, config.num_synthetic_episodes, config.synthetic_episode_len,
                            seed)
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


def _produce(source: Iterator[Any], sharding: Any, out: queue.Queue,
             stop: threading.Event) -> None:
    # A free function holding no reference to the DevicePrefetcher: when the consumer drops
    # the prefetcher, its __del__ runs and sets `stop`, which ends this thread.
    try:
        for batch in source:
            if stop.is_set() or not _put_unless_stopped(out, stop,
                                                        jax.device_put(batch, sharding)):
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
            return jax.device_put(batch, self._sharding)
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
    """Iterator of `jax.device_put(batch, sharding)` results, `size` batches ahead (0: inline)."""
    return DevicePrefetcher(iterator, size, sharding)
