"""Typed, frozen configs for System-1 (the MM-DiT action expert) and its training runs.

Every field carries a comment; `validate()` rejects out-of-range values before anything is
allocated, with a message naming the field.
"""

from __future__ import annotations

import dataclasses
import math
import os

from psi0_jax.configs.base import check, check_choice
from psi0_jax.configs.system2_source import System2Config
from psi0_jax.data.broken_files import ON_ERROR_MODES
from psi0_jax.data.layouts import ACTION_LAYOUTS, MAX_ACTION_DIM

DTYPES = ("float32", "bfloat16")
TIME_SAMPLERS = ("uniform", "logit_normal", "beta")
SCHEDULES = ("cosine", "constant")
ATTENTION_IMPLS = ("xla", "cudnn")
# Who an action token may attend to (MMDiTConfig.action_attention).
ACTION_ATTENTION_MASKS = ("full", "lambda", "prefix")
# Task-space sources give EgoDex poses (actions = future states); joint-space sources give
# LeRobot episodes whose `action` column holds the commanded targets.
TASK_SPACE_SOURCES = ("synthetic", "egodex")
JOINT_SPACE_SOURCES = ("lerobot", "synthetic_g1")
DATA_SOURCES = TASK_SPACE_SOURCES + JOINT_SPACE_SOURCES
# Sources with camera frames for data.images (the synthetic g1 generator writes no video).
IMAGE_SOURCES = ("synthetic", "egodex", "lerobot")
# Layouts each kind of source can produce (the EgoDex reader computes egodex48 from poses; a
# LeRobot dataset may hold any registered layout, the generator writes g1_36 only).
SOURCE_LAYOUTS = {"synthetic": ("egodex48",), "egodex": ("egodex48",),
                  "lerobot": tuple(ACTION_LAYOUTS), "synthetic_g1": ("g1_36",)}
NORMALIZATIONS = ("zscore", "quantile")
# System-2 sources System-1 trains on: the hashed-word stand-in (host features per episode),
# Qwen3-VL over each window's camera frame and instruction, or points3d's scene tokens from the
# frame's depth (the last two run on device; TrainConfig.system2 configures them).
FEATURE_SOURCES = ("text_projection", "qwen3_vl", "points3d")
# The feature sources that read the loader's frames on device (system1.vision_context).
DEVICE_FEATURE_SOURCES = ("qwen3_vl", "points3d")
# The feature sources whose tokens carry 3D positions (what MMDiTConfig.rope_3d rotates by).
POSITIONED_FEATURE_SOURCES = ("points3d",)
# DataConfig.feature_cache: whether System-1 reads System-2's features from `make features`'s
# cache beside the dataset instead of running System-2 every batch.
FEATURE_CACHE_MODES = ("off", "auto", "require")
# The feature sources `make features` caches: the ones that read the frames on device (the
# text stand-in costs nothing to run).
CACHED_FEATURE_SOURCES = DEVICE_FEATURE_SOURCES


@dataclasses.dataclass(frozen=True)
class MMDiTConfig:
    """Shape and numerics of the MM-DiT action expert."""

    width: int = 64  # hidden size of both token streams
    depth: int = 2  # number of joint-attention blocks (the last updates only the action stream)
    num_heads: int = 4  # attention heads; width must divide evenly
    mlp_ratio: float = 4.0  # MLP hidden size as a multiple of width
    context_dim: int = 64  # width of the System-2 feature tokens fed in
    proprio_dim: int = MAX_ACTION_DIM  # padded width of the proprioception vector
    action_dim: int = MAX_ACTION_DIM  # padded width of an action (per-dim mask marks padding)
    max_action_len: int = 64  # longest action chunk the RoPE table covers
    time_embed_dim: int = 256  # sinusoidal features of flow time before its MLP
    rope_theta: float = 10_000.0  # RoPE base frequency over action positions
    dtype: str = "float32"  # compute dtype: "bfloat16" for speed, "float32" for tests
    param_dtype: str = "float32"  # master-weight dtype (fp32 keeps AdamW updates exact)
    attention_impl: str = "xla"  # "xla" everywhere, or "cudnn" flash attention on GPU
    remat: bool = False  # rematerialise each block in the backward pass to save memory
    # Run the depth-1 full blocks as one flax nn.scan over stacked weights (two blocks to compile
    # instead of depth, ~6x fewer parameter leaves at depth 14); the last, context-pre-only
    # block stays separate.
    scan_layers: bool = False
    # With scan_layers: keep the blocks' weights stacked (few, large leaves for the optimizer and
    # the checkpoint) but run the blocks unrolled in training as well, as sampling always does;
    # the unrolled model's compile time, the stacked layout's optimizer pass.
    unroll_stacked: bool = False
    # Sample with each full block's two streams run as one batched computation over stacked
    # weights (action tokens padded to the context's length): half the kernels, each twice as
    # large, for small-batch latency; the same function. Training is unaffected.
    paired_stream_sampling: bool = False
    # Real-time chunking options of Xiaomi-Robotics-0 (2026; its public XR0 model code). All
    # off by default, which leaves the network, its params and its outputs as they were.
    # Attention within the action stream: "full", every token sees every token; "lambda",
    # XR0's mask: action token i sees the context and action tokens i - lambda_window .. i
    # only, and the context sees no action token. A clean prefix is then never told what
    # follows it, and tokens further than the window from the prefix cannot copy it but must
    # read the context (XR0's cure for the prefix shortcut of training-time RTC). "prefix":
    # prefix tokens (flow time 1) see the context and the prefix only, the tokens still to be
    # denoised see everything, the context no action token.
    action_attention: str = "full"
    lambda_window: int = 4  # with "lambda": how many earlier action tokens each one sees (XR0: 4)
    # RoPE positions of the tokens still to be denoised are shifted by this many steps beyond
    # their index (XR0 shifts them by 10), so the model can tell an executed prefix from the
    # rest by position as well as by flow time; with no prefix every action token shifts
    # (their offset to the unrotated context changes). 0: positions 0 .. h-1 as before.
    rope_noisy_offset: int = 0
    # A learned attention sink in every block: one extra key and value per head, which every
    # query may attend to, so a head can put its attention somewhere when no token is
    # relevant (XR0 prepends a learned sink token to its DiT's sequence; here its key and value
    # are learned directly, independent of flow time).
    attention_sink: bool = False
    # 3D relative rotary attention between the action tokens and the scene (3D Flow Actor's
    # recipe; needs data.feature_source points3d, whose tokens carry 3D positions). Of each
    # head's dims, `rope_3d_dims` are rotated by 3D positions instead of the chunk index: half
    # by the left hand's position, half by the right's, on action tokens (both hands computed
    # from the proprio frame's arm joints), and by each context token's own position in both
    # halves (instruction words and the proprio token sit at the torso origin). An action
    # token's score against a scene token then depends on the hand-to-point offsets alone, so
    # the expert reads where a point lies relative to each hand, not in the camera's frame.
    rope_3d: bool = False
    # Head dims given to the 3D positions, a multiple of 12 (2 hands x 3 axes x one (cos, sin)
    # pair per frequency); the rest of the head keeps the chunk-index RoPE, at least one pair,
    # since without it the action tokens could not tell their order.
    rope_3d_dims: int = 12
    # Wavelengths of the 3D frequencies, metres, geometric from the longest to the shortest:
    # the longest exceeds any hand-to-point offset the depth camera gives (points3d drops depth
    # past 3 m), so no two offsets in the workspace alias; the shortest resolves a grasp's
    # centimetres.
    rope_3d_max_wavelength: float = 8.0
    rope_3d_min_wavelength: float = 0.05

    @property
    def rope_3d_frequencies(self) -> int:
        """Frequencies per hand and axis of the 3D rotation (`rope_3d_dims` / 12)."""
        return self.rope_3d_dims // 12

    def validate(self, prefix: str = "model") -> None:
        for name in ("width", "depth", "num_heads", "context_dim", "proprio_dim", "action_dim",
                     "max_action_len", "time_embed_dim"):
            check(getattr(self, name) > 0, f"{prefix}.{name}", f"must be positive, got {getattr(self, name)}")
        check(self.width % self.num_heads == 0, f"{prefix}.num_heads",
              f"width {self.width} is not divisible by num_heads {self.num_heads}")
        check((self.width // self.num_heads) % 2 == 0, f"{prefix}.num_heads",
              f"head dim {self.width // self.num_heads} must be even for RoPE")
        check(self.mlp_ratio > 0, f"{prefix}.mlp_ratio", f"must be positive, got {self.mlp_ratio}")
        check(self.time_embed_dim % 2 == 0, f"{prefix}.time_embed_dim", "must be even")
        check_choice(self.dtype, DTYPES, f"{prefix}.dtype")
        check_choice(self.param_dtype, DTYPES, f"{prefix}.param_dtype")
        check_choice(self.attention_impl, ATTENTION_IMPLS, f"{prefix}.attention_impl")
        # The scan covers the depth - 1 full blocks; with one block there is nothing to scan.
        check(not self.scan_layers or self.depth >= 2, f"{prefix}.scan_layers",
              f"needs depth >= 2 (it scans the depth - 1 blocks before the last), got depth "
              f"{self.depth}; set scan_layers=False")
        check(not self.unroll_stacked or self.scan_layers, f"{prefix}.unroll_stacked",
              "runs stacked weights unrolled, so it needs scan_layers=True")
        check_choice(self.action_attention, ACTION_ATTENTION_MASKS, f"{prefix}.action_attention")
        check(self.lambda_window >= 0, f"{prefix}.lambda_window",
              f"must be >= 0 (earlier action tokens each token sees), got {self.lambda_window}")
        check(self.rope_noisy_offset >= 0, f"{prefix}.rope_noisy_offset",
              f"must be >= 0 (RoPE steps), got {self.rope_noisy_offset}")
        check(self.rope_3d_dims > 0 and self.rope_3d_dims % 12 == 0, f"{prefix}.rope_3d_dims",
              f"must be a positive multiple of 12 (2 hands x 3 axes x a (cos, sin) pair per "
              f"frequency), got {self.rope_3d_dims}")
        check(0 < self.rope_3d_min_wavelength < math.inf, f"{prefix}.rope_3d_min_wavelength",
              f"must be a positive, finite length in metres, got {self.rope_3d_min_wavelength!r}")
        check(self.rope_3d_min_wavelength <= self.rope_3d_max_wavelength < math.inf,
              f"{prefix}.rope_3d_max_wavelength",
              f"must be finite and >= rope_3d_min_wavelength={self.rope_3d_min_wavelength!r} "
              f"metres, got {self.rope_3d_max_wavelength!r}")
        head_dim = self.width // self.num_heads
        check(not self.rope_3d or self.rope_3d_dims <= head_dim - 2, f"{prefix}.rope_3d_dims",
              f"{self.rope_3d_dims} of the head's {head_dim} dims leaves no (cos, sin) pair for "
              "the chunk-index RoPE the action tokens need to tell their order; lower it or "
              "widen the heads")


@dataclasses.dataclass(frozen=True)
class FlowConfig:
    """Flow matching: tau = 0 is noise, tau = 1 the clean chunk (DESIGN.md section 2)."""

    time_sampler: str = "uniform"  # "uniform" (Psi-0), "logit_normal" (3DFA), "beta" (pi0)
    logit_normal_mean: float = 0.0  # mean of the normal before the sigmoid
    logit_normal_std: float = 1.5  # std of the normal before the sigmoid (3DFA uses 1.5)
    beta_alpha: float = 1.5  # pi0's Beta(1.5, 1) over noise level, mirrored to our tau
    beta_beta: float = 1.0
    beta_min_time: float = 0.001  # pi0 squashes its Beta sample into [0.001, 1]
    num_sample_steps: int = 10  # Euler steps at inference
    max_sample_steps: int = 64  # the sampler compiles once for any step count up to this
    # Training-time real-time chunking (Psi-0's fine-tuning; Black et al. 2025, "Training-Time
    # Action Conditioning"): each example draws a delay d uniform in [0, rtc_max_delay], its
    # first d actions go in clean (flow time 1) and leave the loss, so the model learns to
    # continue an executed prefix without any guidance at inference (executor "rtc_trained").
    training_rtc: bool = False
    rtc_max_delay: int = 8  # largest simulated inference delay, control steps (< chunk_len)
    # With training_rtc: the loss weight of the clean prefix tokens, in [0, 1], against 1 for
    # the others (the loss is the weighted mean over real elements). 0 leaves the prefix out
    # of the loss. A prefix token's input is the clean action, which carries no trace of the
    # noise, so its velocity target a - eps can only be learned as far as the action goes: the
    # best prediction is a, with an error floor of w per element from the noise.
    rtc_prefix_loss_weight: float = 0.0
    # Two more training-time RTC devices of Xiaomi-Robotics-0's post-training (Cai et al.
    # 2026, arXiv 2602.12684, and the XR0 model of its public code,
    # xr0/mibot/models/VLA/XR0.py); both off by default, both need training_rtc.
    # The probability, per example, that its clean prefix is hidden: the delay is set to 0, so
    # every action token goes in noisy at the example's tau and is learned, as for the first
    # chunk of an episode or a plain sample after a fallback. A uniform delay gives no prefix
    # only 1 / (rtc_max_delay + 1) of the time. XR0 trains half its steps without a prefix
    # (0.5, drawn per batch; here per example).
    rtc_hide_prefix_prob: float = 0.0
    # XR0's error-weighted loss: every example with a prefix is first sampled, without
    # gradient, from its own noise with its prefix held clean (rtc_error_weight_steps Euler
    # steps, as `sample_actions_with_prefix` does at inference), and each real element of its
    # learned tokens weighs its squared velocity error by |sample - a|, divided by the mean
    # of that over all such elements of the batch and clipped into [rtc_error_weight_min,
    # rtc_error_weight_max] (XR0: 0.5, 5). The loss then leans on the actions the sampler
    # still gets wrong rather than on those it already continues well from the prefix.
    # Examples without a prefix and the prefix tokens weigh 1. Each training step pays for
    # the sample: rtc_error_weight_steps more forward passes.
    rtc_error_weighting: bool = False
    rtc_error_weight_min: float = 0.5  # lower clip of the mean-1 error weights
    rtc_error_weight_max: float = 5.0  # upper clip of the mean-1 error weights
    rtc_error_weight_steps: int = 0  # Euler steps of that sample; 0 = num_sample_steps

    @property
    def error_weight_steps(self) -> int:
        """Euler steps of the no-gradient sample that `rtc_error_weighting` weighs by."""
        return self.rtc_error_weight_steps or self.num_sample_steps

    def validate(self, prefix: str = "flow") -> None:
        check_choice(self.time_sampler, TIME_SAMPLERS, f"{prefix}.time_sampler")
        check(self.logit_normal_std > 0, f"{prefix}.logit_normal_std", "must be positive")
        check(self.beta_alpha > 0 and self.beta_beta > 0, f"{prefix}.beta_alpha",
              "Beta parameters must be positive")
        check(0.0 <= self.beta_min_time < 1.0, f"{prefix}.beta_min_time", "must lie in [0, 1)")
        check(self.max_sample_steps > 0, f"{prefix}.max_sample_steps", "must be positive")
        check(0 < self.num_sample_steps <= self.max_sample_steps, f"{prefix}.num_sample_steps",
              f"must lie in [1, max_sample_steps={self.max_sample_steps}], got {self.num_sample_steps}")
        check(self.rtc_max_delay >= 0, f"{prefix}.rtc_max_delay",
              f"must be >= 0 (a delay in control steps), got {self.rtc_max_delay}")
        check_rtc_loss_options(self, prefix)


def check_rtc_loss_options(config: FlowConfig, prefix: str = "flow") -> None:
    """The training-time RTC loss options lie in range, and those that act on the prefix
    (its loss weight, hiding it, weighing by the error after it) come with training_rtc."""
    check_prefix_loss_weight(config, prefix)
    probability = config.rtc_hide_prefix_prob
    check(0.0 <= probability <= 1.0, f"{prefix}.rtc_hide_prefix_prob",
          f"must lie in [0, 1] (the chance an example's prefix is hidden), got {probability!r}")
    check(probability == 0.0 or config.training_rtc, f"{prefix}.rtc_hide_prefix_prob",
          f"{probability} hides the clean prefix that flow.training_rtc gives, but "
          "training_rtc is off; set training_rtc=True or the probability to 0")
    low, high = config.rtc_error_weight_min, config.rtc_error_weight_max
    check(0.0 <= low < math.inf, f"{prefix}.rtc_error_weight_min",
          f"must be a finite weight >= 0, got {low!r}")
    check(low <= high < math.inf and high > 0.0, f"{prefix}.rtc_error_weight_max",
          f"must be finite, positive and >= rtc_error_weight_min={low!r}, got {high!r}")
    steps = config.rtc_error_weight_steps
    check(0 <= steps <= config.max_sample_steps, f"{prefix}.rtc_error_weight_steps",
          f"must lie in [0, max_sample_steps={config.max_sample_steps}] (0: num_sample_steps), "
          f"got {steps}")
    check(not config.rtc_error_weighting or config.training_rtc, f"{prefix}.rtc_error_weighting",
          "weighs the loss by the error of a sample after the clean prefix that "
          "flow.training_rtc gives, but training_rtc is off; set training_rtc=True or "
          "rtc_error_weighting=False")


def check_prefix_loss_weight(config: FlowConfig, prefix: str = "flow") -> None:
    """`rtc_prefix_loss_weight` lies in [0, 1] and weighs a prefix only training_rtc makes."""
    weight = config.rtc_prefix_loss_weight
    check(0.0 <= weight <= 1.0, f"{prefix}.rtc_prefix_loss_weight",
          f"must lie in [0, 1] (0: the prefix leaves the loss), got {weight!r}")
    check(weight == 0.0 or config.training_rtc, f"{prefix}.rtc_prefix_loss_weight",
          f"{weight} weighs the clean prefix that flow.training_rtc gives, but training_rtc is "
          "off; set training_rtc=True or the weight to 0")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Where demonstrations come from and how they become batches."""

    # "synthetic" writes EgoDex-format files first, "egodex" reads `path` (both task space);
    # "lerobot" reads the LeRobot dataset at `path`, "synthetic_g1" writes one first (joint space)
    source: str = "synthetic"
    path: str = ""  # EgoDex folder or LeRobot dataset root; "" = <run_dir>/data for synthetic
    action_layout: str = "egodex48"  # layout the actions are stored in (psi0_jax.data.layouts)
    num_synthetic_episodes: int = 16  # episodes the synthetic generators write
    synthetic_episode_len: int = 90  # frames per synthetic episode (30 Hz: 3 s)
    chunk_len: int = 16  # action chunk length H (Psi-0: 16 post-training, 30 fine-tuning)
    batch_size: int = 8  # global batch size, split across data-parallel devices
    num_context_tokens: int = 8  # System-2 feature tokens per sample
    # System-2 whose features are the context: "text_projection", the built-in blind stand-in
    # (see README), "qwen3_vl", the frozen VLM over each window's head camera frame and its
    # instruction (needs data.images), or "points3d", 3D scene tokens from the frame's depth
    # and colour (needs data.images and data.depth); both configured by TrainConfig.system2
    feature_source: str = "text_projection"
    # With feature_source 'qwen3_vl' or 'points3d': "off" runs System-2 on every batch;
    # "require" reads each window's frame's tokens (for points3d with model.rope_3d, their 3D
    # positions too) from the cache `make features` wrote beside the dataset (no System-2 and
    # no video or depth decoding in training) and refuses a missing, half-written or
    # mismatched one, naming the field that differs; "auto" reads a matching cache if there
    # is one, else runs System-2 (saying why). Either refuses a cache of this System-2 that no
    # longer fits the dataset (episodes, lengths or instructions changed): rerun make features.
    feature_cache: str = "off"
    # One more context token from the dataset's observation.environment_state (target and object
    # positions, the part of the scene a camera would show; psi0_jax.system2.scene_features).
    # Needs a LeRobot dataset that records it (make demos does).
    scene_token: bool = False
    normalization: str = "zscore"  # "zscore" (mean/std) or "quantile" (q01/q99 to [-1, 1])
    min_confidence: float = 0.0  # EgoDex frames below this are dropped (joint data has none)
    prefetch: int = 2  # batches kept ready on device ahead of the train step
    max_samples: int = 0  # cap on chunks used (0 = all); 8 lets tests overfit a tiny set
    # Windows start at every frame, and a chunk that runs past the episode's end repeats its
    # last action (as LeRobot's padded delta timestamps do). Without it a window needs a whole
    # chunk ahead: demonstrations that end at success (~37 frames for reach) give chunk-30
    # windows only from their first frames, and the policy never sees the approach's end.
    pad_episode_end: bool = True
    # Also give each example the egocentric camera frame of its window's first frame (the
    # proprio frame), as batch["images"] uint8 [B, H, W, 3], for System-2 to read: the MP4
    # beside each EgoDex file (the synthetic generator writes them), or a LeRobot dataset's
    # head camera video column (`make demos ARGS="--camera"` records it). Off, no video is
    # read and batches hold BATCH_KEYS alone.
    images: bool = False
    # Also give the head camera's z-depth of the same frame, as batch["depth"] float32
    # [B, H, W] in metres (0: nothing hit), resized (nearest) to the frames' size: a LeRobot
    # dataset's observation.images.head_depth (`make demos ARGS="--camera --depth"`). Needs
    # data.images; System-2 points3d reads it.
    depth: bool = False
    image_height: int = 64  # frames are resized to this (the System-2 tiny preset's size)
    image_width: int = 64
    # LeRobot video frames are matched to the parquet rows by timestamp, each row taking the
    # nearest frame, so a video on another clock (another rate, jittered timestamps) is
    # resampled onto the rows; a row whose nearest frame is further than this many seconds
    # (a gap, a video that ends early) is refused. 0: half the dataset's frame period.
    frame_tolerance_s: float = 0.0
    # What a broken episode file (truncated HDF5, missing field, unreadable MP4) does: "skip"
    # leaves it out with a warning and lists it in <run_dir>/skipped_files.json, "raise" stops
    # at it, "auto" skips in a dataset of several files and raises for a single file
    # (psi0_jax.data.broken_files). EgoDex folders only; LeRobot datasets always raise.
    on_error: str = "auto"

    @property
    def joint_space(self) -> bool:
        """True when actions are recorded commands (LeRobot), not future task-space states."""
        return self.source in JOINT_SPACE_SOURCES

    @property
    def model_context_tokens(self) -> int:
        """Context tokens the model reads: the text tokens plus the scene token, if any."""
        return self.num_context_tokens + int(self.scene_token)

    @property
    def window_frames(self) -> int:
        """Frames one window spans: the state at t plus actions t+1..t+H in task space, the
        state and actions t..t+H-1 in joint space (an action shares its state's timestamp)."""
        return self.chunk_len if self.joint_space else self.chunk_len + 1

    def validate(self, prefix: str = "data") -> None:
        check_choice(self.source, DATA_SOURCES, f"{prefix}.source")
        check_choice(self.action_layout, tuple(ACTION_LAYOUTS), f"{prefix}.action_layout")
        check(self.action_layout in SOURCE_LAYOUTS[self.source], f"{prefix}.action_layout",
              f"source {self.source!r} gives layouts {SOURCE_LAYOUTS[self.source]}, "
              f"got {self.action_layout!r}")
        check_choice(self.normalization, NORMALIZATIONS, f"{prefix}.normalization")
        check_choice(self.on_error, ON_ERROR_MODES, f"{prefix}.on_error")
        check_choice(self.feature_source, FEATURE_SOURCES, f"{prefix}.feature_source")
        check_choice(self.feature_cache, FEATURE_CACHE_MODES, f"{prefix}.feature_cache")
        check(self.feature_cache == "off" or self.feature_source in CACHED_FEATURE_SOURCES,
              f"{prefix}.feature_cache", f"caches hold the features of System-2 "
              f"{' or '.join(CACHED_FEATURE_SOURCES)}; with data.feature_source="
              f"{self.feature_source!r} set it to 'off'")
        check(not self.scene_token or self.source == "lerobot", f"{prefix}.scene_token",
              f"needs data.source='lerobot' (a dataset with observation.environment_state), "
              f"got source {self.source!r}")
        check(self.source != "egodex" or bool(self.path), f"{prefix}.path",
              "must name a folder of EgoDex HDF5 files when source='egodex'")
        check(self.source != "lerobot" or bool(self.path), f"{prefix}.path",
              "must name a LeRobot dataset root (with meta/info.json) when source='lerobot'")
        for name in ("num_synthetic_episodes", "synthetic_episode_len", "chunk_len", "batch_size",
                     "num_context_tokens"):
            check(getattr(self, name) > 0, f"{prefix}.{name}", f"must be positive, got {getattr(self, name)}")
        check(not self.images or self.source in IMAGE_SOURCES, f"{prefix}.images",
              f"needs data with camera video (source one of {IMAGE_SOURCES}: EgoDex MP4s, or a "
              f"LeRobot dataset recorded with the head camera), got source {self.source!r}")
        check(self.image_height > 0 and self.image_width > 0, f"{prefix}.image_height",
              f"image of zero size: {self.image_height}x{self.image_width}")
        check(not self.depth or self.images, f"{prefix}.depth",
              "depth comes with the camera frames: set data.images=True as well")
        check(not self.depth or self.source == "lerobot", f"{prefix}.depth",
              f"needs a LeRobot dataset recorded with the head camera's depth (make demos "
              f"ARGS=\"--camera --depth\"), got source {self.source!r}")
        check(self.frame_tolerance_s >= 0, f"{prefix}.frame_tolerance_s",
              f"must be >= 0 seconds (0: half a frame period), got {self.frame_tolerance_s}")
        check(self.prefetch >= 0, f"{prefix}.prefetch", "must be >= 0")
        check(self.max_samples >= 0, f"{prefix}.max_samples", "must be >= 0")
        check(0.0 <= self.min_confidence <= 1.0, f"{prefix}.min_confidence", "must lie in [0, 1]")
        if self.source in ("synthetic", "synthetic_g1"):
            check(self.window_frames <= self.synthetic_episode_len, f"{prefix}.chunk_len",
                  f"a window of {self.window_frames} frames (chunk of {self.chunk_len}) does not "
                  f"fit in an episode of {self.synthetic_episode_len} frames")


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    """AdamW with warmup, a schedule, gradient clipping and EMA weights."""

    learning_rate: float = 1e-4  # peak learning rate (Psi-0: 1e-4)
    schedule: str = "cosine"  # "cosine" decay after warmup, or "constant"
    warmup_steps: int = 100  # linear warmup from 0
    final_lr_fraction: float = 0.1  # cosine decays to this fraction of the peak
    weight_decay: float = 1e-4  # decoupled weight decay (AdamW)
    b1: float = 0.9
    b2: float = 0.95
    eps: float = 1e-8
    grad_clip_norm: float = 1.0  # global-norm clipping; 0 disables
    ema_decay: float = 0.999  # EMA of weights used for inference; 0 disables
    # Ramp the EMA in: step t uses min(ema_decay, (1 + t) / (10 + t)). A fixed 0.999 from step 0
    # still gives the initial weights 0.999**1500 = 22% of the average after 1,500 steps, and
    # the inference weights of a short run from scratch are then mostly untrained.
    ema_warmup: bool = True

    def validate(self, prefix: str = "optim") -> None:
        check(self.learning_rate > 0, f"{prefix}.learning_rate", "must be positive")
        check_choice(self.schedule, SCHEDULES, f"{prefix}.schedule")
        check(self.warmup_steps >= 0, f"{prefix}.warmup_steps", "must be >= 0")
        check(0 <= self.final_lr_fraction <= 1, f"{prefix}.final_lr_fraction", "must lie in [0, 1]")
        check(self.weight_decay >= 0, f"{prefix}.weight_decay", "must be >= 0")
        check(0 <= self.b1 < 1 and 0 <= self.b2 < 1, f"{prefix}.b1", "Adam betas must lie in [0, 1)")
        check(self.grad_clip_norm >= 0, f"{prefix}.grad_clip_norm", "must be >= 0")
        check(0 <= self.ema_decay < 1, f"{prefix}.ema_decay", "must lie in [0, 1)")


@dataclasses.dataclass(frozen=True)
class MeshConfig:
    """Device mesh: data-parallel axis times FSDP axis must equal the device count."""

    data: int = -1  # data-parallel devices; -1 = all devices not used by fsdp
    fsdp: int = 1  # devices each parameter is sharded over (1 = plain data parallel)

    def validate(self, prefix: str = "mesh") -> None:
        check(self.data == -1 or self.data > 0, f"{prefix}.data", "must be -1 or positive")
        check(self.fsdp > 0, f"{prefix}.fsdp", "must be positive")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One System-1 training run (pretraining, post-training or fine-tuning)."""

    name: str = "debug"  # registry name this config came from
    model: MMDiTConfig = MMDiTConfig()
    flow: FlowConfig = FlowConfig()
    data: DataConfig = DataConfig()
    optim: OptimizerConfig = OptimizerConfig()
    mesh: MeshConfig = MeshConfig()
    num_steps: int = 200  # optimizer steps in the run
    seed: int = 0  # root of every RNG stream in the run
    run_dir: str = ""  # where checkpoints, metrics and plots go; "" = runs/<name>
    overwrite: bool = False  # allow replacing an existing run directory
    resume: bool = False  # continue from the newest checkpoint in run_dir
    log_every: int = 10  # steps between metric records
    checkpoint_every: int = 100  # steps between checkpoints (the last step is always saved)
    keep_checkpoints: int = 3  # newest checkpoints kept on disk
    tensorboard: bool = True  # also write TensorBoard event files
    progress_bar: bool = True  # show a tqdm bar with throughput and ETA
    # Run dir (or checkpoints folder) of an earlier stage whose EMA weights start this run; its
    # layout-specific projections are re-initialised when its action layout differs. "" = from
    # scratch. Ignored on resume, where the train state already holds everything.
    init_from: str = ""
    # The frozen System-2 when data.feature_source is "qwen3_vl" or "points3d" (preset or
    # model_dir, layer, image size, text buckets, width, seed, points3d's sampling); recorded
    # in the checkpoint so that the closed loop rebuilds the same one. Unused with the text
    # stand-in.
    system2: System2Config = System2Config(source="qwen3_vl")

    def validate(self) -> None:
        self.model.validate()
        self.flow.validate()
        self.data.validate()
        self.optim.validate()
        self.mesh.validate()
        check(self.num_steps > 0, "num_steps", f"must be positive, got {self.num_steps}")
        check(self.log_every > 0, "log_every", "must be positive")
        check(self.checkpoint_every > 0, "checkpoint_every", "must be positive")
        check(self.keep_checkpoints > 0, "keep_checkpoints", "must be positive")
        check(self.data.chunk_len <= self.model.max_action_len, "data.chunk_len",
              f"{self.data.chunk_len} exceeds model.max_action_len={self.model.max_action_len}")
        # A delay of the whole chunk would leave no action in the loss.
        check(not self.flow.training_rtc or self.flow.rtc_max_delay < self.data.chunk_len,
              "flow.rtc_max_delay",
              f"{self.flow.rtc_max_delay} must be below data.chunk_len={self.data.chunk_len} "
              "with flow.training_rtc (at least one action of every chunk is learned)")
        check(self.optim.warmup_steps <= self.num_steps, "optim.warmup_steps",
              f"{self.optim.warmup_steps} exceeds num_steps={self.num_steps}")
        check(not (self.overwrite and self.resume), "resume", "resume and overwrite exclude each other")
        if self.model.rope_3d:
            self.check_rope_3d()
        if self.data.feature_source in DEVICE_FEATURE_SOURCES:
            self.check_system2()
        if self.init_from:
            # --overwrite would delete the weights before they are read.
            source = os.path.abspath(self.init_from)
            run_dir = os.path.abspath(self.resolved_run_dir)
            check(source != run_dir and not source.startswith(run_dir + os.sep), "init_from",
                  f"{self.init_from!r} lies inside this run's own directory {run_dir!r}")

    def check_rope_3d(self) -> None:
        """`model.rope_3d` rotates by 3D positions: the context's must come from the feature
        source (only points3d gives them) and the hands' from the proprio's arm joints (g1_36)."""
        check(self.data.feature_source in POSITIONED_FEATURE_SOURCES, "model.rope_3d",
              f"rotates attention by the context tokens' 3D positions, but "
              f"data.feature_source={self.data.feature_source!r} gives none (only "
              f"{' or '.join(POSITIONED_FEATURE_SOURCES)} does); set data.feature_source="
              f"'points3d' or model.rope_3d=False")
        check(self.data.action_layout == "g1_36", "model.rope_3d",
              f"places the hands by forward kinematics of the g1_36 proprio's arm joints, but "
              f"data.action_layout={self.data.action_layout!r}; set model.rope_3d=False")

    def check_system2(self) -> None:
        """With a System-2 on device (data.feature_source 'qwen3_vl' or 'points3d'): System-2
        reads the loader's frames at its own size (the closed loop renders the camera at that
        size, so both see the same pixels), and its tokens fill exactly the context System-1
        is built for."""
        system2, data = self.system2, self.data
        source = data.feature_source
        system2.validate("system2")
        check(system2.source == source, "system2.source",
              f"data.feature_source={source!r} needs system2.source={source!r}, got "
              f"{system2.source!r}")
        check(data.images, "data.images",
              f"data.feature_source={source!r} encodes each window's camera frame: set "
              "data.images=True (a dataset recorded with make demos ARGS=\"--camera\")")
        if source == "points3d":
            check(data.depth, "data.depth",
                  "data.feature_source='points3d' unprojects each window's depth: set "
                  "data.depth=True (a dataset recorded with make demos ARGS=\"--camera "
                  "--depth\")")
        check(not data.scene_token, "data.scene_token",
              "the privileged scene token goes with the text stand-in (System-2 'oracle'); "
              f"data.feature_source={source!r} reads the camera instead")
        check((data.image_height, data.image_width) == (system2.image_height, system2.image_width),
              "data.image_height",
              f"frames are read at {data.image_height}x{data.image_width} but System-2 takes "
              f"{system2.image_height}x{system2.image_width} (system2.image_height/width); "
              "make them equal so training sees the frames the closed loop renders")
        check(system2.feature_dim == self.model.context_dim, "system2.feature_dim",
              f"{system2.feature_dim} (0 = the VLM's hidden size) must equal "
              f"model.context_dim={self.model.context_dim}")
        given = ("max(system2.text_buckets)" if source == "qwen3_vl" else
                 "system2.num_tokens + system2.num_points")
        check(data.num_context_tokens == system2.context_tokens, "data.num_context_tokens",
              f"{data.num_context_tokens}, but {source} gives {given}="
              f"{system2.context_tokens} tokens")

    @property
    def resolved_run_dir(self) -> str:
        return self.run_dir or f"runs/{self.name}"
