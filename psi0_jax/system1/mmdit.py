"""System-1 action expert: an MM-DiT that predicts the flow-matching velocity of an action chunk.

Two token streams share one joint attention per block (SD3's MM-DiT):

- the context stream holds the System-2 feature tokens (projected to `width`) followed by one
  proprioception token;
- the action stream holds the noisy action chunk (projected to `width`).

Each stream keeps its own weights (adaLN-Zero modulation, LayerNorms, QKV, output projection, MLP);
only the attention mixes them. Flow time tau conditions every block through adaLN: one tau per
example [b], or one per action token [b, h] (training-time real-time chunking gives an executed
prefix tau = 1). Per-token time modulates each action token by its own time embedding, while the
context stream keeps one modulation per example, from the time of the chunk's last action token
(never part of a prefix, which is shorter than the chunk: the time of the actions still to be
denoised; Psi-0's MM-DiT does the same). The last block
is "pre-only" on the context side: context tokens still supply keys and values, but nothing reads
their updated state, so the block skips their queries, output projection and MLP.

Positions: RoPE rotates action tokens by their index in the chunk, 0 .. h-1. Context tokens are
left unrotated, which is the same as placing them all at position 0 (a rotation by angle 0 is the
identity). The System-2 features already carry their own positional information from the VLM, so
the action output is invariant to the order of context tokens, and every action query sees the
whole context at relative offset equal to its own index in the chunk.

3D relative positions (`rope_3d`, 3D Flow Actor's recipe; off by default, which leaves the
network and its outputs as they were): of each head's dim pairs, the first keep the chunk-index
rotation above (at the frequencies of a head of that many dims) and the last `rope_3d_dims / 2`
turn by 3D positions, split into a left-hand group and a right-hand group of x, y, z at
sinusoidal frequencies (wavelengths `rope_3d_max_wavelength` .. `rope_3d_min_wavelength`
metres). An action token's queries and keys turn by the left hand's position in the left group
and the right hand's in the right group (the same for every action token of a chunk, so among
themselves they still differ by chunk index only); a context token's turn by its own position
in both groups. The score of an action query against a scene key is then a function of the
(hand - point) offsets, relative in space, never of where the frame's origin is; among context
tokens it depends on their mutual offsets. Positions are in the frame the points are in
(points3d: the torso link's, where `envs.g1.hand_kinematics` also places the hands). Tokens
without a position sit at that frame's origin, the torso: the instruction's words (points3d
gives them 0) and the proprio token (`proprio_position`, 0 unless given), so an action token
reads them at its hands' offsets from the torso. A common translation of every position, the
proprio token's included, leaves the output unchanged.

Real-time chunking options (Xiaomi-Robotics-0's; each a config flag, off by default): a
Λ-shaped mask of the action stream's attention, or one that hides what follows a clean prefix
from it (`attention_mask`); RoPE positions of the tokens still to be denoised shifted beyond
the prefix's (`rope_positions`); a learned attention sink per block (`joint_attention`).

Apply with `MMDiT(config).apply({"params": params}, ...)` where `params = init_params(...)`.
With `config.scan_layers`, the depth - 1 full blocks run as one `nn.scan` over stacked weights
(params["blocks"]["block"], leading axis depth - 1) and the last block stays `block_{depth-1}`;
`stack_block_params` / `unstack_block_params` convert params between the two layouts.
Flow time follows DESIGN.md section 2: tau = 0 is pure noise, tau = 1 the clean chunk.
"""

from __future__ import annotations

import difflib
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from psi0_jax.configs.base import check
from psi0_jax.configs.system1 import MMDiTConfig

# Sinusoidal time features want a wide input range: tau in [0, 1] is stretched to the
# 0..1000 range of DiT/SD3 timesteps so the slow frequencies still resolve small changes of tau.
FLOW_TIME_SCALE = 1000.0
SINUSOID_MAX_PERIOD = 10_000.0
LAYER_NORM_EPS = 1e-6
RMS_NORM_EPS = 1e-6
# Shape strings of one axis are written " b": the leading space stops linters from reading
# "b" as a forward-referenced name.

# The parameters whose meaning depends on the action layout: the projections that read the
# proprio vector and the noisy actions, and the one that writes the velocity. Everything else
# (time embedding, context projection, blocks, final adaLN) is the layout-agnostic trunk that a
# later stage on another embodiment keeps. Paths into the params tree, as MMDiT names them.
LAYOUT_SPECIFIC_PARAMS: tuple[tuple[str, ...], ...] = (
    ("proprio_in",),
    ("action_in",),
    ("final_layer", "out"),
)


# ----------------------------------------------------------------------------------------------
# Numerics helpers (norms, modulation and RoPE run in float32, whatever the compute dtype)


def _modulated_layer_norm(
    tokens: Float[Array, "b t d"], shift: Float[Array, "b _ d"], scale: Float[Array, "b _ d"]
) -> Float[Array, "b t d"]:
    """LayerNorm without learned affine; adaLN supplies shift and scale from the condition,
    one per example ([b, 1, d]) or one per token ([b, t, d])."""
    x = tokens.astype(jnp.float32)
    mean = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x - mean), axis=-1, keepdims=True)
    normed = (x - mean) * jax.lax.rsqrt(var + LAYER_NORM_EPS)
    modulated = normed * (1.0 + scale.astype(jnp.float32)) + shift.astype(jnp.float32)
    return modulated.astype(tokens.dtype)


def rope_tables(max_len: int, head_dim: int, theta: float) -> tuple[np.ndarray, np.ndarray]:
    """cos and sin of the RoPE angles, each [max_len, head_dim // 2] in float32."""
    inv_freq = theta ** (-np.arange(0, head_dim, 2, dtype=np.float64) / head_dim)
    angles = np.arange(max_len, dtype=np.float64)[:, None] * inv_freq[None, :]
    return np.cos(angles).astype(np.float32), np.sin(angles).astype(np.float32)


def rope_at(positions: Int[Array, "b t"], head_dim: int, theta: float
            ) -> tuple[Float[Array, "b t d2"], Float[Array, "b t d2"]]:
    """cos and sin of the RoPE angles at per-example positions (any integers), float32."""
    inv_freq = (theta ** (-np.arange(0, head_dim, 2, dtype=np.float64) / head_dim)).astype(
        np.float32)
    angles = jnp.asarray(positions, jnp.float32)[..., None] * inv_freq
    return jnp.cos(angles), jnp.sin(angles)


def apply_rope(
    x: Float[Array, "b t n d"],
    cos: Float[Array, "t d2"] | Float[Array, "b t d2"],
    sin: Float[Array, "t d2"] | Float[Array, "b t d2"],
) -> Float[Array, "b t n d"]:
    """Rotate pairs (x[i], x[i + d/2]) by position-dependent angles (the "rotate half" form);
    the angles are shared by the batch [t, d2] or per example [b, t, d2]."""
    x1, x2 = jnp.split(x, 2, axis=-1)
    cos = cos[None, :, None, :] if cos.ndim == 2 else cos[:, :, None, :]
    sin = sin[None, :, None, :] if sin.ndim == 2 else sin[:, :, None, :]
    return jnp.concatenate([x1 * cos - x2 * sin, x1 * sin + x2 * cos], axis=-1)


def rope_positions(prefix_tokens: Bool[Array, "b h"], noisy_offset: int) -> Int[Array, "b h"]:
    """RoPE position of each action token: its index in the chunk, plus `noisy_offset` on the
    tokens still to be denoised (every token that is not part of the clean prefix)."""
    index = jnp.arange(prefix_tokens.shape[1], dtype=jnp.int32)[None, :]
    return index + jnp.where(prefix_tokens, 0, noisy_offset).astype(jnp.int32)


def rope_3d_wavelengths(config: MMDiTConfig) -> np.ndarray:
    """The 3D rotation's wavelengths in metres, [frequencies], geometric from the longest to
    the shortest (`MMDiTConfig.rope_3d_max_wavelength` .. `rope_3d_min_wavelength`)."""
    count = config.rope_3d_frequencies
    ratio = config.rope_3d_min_wavelength / config.rope_3d_max_wavelength
    steps = np.arange(count, dtype=np.float64) / max(count - 1, 1)
    return (config.rope_3d_max_wavelength * ratio ** steps).astype(np.float32)


def rope_3d_angles(positions: Float[Array, "b t 2 3"], wavelengths: np.ndarray
                   ) -> Float[Array, "b t p"]:
    """The angles of the 3D pairs of each token, from its position in the left-hand group and
    in the right-hand group: 2 pi x / wavelength for every group, axis and wavelength, in that
    order (p = 2 * 3 * frequencies), float32."""
    angles = (2.0 * np.pi) * positions.astype(jnp.float32)[..., None] / wavelengths
    return angles.reshape(*positions.shape[:2], -1)


def rope_3d_tables(
    config: MMDiTConfig,
    index_positions: Int[Array, "b h"],
    context_positions: Float[Array, "b n 3"],
    hand_positions: Float[Array, "b 2 3"],
) -> tuple[tuple[Array, Array], tuple[Array, Array]]:
    """((cos, sin) of the action tokens [b, h, d2], (cos, sin) of the context tokens
    [b, n, d2]) with `rope_3d` (module doc): the head's first pairs turn by the chunk index
    on action tokens (as without `rope_3d`, at the frequencies of a head of the remaining
    dims) and not at all on the context; the last 3D pairs turn by the hands' positions on
    action tokens and by each context token's own position, in both groups, on the context."""
    head_dim = config.width // config.num_heads
    wavelengths = rope_3d_wavelengths(config)
    index_cos, index_sin = rope_at(index_positions, head_dim - config.rope_3d_dims,
                                   config.rope_theta)
    batch, chunk_len = index_positions.shape
    hands = jnp.broadcast_to(hand_positions[:, None], (batch, chunk_len, 2, 3))
    action_angles = rope_3d_angles(hands, wavelengths)
    num_context = context_positions.shape[1]
    both_groups = jnp.broadcast_to(context_positions[:, :, None], (batch, num_context, 2, 3))
    context_angles = rope_3d_angles(both_groups, wavelengths)
    # The context's index pairs do not turn: cos 1, sin 0.
    unturned = (batch, num_context, index_cos.shape[-1])
    action = (jnp.concatenate([index_cos, jnp.cos(action_angles)], -1),
              jnp.concatenate([index_sin, jnp.sin(action_angles)], -1))
    context = (jnp.concatenate([jnp.ones(unturned, jnp.float32), jnp.cos(context_angles)], -1),
               jnp.concatenate([jnp.zeros(unturned, jnp.float32), jnp.sin(context_angles)], -1))
    return action, context


def attention_mask(
    mode: str, lambda_window: int, key_mask: Bool[Array, "b n"], prefix_tokens: Bool[Array, "b h"]
) -> Bool[Array, "b t s"]:
    """Which key each query of the joint attention sees, queries and keys both [context
    (`key_mask` marks the valid ones); action tokens], for `MMDiTConfig.action_attention`
    "lambda" or "prefix" (its comment has the definitions).

    In both the context sees no action token: it feeds every action token in the next block,
    so what it read from a token still to be denoised would reach the prefix that way.
    """
    batch, chunk_len = prefix_tokens.shape
    context_cols = jnp.broadcast_to(key_mask[:, None, :], (batch, key_mask.shape[1],
                                                           key_mask.shape[1]))
    context_rows = jnp.concatenate(
        [context_cols, jnp.zeros((batch, key_mask.shape[1], chunk_len), bool)], axis=2)
    query = jnp.arange(chunk_len)[:, None]
    key = jnp.arange(chunk_len)[None, :]
    if mode == "lambda":
        # Causal within a window: the mask's band below the diagonal (XR0's local causal mask).
        visible = (key <= query) & (key >= query - lambda_window)
        action_action = jnp.broadcast_to(visible[None], (batch, chunk_len, chunk_len))
    elif mode == "prefix":
        action_action = ~prefix_tokens[:, :, None] | prefix_tokens[:, None, :]
    else:
        raise ValueError(f"attention_mask: mode must be 'lambda' or 'prefix', got {mode!r}")
    action_context = jnp.broadcast_to(key_mask[:, None, :], (batch, chunk_len,
                                                             key_mask.shape[1]))
    action_rows = jnp.concatenate([action_context, action_action], axis=2)
    return jnp.concatenate([context_rows, action_rows], axis=1)


def flow_time_features(flow_time: Float[Array, "*t"], dim: int) -> Float[Array, "*t dim"]:
    """Sinusoidal features of flow time (per example [b] or per token [b, h]), float32."""
    half = dim // 2
    freqs = jnp.exp(-math.log(SINUSOID_MAX_PERIOD) * jnp.arange(half, dtype=jnp.float32) / half)
    angles = (flow_time.astype(jnp.float32) * FLOW_TIME_SCALE)[..., None] * freqs
    return jnp.concatenate([jnp.cos(angles), jnp.sin(angles)], axis=-1)


# The condition a block reads: one vector per example [b, d] for both streams, or, with
# per-token time, (context [b, d], action [b, h, d]).
Conditioning = Array | tuple[Array, Array]


def _stream_conditions(cond: Conditioning | None) -> tuple[Array | None, Array | None]:
    """(context condition, action condition) of a block's `cond`."""
    if isinstance(cond, tuple):
        return cond
    return cond, cond


def _over_tokens(modulation: Float[Array, "b m"] | Float[Array, "b t m"]) -> Array:
    """adaLN vectors broadcast over a stream's tokens: one per example [b, m] -> [b, 1, m];
    one per token [b, t, m] as it is."""
    return modulation[:, None, :] if modulation.ndim == 2 else modulation


def _dense(config: MMDiTConfig, features: int, *, zero_init: bool = False,
           name: str | None = None) -> nn.Dense:
    # Zero-initialised layers make each residual branch, and the final output, start at exactly
    # zero (adaLN-Zero); the rest use DiT's Xavier-uniform init.
    kernel_init = nn.initializers.zeros_init() if zero_init else nn.initializers.xavier_uniform()
    return nn.Dense(
        features,
        dtype=jnp.dtype(config.dtype),
        param_dtype=jnp.dtype(config.param_dtype),
        kernel_init=kernel_init,
        bias_init=nn.initializers.zeros_init(),
        name=name,
    )


def _attention_implementation(config: MMDiTConfig) -> str:
    if config.attention_impl == "cudnn":
        backend = jax.default_backend()
        check(backend == "gpu", "model.attention_impl",
              f"'cudnn' flash attention needs a GPU, but the JAX backend is {backend!r}; "
              "use attention_impl='xla' here")
        check(config.dtype == "bfloat16", "model.attention_impl",
              f"'cudnn' flash attention runs in bfloat16 only, but model.dtype is "
              f"{config.dtype!r}; set dtype='bfloat16' or attention_impl='xla'")
    return config.attention_impl


# ----------------------------------------------------------------------------------------------
# Modules


# cuDNN's fused attention with a mask (passed as a bias) trains only on even sequence lengths;
# padding both lengths to a multiple of 8 also keeps its tiles aligned. Padded keys are masked
# out and padded queries are dropped, so the result equals the unpadded attention.
CUDNN_SEQ_MULTIPLE = 8


def joint_attention(
    queries: Float[Array, "b t heads dh"],
    keys: Float[Array, "b s heads dh"],
    values: Float[Array, "b s heads dh"],
    key_mask: Bool[Array, "b s"] | Bool[Array, "b t s"],
    implementation: str,
    pad_multiple: int | None = None,
    sink: tuple[Float[Array, "heads dh"], Float[Array, "heads dh"]] | None = None,
) -> Float[Array, "b t heads dh"]:
    """Attention of `queries` over the valid `keys`, in the [B, T, N, H] layout; both sequence
    lengths are padded to `pad_multiple` first (default: what the implementation needs).

    `key_mask` marks the valid keys for every query [b, s], or per query [b, t, s]. A `sink`
    (key, value) per head is one more key that every query sees, in the same softmax: the
    weights over the keys and the sink sum to one."""
    if sink is not None:
        batch, heads, head_dim = keys.shape[0], keys.shape[2], keys.shape[3]
        sink_key, sink_value = (jnp.broadcast_to(x.astype(keys.dtype)[None, None],
                                                 (batch, 1, heads, head_dim)) for x in sink)
        keys = jnp.concatenate([sink_key, keys], axis=1)
        values = jnp.concatenate([sink_value.astype(values.dtype), values], axis=1)
        key_mask = jnp.concatenate(
            [jnp.ones(key_mask.shape[:-1] + (1,), bool), key_mask.astype(bool)], axis=-1)
    num_queries = queries.shape[1]
    if pad_multiple is None:
        pad_multiple = CUDNN_SEQ_MULTIPLE if implementation == "cudnn" else 1
    if pad_multiple > 1:
        pad_q = -num_queries % pad_multiple
        pad_k = -keys.shape[1] % pad_multiple
        queries = jnp.pad(queries, ((0, 0), (0, pad_q), (0, 0), (0, 0)))
        keys = jnp.pad(keys, ((0, 0), (0, pad_k), (0, 0), (0, 0)))
        values = jnp.pad(values, ((0, 0), (0, pad_k), (0, 0), (0, 0)))
        key_mask = jnp.pad(key_mask, ((0, 0),) * (key_mask.ndim - 1) + ((0, pad_k),))
        if key_mask.ndim == 3:
            # Padded queries are dropped; seeing the keys keeps their rows finite.
            key_mask = jnp.pad(key_mask, ((0, 0), (0, pad_q), (0, 0)), constant_values=True)
    batch, padded_queries = queries.shape[:2]
    if key_mask.ndim == 3:
        mask = key_mask[:, None]
    else:
        mask = jnp.broadcast_to(key_mask[:, None, None, :],
                                (batch, 1, padded_queries, key_mask.shape[1]))
    attended = jax.nn.dot_product_attention(queries, keys, values, mask=mask,
                                            implementation=implementation)
    return attended[:, :num_queries]


class HeadRMSNorm(nn.Module):
    """QK-norm: RMSNorm over each head's features with a learned scale; returns float32."""

    config: MMDiTConfig

    @nn.compact
    def __call__(self, x: Float[Array, "b t n d"]) -> Float[Array, "b t n d"]:
        head_dim = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones_init(), (head_dim,),
                           jnp.dtype(self.config.param_dtype))
        x = x.astype(jnp.float32)
        normed = x * jax.lax.rsqrt(jnp.mean(jnp.square(x), axis=-1, keepdims=True) + RMS_NORM_EPS)
        return normed * scale.astype(jnp.float32)


class FlowTimeEmbedding(nn.Module):
    """Flow time tau -> conditioning vector of size `width` (sinusoids, then an MLP), per
    example [b] -> [b, d] or per token [b, h] -> [b, h, d]."""

    config: MMDiTConfig

    @nn.compact
    def __call__(self, flow_time: Float[Array, "*t"]) -> Float[Array, "*t d"]:
        features = flow_time_features(flow_time, self.config.time_embed_dim)
        hidden = nn.silu(_dense(self.config, self.config.width, name="hidden")(features))
        return _dense(self.config, self.config.width, name="out")(hidden)


class StreamLayers(nn.Module):
    """One stream's weights inside a joint block: everything except the shared attention.

    `pre_only` streams (the context in the last block) only provide keys and values.
    """

    config: MMDiTConfig
    pre_only: bool = False

    def setup(self):
        cfg = self.config
        width = cfg.width
        # Pre-only: (shift, scale) for the attention input. Otherwise shift/scale/gate for
        # attention and for the MLP.
        self.modulation = _dense(cfg, (2 if self.pre_only else 6) * width, zero_init=True)
        self.key_norm = HeadRMSNorm(cfg)
        if self.pre_only:
            self.key_value = _dense(cfg, 2 * width)
        else:
            self.query_key_value = _dense(cfg, 3 * width)
            self.query_norm = HeadRMSNorm(cfg)
            self.attention_out = _dense(cfg, width)
            self.mlp_hidden = _dense(cfg, int(width * cfg.mlp_ratio))
            self.mlp_out = _dense(cfg, width)

    def modulation_of(self, cond: Float[Array, "*b d"]) -> Float[Array, "*b m"]:
        """The adaLN shifts, scales and gates (concatenated) for conditioning vector `cond`
        (one per example, or one per token)."""
        return self.modulation(nn.silu(cond))

    def attention_inputs(
        self,
        tokens: Float[Array, "b t d"],
        cond: Float[Array, "b d"] | Float[Array, "b t d"] | None,
        rope: tuple[Array, Array] | None,
        modulation: Float[Array, "b m"] | Float[Array, "b t m"] | None = None,
    ) -> tuple[Array | None, Array, Array, tuple[Array, ...]]:
        """Queries (None when pre-only), keys and values as [b, t, heads, head_dim].
        `modulation` (from `modulation_of`) replaces the computation from `cond`; either is
        one vector per example or one per token."""
        cfg = self.config
        dtype = jnp.dtype(cfg.dtype)
        num_chunks = 2 if self.pre_only else 6
        if modulation is None:
            modulation = self.modulation_of(cond)
        modulation = jnp.split(_over_tokens(modulation), num_chunks, axis=-1)
        normed = _modulated_layer_norm(tokens, shift=modulation[0], scale=modulation[1])

        heads_shape = (*tokens.shape[:2], cfg.num_heads, cfg.width // cfg.num_heads)
        if self.pre_only:
            query = None
            key, value = jnp.split(self.key_value(normed), 2, axis=-1)
        else:
            query, key, value = jnp.split(self.query_key_value(normed), 3, axis=-1)
            query = self.query_norm(query.reshape(heads_shape))
        key = self.key_norm(key.reshape(heads_shape))
        if rope is not None:
            key = apply_rope(key, *rope)
            query = None if query is None else apply_rope(query, *rope)
        query = None if query is None else query.astype(dtype)
        return query, key.astype(dtype), value.reshape(heads_shape), tuple(modulation)

    def residual_update(
        self,
        tokens: Float[Array, "b t d"],
        attended: Float[Array, "b t n h"],
        modulation: tuple[Array, ...],
    ) -> Float[Array, "b t d"]:
        _, _, attention_gate, mlp_shift, mlp_scale, mlp_gate = modulation
        attended = attended.reshape(tokens.shape)
        tokens = tokens + attention_gate * self.attention_out(attended)
        hidden = _modulated_layer_norm(tokens, shift=mlp_shift, scale=mlp_scale)
        # tanh-approximate GELU, as in DiT and SD3.
        return tokens + mlp_gate * self.mlp_out(nn.gelu(self.mlp_hidden(hidden), approximate=True))


class JointBlock(nn.Module):
    """Per-stream weights, one attention over [context; action]."""

    config: MMDiTConfig
    context_pre_only: bool = False

    @nn.compact
    def __call__(
        self,
        context: Float[Array, "b n d"],
        action: Float[Array, "b h d"],
        key_mask: Bool[Array, "b s"],
        cond: Conditioning | None,
        rope_cos: Float[Array, "h d2"],
        rope_sin: Float[Array, "h d2"],
        modulation: tuple[Array, Array] | None = None,
        modulation_only: bool = False,
        context_rope: tuple[Array, Array] | None = None,
    ):
        """The block's update of both streams; with `modulation_only`, just the (context,
        action) adaLN vectors for `cond` (what `modulation` takes back in a later call).
        `cond` is one vector per example or, with per-token time, (context [b, d], action
        [b, h, d]); the action entry of `modulation` is likewise [b, m] or [b, h, m].
        `context_rope` (cos, sin) [b, n, d2] rotates the context's queries and keys (with
        `rope_3d`); None leaves them unrotated."""
        context_layers = StreamLayers(self.config, pre_only=self.context_pre_only, name="context")
        action_layers = StreamLayers(self.config, name="action")
        context_cond, action_cond = _stream_conditions(cond)
        if modulation_only:
            return context_layers.modulation_of(context_cond), action_layers.modulation_of(
                action_cond)
        context_mod_in, action_mod_in = (None, None) if modulation is None else modulation
        context_q, context_k, context_v, context_mod = context_layers.attention_inputs(
            context, context_cond, rope=context_rope, modulation=context_mod_in)
        action_q, action_k, action_v, action_mod = action_layers.attention_inputs(
            action, action_cond, rope=(rope_cos, rope_sin), modulation=action_mod_in)

        keys = jnp.concatenate([context_k, action_k], axis=1)
        values = jnp.concatenate([context_v, action_v], axis=1)
        # Nothing reads a pre-only context's new state, so only action tokens need to query.
        queries = action_q if self.context_pre_only else jnp.concatenate(
            [context_q, action_q], axis=1)
        if self.context_pre_only and key_mask.ndim == 3:
            key_mask = key_mask[:, -action.shape[1]:]
        attended = joint_attention(queries, keys, values, key_mask,
                                   _attention_implementation(self.config),
                                   sink=attention_sink_params(self, self.config))

        num_context = context.shape[1]
        action_out = action_layers.residual_update(action, attended[:, -action.shape[1]:],
                                                   action_mod)
        if self.context_pre_only:
            return None, action_out
        context_out = context_layers.residual_update(context, attended[:, :num_context],
                                                     context_mod)
        return context_out, action_out


# Names of a block's attention-sink params (with `MMDiTConfig.attention_sink`), [heads, dh].
SINK_PARAMS = ("sink_key", "sink_value")


def attention_sink_params(block: nn.Module, config: MMDiTConfig
                          ) -> tuple[Array, Array] | None:
    """The block's learned sink key and value, declared on first use; None without a sink.
    The key starts at the scale of the normalised keys (unit RMS per feature) and the value
    at zero, so a fresh sink only takes attention away from the tokens."""
    if not config.attention_sink:
        return None
    shape = (config.num_heads, config.width // config.num_heads)
    dtype = jnp.dtype(config.param_dtype)
    return (block.param(SINK_PARAMS[0], nn.initializers.normal(1.0), shape, dtype),
            block.param(SINK_PARAMS[1], nn.initializers.zeros_init(), shape, dtype))


class PairedJointBlock(nn.Module):
    """A full JointBlock with its two streams run as one computation over stacked weights.

    The params are the JointBlock's, with the context and action StreamLayers stacked on a new
    leading axis under "streams" (`pair_stream_params`); the block reads them as they are and
    declares none, so it runs converted params but cannot initialise any. Action tokens are
    padded to the context's length (or the context to theirs), both streams go through every
    projection, norm and MLP together, and only the joint attention sees them unpadded. Each
    GEMM is then one batched GEMM with twice the weights, and each elementwise kernel serves
    both streams: at batch 1, where a block's time goes to launching many small kernels, that
    halves their number. The output equals `JointBlock`'s.
    """

    config: MMDiTConfig

    def _streams(self, method: str, *args, in_axes) -> Any:
        # An unbound StreamLayers (parent=None) applied per stream: jax.vmap over the stacked
        # params turns its dense layers into batched matmuls.
        layers = StreamLayers(self.config, parent=None)
        params = self.get_variable("params", PAIRED_STREAMS)
        check(params is not None, "params", "PairedJointBlock needs params in the paired "
              "layout (pair_stream_params); it cannot initialise its own")
        return jax.vmap(
            lambda p, *a: layers.apply({"params": p}, *a, method=getattr(StreamLayers, method)),
            in_axes=(0, *in_axes))(params, *args)

    def __call__(
        self,
        context: Float[Array, "b n d"] | None,
        action: Float[Array, "b h d"] | None,
        key_mask: Bool[Array, "b s"] | None,
        cond: Conditioning | None,
        rope_cos: Float[Array, "h d2"] | None,
        rope_sin: Float[Array, "h d2"] | None,
        modulation: tuple[Array, Array] | None = None,
        modulation_only: bool = False,
        context_rope: tuple[Array, Array] | None = None,
    ):
        if modulation is None:
            if isinstance(cond, tuple):
                # Per-token time: one call over both streams needs one shape, so the context's
                # per-example condition is broadcast over the action tokens and read back once.
                context_cond, action_cond = cond
                both = jnp.stack([jnp.broadcast_to(context_cond[:, None], action_cond.shape),
                                  action_cond])
                stacked = self._streams("modulation_of", both, in_axes=(0,))
                modulation = (stacked[0][:, 0], stacked[1])
            else:
                stacked = self._streams("modulation_of", cond, in_axes=(None,))
                modulation = (stacked[0], stacked[1])
        if modulation_only:
            return modulation
        context_mod, action_mod = modulation
        num_context, chunk_len = context.shape[1], action.shape[1]
        length = max(num_context, chunk_len)

        def pad(x: Array) -> Array:
            return jnp.pad(x, [(0, 0), (0, length - x.shape[1])] + [(0, 0)] * (x.ndim - 2))

        if action_mod.ndim == 2:
            stacked_modulation = jnp.stack([context_mod, action_mod])
        else:
            # Per-token action modulation: both streams get one vector per (padded) token.
            stacked_modulation = jnp.stack([
                jnp.broadcast_to(context_mod[:, None], (context_mod.shape[0], length,
                                                        context_mod.shape[-1])),
                pad(action_mod)])
        tokens = jnp.stack([pad(context), pad(action)])
        # Without `context_rope` the context stream is unrotated: cos 1, sin 0 is the identity
        # rotation. The action angles are shared [h, d2] or per example [b, h, d2]; with
        # `context_rope` both are per example.
        token_axis = rope_cos.ndim - 2
        lead = rope_cos.shape[:token_axis]
        rope_pad = ((0, 0),) * token_axis + ((0, length - chunk_len), (0, 0))
        if context_rope is None:
            context_cos = jnp.ones((*lead, length, rope_cos.shape[-1]), rope_cos.dtype)
            context_sin = jnp.zeros((*lead, length, rope_sin.shape[-1]), rope_sin.dtype)
        else:
            context_pad = ((0, 0), (0, length - num_context), (0, 0))
            context_cos, context_sin = (jnp.pad(x, context_pad) for x in context_rope)
        cos = jnp.stack([context_cos, jnp.pad(rope_cos, rope_pad)])
        sin = jnp.stack([context_sin, jnp.pad(rope_sin, rope_pad)])
        query, key, value, chunks = self._streams(
            "attention_inputs", tokens, None, (cos, sin), stacked_modulation,
            in_axes=(0, None, 0, 0))

        def unpadded(x: Array) -> Array:  # [2, b, L, ...] -> [b, n + h, ...]
            return jnp.concatenate([x[0][:, :num_context], x[1][:, :chunk_len]], axis=1)

        sink = None
        if self.config.attention_sink:
            sink = tuple(self.get_variable("params", name) for name in SINK_PARAMS)
        attended = joint_attention(unpadded(query), unpadded(key), unpadded(value), key_mask,
                                   _attention_implementation(self.config), sink=sink)
        attended = jnp.stack([pad(attended[:, :num_context]), pad(attended[:, num_context:])])
        out = self._streams("residual_update", tokens, attended, chunks, in_axes=(0, 0, 0))
        return out[0][:, :num_context], out[1][:, :chunk_len]


class ScannedJointBlock(nn.Module):
    """A full JointBlock in the step form `nn.scan` wants: (carry, inputs) -> (carry, output).

    The carry is (context, action); `modulation` is this layer's slice of the stacked adaLN
    vectors (None: computed from `cond`). With `modulation_only`, the carry passes through and
    the output is the block's (context, action) modulation, stacked over layers by the scan.
    """

    config: MMDiTConfig
    modulation_only: bool = False

    @nn.compact
    def __call__(
        self,
        carry: tuple[Array, Array] | None,
        key_mask: Bool[Array, "b s"] | None,
        cond: Conditioning | None,
        rope_cos: Float[Array, "h d2"] | None,
        rope_sin: Float[Array, "h d2"] | None,
        modulation: tuple[Array, Array] | None,
        context_rope: tuple[Array, Array] | None = None,
    ):
        block = JointBlock(self.config, name="block")
        if self.modulation_only:
            return carry, block(None, None, None, cond, None, None, modulation_only=True)
        context, action = carry
        return block(context, action, key_mask, cond, rope_cos, rope_sin,
                     modulation=modulation, context_rope=context_rope), None


# The params entry of the scanned blocks (with `scan_layers`): params[SCANNED_BLOCKS][
# SCANNED_BLOCK] is one JointBlock's tree with a leading layer axis of length depth - 1.
SCANNED_BLOCKS = "blocks"
SCANNED_BLOCK = "block"
# With paired streams, params["block_i"][PAIRED_STREAMS] holds block i's context and action
# StreamLayers stacked on a leading axis of 2 (context first), for every full block.
PAIRED_STREAMS = "streams"


def _scanned_blocks(config: MMDiTConfig, *, remat: bool = False,
                    modulation_only: bool = False) -> nn.Module:
    """The depth - 1 full blocks as one scanned module over stacked weights."""
    body = ScannedJointBlock
    if remat:
        # The scan already keeps XLA from merging the recomputation into the forward pass, so
        # the remat's own CSE barrier would only cost speed (flax's advice for remat in scan).
        body = nn.remat(body, prevent_cse=False)
    # key_mask, cond and the RoPE tables (the context's too) are the same for every layer; the
    # stacked modulations (when given) carry the layer on axis 1, behind the batch axis, as the
    # table holds them (per-token action entries [b, layer, h, m]), and the modulation-only
    # outputs are stacked the same way.
    scanned = nn.scan(
        body,
        variable_axes={"params": 0},
        split_rngs={"params": True},
        in_axes=(nn.broadcast, nn.broadcast, nn.broadcast, nn.broadcast, 1, nn.broadcast),
        out_axes=1,
        length=config.depth - 1,
    )
    return scanned(config, modulation_only=modulation_only, name=SCANNED_BLOCKS)


class FinalLayer(nn.Module):
    """adaLN (shift, scale) and a zero-initialised projection, so the initial velocity is 0."""

    config: MMDiTConfig

    @nn.compact
    def __call__(self, action: Float[Array, "b h d"] | None, cond: Conditioning | None,
                 modulation: Float[Array, "b m"] | Float[Array, "b h m"] | None = None,
                 modulation_only: bool = False):
        """Only the action stream reaches the output, so per-token time modulates each token
        by its own condition here as well."""
        if modulation is None:
            _, action_cond = _stream_conditions(cond)
            modulation = _dense(self.config, 2 * self.config.width, zero_init=True,
                                name="modulation")(nn.silu(action_cond))
        if modulation_only:
            return modulation
        shift, scale = jnp.split(_over_tokens(modulation), 2, axis=-1)
        normed = _modulated_layer_norm(action, shift=shift, scale=scale)
        return _dense(self.config, self.config.action_dim, zero_init=True, name="out")(normed)


class MMDiT(nn.Module):
    """The System-1 action expert; returns the flow-matching velocity in float32."""

    config: MMDiTConfig

    @nn.compact
    def __call__(
        self,
        context_tokens: Float[Array, "b n c"],
        context_mask: Bool[Array, "b n"],
        proprio: Float[Array, "b p"],
        noisy_actions: Float[Array, "b h a"],
        flow_time: Float[Array, " b"] | Float[Array, "b h"],
        modulations: dict[str, Any] | None = None,
        modulations_only: bool = False,
        paired_streams: bool = False,
        action_positions: Int[Array, "b h"] | None = None,
        context_positions: Float[Array, "b n 3"] | None = None,
        hand_positions: Float[Array, "b 2 3"] | None = None,
        proprio_position: Float[Array, "b 3"] | None = None,
    ):
        """The velocity [b, h, a] (float32).

        `flow_time` is one tau per example [b] or one per action token [b, h] (module doc:
        each action token is modulated by its own time, the context by the last token's).

        Flow time enters only through adaLN, so everything it conditions can be computed
        apart: `modulations_only=True` returns just those vectors for per-example `flow_time`
        (the other inputs may be None) as {"block_i": (context, action), "final": ...}, and
        passing them back as `modulations` skips their computation (`flow_time` is then
        unused). A sampler computes them for every Euler step before its loop, reading their
        weights, about a third of the model, once instead of once per step. For per-token
        time, the action entries given back may be per token, [b, h, m]
        (`token_modulations` builds them from the rows of two times).

        With `scan_layers`, the scanned blocks' entry is "blocks": (context [b, depth-1, m],
        action [b, depth-1, m] or per token [b, depth-1, h, m]), the layer axis behind the
        batch axis so that every leaf of the table has the flow-time batch first;
        "block_{depth-1}" and "final" are as above.

        `paired_streams=True` runs the full blocks as `PairedJointBlock`s, on params converted
        by `pair_stream_params` (the same function; fewer, larger kernels at small batch).

        The clean prefix, which `action_attention="prefix"` and `rope_noisy_offset` single
        out, is read from per-token flow time: the tokens at tau = 1 (no sampler draws 1 for a
        token still to be denoised; per-example time has no prefix). `action_positions`
        replaces the action tokens' RoPE positions (default: `rope_positions` of the
        prefix and `rope_noisy_offset`).

        With `rope_3d` (module doc), `context_positions` (each context token's 3D position,
        0 for a token without one) and `hand_positions` (left, right) are required, in the
        frame the points are in (points3d: the torso link's); `proprio_position` places the
        proprio token (default 0, that frame's origin, the torso). Without `rope_3d` all three
        are refused.
        """
        cfg = self.config
        last = cfg.depth - 1
        if cfg.scan_layers:
            check(cfg.depth >= 2, "model.scan_layers",
                  f"needs depth >= 2, got depth {cfg.depth}; set scan_layers=False")
        check(not (paired_streams and cfg.scan_layers), "model.scan_layers",
              "paired streams run unrolled blocks; unstack the params first "
              "(ActionExpert.unrolled)")

        def full_block(index: int, block_cls: type[nn.Module] = JointBlock) -> nn.Module:
            if index == last:
                return block_cls(cfg, context_pre_only=True, name=f"block_{index}")
            if paired_streams:
                return PairedJointBlock(cfg, name=f"block_{index}")
            return block_cls(cfg, name=f"block_{index}")
        if modulations_only:
            if flow_time.ndim != 1:
                raise ValueError(f"modulations_only takes one flow time per table row [k], got "
                                 f"shape {tuple(flow_time.shape)}; build per-token "
                                 "modulations from the rows with token_modulations")
            cond = FlowTimeEmbedding(cfg, name="flow_time_embed")(flow_time)
            if cfg.scan_layers:
                _, stacked = _scanned_blocks(cfg, modulation_only=True)(
                    None, None, cond, None, None, None, None)
                table: dict[str, Any] = {SCANNED_BLOCKS: stacked}
                unrolled = (last,)
            else:
                table = {}
                unrolled = tuple(range(cfg.depth))
            for index in unrolled:
                table[f"block_{index}"] = full_block(index)(
                    None, None, None, cond, None, None, modulation_only=True)
            table["final"] = FinalLayer(cfg, name="final_layer")(None, cond,
                                                                 modulation_only=True)
            return table
        _check_input_shapes(cfg, context_tokens, context_mask, proprio, noisy_actions, flow_time)
        _check_position_inputs(cfg, context_tokens.shape, context_positions, hand_positions,
                               proprio_position)
        _attention_implementation(cfg)  # fail before any work if cuDNN cannot run here
        batch, chunk_len = noisy_actions.shape[:2]

        cond: Conditioning | None = None
        if modulations is None:
            time_embedding = FlowTimeEmbedding(cfg, name="flow_time_embed")(flow_time)
            # Per-token time: the action tokens read their own rows, the context the last's.
            cond = (time_embedding if flow_time.ndim == 1
                    else (time_embedding[:, -1], time_embedding))
        context = _dense(cfg, cfg.width, name="context_in")(context_tokens)
        proprio_token = _dense(cfg, cfg.width, name="proprio_in")(proprio)[:, None, :]
        context = jnp.concatenate([context, proprio_token], axis=1)
        action = _dense(cfg, cfg.width, name="action_in")(noisy_actions)

        # Keys: [context tokens; proprio; actions]. Only context tokens can be padding.
        key_mask = jnp.concatenate(
            [context_mask.astype(bool), jnp.ones((batch, 1 + chunk_len), dtype=bool)], axis=1)
        prefix_tokens = (flow_time >= 1.0 if flow_time.ndim == 2
                         else jnp.zeros((batch, chunk_len), bool))
        if cfg.action_attention != "full":
            key_mask = attention_mask(cfg.action_attention, cfg.lambda_window,
                                      key_mask[:, :-chunk_len], prefix_tokens)
        context_rope = None
        if cfg.rope_3d:
            if action_positions is None:
                action_positions = rope_positions(prefix_tokens, cfg.rope_noisy_offset)
            _check_action_positions(action_positions, batch, chunk_len)
            if proprio_position is None:
                proprio_position = jnp.zeros((batch, 3), jnp.float32)
            # The proprio token follows the context tokens in the stream.
            stream_positions = jnp.concatenate(
                [context_positions.astype(jnp.float32),
                 proprio_position.astype(jnp.float32)[:, None]], axis=1)
            (rope_cos, rope_sin), context_rope = rope_3d_tables(
                cfg, action_positions, stream_positions, hand_positions)
        elif action_positions is None and cfg.rope_noisy_offset == 0:
            rope_cos, rope_sin = rope_tables(cfg.max_action_len, cfg.width // cfg.num_heads,
                                             cfg.rope_theta)
            rope_cos = jnp.asarray(rope_cos[:chunk_len])
            rope_sin = jnp.asarray(rope_sin[:chunk_len])
        else:
            if action_positions is None:
                action_positions = rope_positions(prefix_tokens, cfg.rope_noisy_offset)
            _check_action_positions(action_positions, batch, chunk_len)
            rope_cos, rope_sin = rope_at(action_positions, cfg.width // cfg.num_heads,
                                         cfg.rope_theta)

        # Remat saves memory in the backward pass; inference (given modulations) needs none.
        remat = cfg.remat and modulations is None
        block_cls = nn.remat(JointBlock) if remat else JointBlock
        first_unrolled = 0
        if cfg.scan_layers:
            stacked = None if modulations is None else modulations[SCANNED_BLOCKS]
            (context, action), _ = _scanned_blocks(cfg, remat=remat)(
                (context, action), key_mask, cond, rope_cos, rope_sin, stacked, context_rope)
            first_unrolled = last
        # Only a rope_3d model passes the context's rotation: the call is otherwise as it was.
        context_kwargs = {} if context_rope is None else {"context_rope": context_rope}
        for index in range(first_unrolled, cfg.depth):
            block = full_block(index, block_cls)
            if modulations is None:
                context, action = block(context, action, key_mask, cond, rope_cos, rope_sin,
                                        **context_kwargs)
            else:
                context, action = block(context, action, key_mask, cond, rope_cos, rope_sin,
                                        modulation=modulations[f"block_{index}"],
                                        **context_kwargs)

        final_modulation = None if modulations is None else modulations["final"]
        velocity = FinalLayer(cfg, name="final_layer")(action, cond, final_modulation)
        return velocity.astype(jnp.float32)


def _check_input_shapes(config: MMDiTConfig, context_tokens: Array, context_mask: Array,
                        proprio: Array, noisy_actions: Array, flow_time: Array) -> None:
    def fail(name: str, expected: str, got: Any) -> None:
        raise ValueError(f"MMDiT input {name!r}: expected shape {expected}, got {tuple(got)}")

    if noisy_actions.ndim != 3 or noisy_actions.shape[-1] != config.action_dim:
        fail("noisy_actions", f"[batch, chunk_len, action_dim={config.action_dim}]",
             noisy_actions.shape)
    batch, chunk_len = noisy_actions.shape[:2]
    if chunk_len > config.max_action_len:
        raise ValueError(
            f"MMDiT input 'noisy_actions': chunk of {chunk_len} actions exceeds "
            f"model.max_action_len={config.max_action_len} (the longest chunk RoPE covers); "
            "raise max_action_len in the model config or use a shorter chunk")
    if context_tokens.ndim != 3 or context_tokens.shape[0] != batch or (
            context_tokens.shape[-1] != config.context_dim):
        fail("context_tokens", f"[batch={batch}, num_tokens, context_dim={config.context_dim}]",
             context_tokens.shape)
    if tuple(context_mask.shape) != tuple(context_tokens.shape[:2]):
        fail("context_mask", f"{tuple(context_tokens.shape[:2])} (one flag per context token)",
             context_mask.shape)
    if tuple(proprio.shape) != (batch, config.proprio_dim):
        fail("proprio", f"[batch={batch}, proprio_dim={config.proprio_dim}]", proprio.shape)
    if tuple(flow_time.shape) not in ((batch,), (batch, chunk_len)):
        fail("flow_time", f"[batch={batch}] or, per action token, [batch={batch}, "
             f"chunk_len={chunk_len}]", flow_time.shape)


def _check_action_positions(action_positions: Array, batch: int, chunk_len: int) -> None:
    if tuple(action_positions.shape) != (batch, chunk_len):
        raise ValueError(f"MMDiT input 'action_positions': expected shape "
                         f"[batch={batch}, chunk_len={chunk_len}], got "
                         f"{tuple(action_positions.shape)}")


def _check_position_inputs(config: MMDiTConfig, context_shape: tuple[int, ...],
                           context_positions: Array | None, hand_positions: Array | None,
                           proprio_position: Array | None) -> None:
    """The 3D inputs are all required (shape-checked) with `rope_3d` and refused without."""
    batch, num_context = context_shape[:2]
    expected = {"context_positions": (batch, num_context, 3), "hand_positions": (batch, 2, 3),
                "proprio_position": (batch, 3)}
    given = {"context_positions": context_positions, "hand_positions": hand_positions,
             "proprio_position": proprio_position}
    for name, value in given.items():
        if not config.rope_3d:
            if value is not None:
                raise ValueError(f"MMDiT input {name!r}: given, but model.rope_3d is off, so "
                                 "nothing would read it; leave it out or train with "
                                 "model.rope_3d=True")
            continue
        if value is None:
            if name == "proprio_position":
                continue  # default: the frame's origin
            raise ValueError(f"MMDiT input {name!r}: required with model.rope_3d, expected "
                             f"shape {list(expected[name])}")
        if tuple(value.shape) != expected[name]:
            raise ValueError(f"MMDiT input {name!r}: expected shape {list(expected[name])} "
                             f"with model.rope_3d, got {list(value.shape)}")


def token_modulations(free: dict[str, Any], clean: dict[str, Any],
                      clean_tokens: Bool[Array, "b h"]) -> dict[str, Any]:
    """Per-token `modulations` for `MMDiT` from the table rows of two flow times (as
    `modulations_only` makes them): action token j of example e is modulated with `clean`'s
    vectors where `clean_tokens[e, j]` and with `free`'s elsewhere; the context keeps `free`'s,
    the time of the last action token, which a prefix never reaches.

    `free` has the batch axis b first, `clean` b or 1. Training-time real-time chunking needs
    only these two times per chunk (its prefix at tau = 1, the rest at the step's tau), so a
    sampler that hoisted both rows pays an elementwise select per step for its prefix instead
    of a per-token pass through the modulation weights.
    """
    mask = jnp.asarray(clean_tokens, bool)

    def per_token(free_rows: Array, clean_rows: Array, layer_axes: int) -> Array:
        # [b, (layer,) m] -> [b, (layer,) h, m]: the token axis goes in front of the vector.
        token_axis = 1 + layer_axes
        shape = (mask.shape[0],) + (1,) * layer_axes + (mask.shape[1], 1)
        return jnp.where(mask.reshape(shape), jnp.expand_dims(clean_rows, token_axis),
                         jnp.expand_dims(free_rows, token_axis))

    out: dict[str, Any] = {}
    for name, entry in free.items():
        if name == "final":
            out[name] = per_token(entry, clean[name], 0)
        else:
            context, action = entry
            layer_axes = 1 if name == SCANNED_BLOCKS else 0
            out[name] = (context, per_token(action, clean[name][1], layer_axes))
    return out


# ----------------------------------------------------------------------------------------------
# Parameters, presets, FLOPs


def init_params(config: MMDiTConfig, key: jax.Array, chunk_len: int,
                num_context_tokens: int) -> dict[str, Any]:
    """Fresh parameters (the "params" collection). Works under `jax.eval_shape`.

    Parameters do not depend on `chunk_len` or `num_context_tokens` (any chunk up to
    max_action_len and any number of context tokens run with them); those only shape the
    example inputs.
    """
    config.validate()
    model = MMDiT(config)

    # The 3D positions (rope_3d) shape no parameter; the example inputs only need them.
    positions = {} if not config.rope_3d else {
        "context_positions": jnp.zeros((1, num_context_tokens, 3), jnp.float32),
        "hand_positions": jnp.zeros((1, 2, 3), jnp.float32)}

    def init(init_key: jax.Array) -> dict[str, Any]:
        variables = model.init(
            init_key,
            context_tokens=jnp.zeros((1, num_context_tokens, config.context_dim), jnp.float32),
            context_mask=jnp.ones((1, num_context_tokens), bool),
            proprio=jnp.zeros((1, config.proprio_dim), jnp.float32),
            noisy_actions=jnp.zeros((1, chunk_len, config.action_dim), jnp.float32),
            flow_time=jnp.zeros((1,), jnp.float32),
            **positions,
        )
        return variables["params"]

    return jax.jit(init)(key)


def count_params(params: Any) -> int:
    """Number of scalars in a params pytree (arrays or `jax.ShapeDtypeStruct`s)."""
    return sum(math.prod(leaf.shape) for leaf in jax.tree_util.tree_leaves(params))


def stack_block_params(params: dict[str, Any], depth: int) -> dict[str, Any]:
    """Unrolled params (`scan_layers=False`: block_0 .. block_{depth-1}) -> the scanned layout
    (`scan_layers=True`): block_0 .. block_{depth-2} stacked on a new leading axis under
    params["blocks"]["block"]; the last block and every other entry are kept as they are.

    With `unstack_block_params`, its inverse, a checkpoint of one layout can be converted to
    the other; the two models compute the same function from converted params.
    """
    check(depth >= 2, "model.scan_layers", f"needs depth >= 2, got depth {depth}")
    scanned = [f"block_{index}" for index in range(depth - 1)]
    expected = {*scanned, f"block_{depth - 1}"}
    # A depth that disagrees with the checkpoint must fail, not drop or keep stray blocks.
    blocks = {name for name in params if name.startswith("block_") or name == SCANNED_BLOCKS}
    if blocks != expected:
        raise KeyError(f"stack_block_params: expected unrolled params with block_0 .. "
                       f"block_{depth - 1} for depth {depth}, got block entries {sorted(blocks)}")
    stacked = jax.tree.map(lambda *layers: jnp.stack(layers), *[params[n] for n in scanned])
    # Keep the entries' order, with the stack where block_0 was.
    out: dict[str, Any] = {}
    for name, value in params.items():
        if name == scanned[0]:
            out[SCANNED_BLOCKS] = {SCANNED_BLOCK: stacked}
        elif name not in scanned:
            out[name] = value
    return out


def unstack_block_params(params: dict[str, Any], depth: int) -> dict[str, Any]:
    """The scanned layout (`scan_layers=True`) -> unrolled params (`scan_layers=False`); the
    inverse of `stack_block_params`, for converting a checkpoint between the two layouts."""
    check(depth >= 2, "model.scan_layers", f"needs depth >= 2, got depth {depth}")
    blocks = {name for name in params if name.startswith("block_") or name == SCANNED_BLOCKS}
    if blocks != {SCANNED_BLOCKS, f"block_{depth - 1}"}:
        raise KeyError(f"unstack_block_params: expected scanned params with "
                       f"{SCANNED_BLOCKS!r} and block_{depth - 1} for depth {depth}, got block "
                       f"entries {sorted(blocks)}")
    stacked = params[SCANNED_BLOCKS][SCANNED_BLOCK]
    lengths = {leaf.shape[0] for leaf in jax.tree_util.tree_leaves(stacked)}
    if lengths != {depth - 1}:
        raise ValueError(f"unstack_block_params: stacked blocks have leading axes {lengths}, "
                         f"expected depth - 1 = {depth - 1}")
    out: dict[str, Any] = {}
    for name, value in params.items():
        if name == SCANNED_BLOCKS:
            for index in range(depth - 1):
                out[f"block_{index}"] = jax.tree.map(lambda leaf, i=index: leaf[i], stacked)
        else:
            out[name] = value
    return out


def pair_stream_params(params: dict[str, Any], depth: int) -> dict[str, Any]:
    """Unrolled params -> the paired-streams layout (`MMDiT(..., paired_streams=True)`): in
    each full block, {"context": C, "action": A} becomes {"streams": C and A stacked}; the last
    (context pre-only) block and everything else are kept. `unpair_stream_params` inverts it."""
    blocks = {name for name in params if name.startswith("block_") or name == SCANNED_BLOCKS}
    if blocks != {f"block_{index}" for index in range(depth)}:
        raise KeyError(f"pair_stream_params: expected unrolled params with block_0 .. "
                       f"block_{depth - 1} for depth {depth}, got block entries {sorted(blocks)}")
    out = dict(params)
    for index in range(depth - 1):
        block = params[f"block_{index}"]
        shared = {name: value for name, value in block.items()
                  if name not in ("context", "action")}  # the attention sink, if any
        out[f"block_{index}"] = {**shared, PAIRED_STREAMS: jax.tree.map(
            lambda c, a: jnp.stack([c, a]), block["context"], block["action"])}
    return out


def unpair_stream_params(params: dict[str, Any], depth: int) -> dict[str, Any]:
    """The paired-streams layout -> unrolled params; the inverse of `pair_stream_params`."""
    out = dict(params)
    for index in range(depth - 1):
        block = params[f"block_{index}"]
        streams = block[PAIRED_STREAMS]
        shared = {name: value for name, value in block.items() if name != PAIRED_STREAMS}
        out[f"block_{index}"] = {"context": jax.tree.map(lambda x: x[0], streams),
                                 "action": jax.tree.map(lambda x: x[1], streams), **shared}
    return out


MODEL_PRESETS: dict[str, MMDiTConfig] = {
    # CPU tests and debugging.
    "tiny": MMDiTConfig(width=64, depth=2, num_heads=4, context_dim=64),
    # The size of Psi-0's action expert (~500M parameters). context_dim 2048 is the hidden size
    # of Qwen3-VL-2B, Psi-0's System-2. Head dim 64 suits cuDNN flash attention.
    "psi0": MMDiTConfig(
        width=1024,
        depth=14,
        num_heads=16,
        context_dim=2048,
        dtype="bfloat16",
        param_dtype="float32",
    ),
}


def get_model_preset(name: str) -> MMDiTConfig:
    if name not in MODEL_PRESETS:
        hints = difflib.get_close_matches(name, MODEL_PRESETS, n=3, cutoff=0.5)
        hint = f" Did you mean {' or '.join(repr(h) for h in hints)}?" if hints else ""
        raise KeyError(f"unknown MM-DiT preset {name!r}.{hint} Known: {', '.join(MODEL_PRESETS)}")
    return MODEL_PRESETS[name]


def forward_flops_per_sample(config: MMDiTConfig, chunk_len: int, num_context_tokens: int,
                             per_token_time: bool = False) -> float:
    """Matmul FLOPs (2*m*k*n per [m,k]@[k,n]) of one forward pass for one sample.

    Counts every projection, the per-sample modulation and time MLP, and both attention matmuls
    over all tokens (padding included: it is computed). Elementwise work is left out. A training
    step costs about 3x this (forward plus a backward of twice the forward). With
    `per_token_time` (training-time real-time chunking) the time MLP, the action stream's
    modulation and the final layer's run once per action token instead of once per sample.
    """
    width = config.width
    mlp_width = int(width * config.mlp_ratio)
    num_context = num_context_tokens + 1  # + the proprio token
    num_keys = num_context + chunk_len + int(config.attention_sink)

    def matmul(m: int, k: int, n: int) -> float:
        return 2.0 * m * k * n

    # Per-sample time conditions once; per-token time once per action token.
    action_conditions = chunk_len if per_token_time else 1

    def full_stream(num_tokens: int, num_conditions: int = 1) -> float:
        return (matmul(num_conditions, width, 6 * width)  # adaLN modulation
                + matmul(num_tokens, width, 3 * width)  # q, k, v
                + matmul(num_tokens, width, width)  # attention output
                + 2 * matmul(num_tokens, width, mlp_width))  # MLP in and out

    flops = (matmul(action_conditions, config.time_embed_dim, width)
             + matmul(action_conditions, width, width))
    flops += (matmul(num_context_tokens, config.context_dim, width)
              + matmul(1, config.proprio_dim, width)
              + matmul(chunk_len, config.action_dim, width))
    for index in range(config.depth):
        flops += full_stream(chunk_len, action_conditions)
        if index == config.depth - 1:  # pre-only context: modulation and k, v
            flops += matmul(1, width, 2 * width) + matmul(num_context, width, 2 * width)
            num_queries = chunk_len
        else:
            flops += full_stream(num_context)
            num_queries = num_keys
        # scores q @ k^T and weighted sum p @ v, summed over heads (heads * head_dim = width)
        flops += 2 * matmul(num_queries, width, num_keys)
    flops += (matmul(action_conditions, width, 2 * width)
              + matmul(chunk_len, width, config.action_dim))
    return flops
