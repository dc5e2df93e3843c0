"""Qwen3-VL forward pass as pure functions over a parameter tree.

The tree mirrors the Hugging Face module names (`visual.blocks[i].attn.qkv`,
`language_model.layers[i].self_attn.q_proj`, ...) so that `weights.py` maps tensors one to one;
linear weights are stored as `kernel [in, out]` (transposed from torch's `[out, in]`) and the
3-D patch convolution, whose stride equals its kernel, as the matmul it is: `kernel
[C*T*p*p, D]` over flattened patches.

One image per sequence: row b of `input_ids` holds the merged tokens of image b in its run of
`image_token_id`s. The patch grid is static (it sets every shape), so a fixed camera size
compiles once. Numerics follow the reference where it matters for parity: norms, softmax and
the vision rotary run in float32 whatever the weight dtype.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from psi0_jax.system2.qwen3_vl import positions
from psi0_jax.system2.qwen3_vl.config import Qwen3VLConfig, TextConfig, VisionConfig

Params = dict[str, Any]


class Qwen3VLOutput(NamedTuple):
    hidden_states: Float[Array, "b l h"]  # after the final RMSNorm (what the LM head reads)
    logits: Float[Array, "b l v"] | None  # None when the caller asked for hidden states only
    # Residual stream after each decoder layer (DeepStack added, before the final norm), stacked
    # on a leading axis; None unless requested. Layer k's is what a feature source taps.
    layer_hidden_states: Float[Array, "n b l h"] | None
    image_embeds: Float[Array, "b t h"] | None  # merger output per image (the visual tokens)
    deepstack_embeds: Float[Array, "k b t h"] | None  # DeepStack merger outputs per image


def activation(name: str):
    return {
        "gelu_pytorch_tanh": functools.partial(jax.nn.gelu, approximate=True),
        "gelu": functools.partial(jax.nn.gelu, approximate=False),
        "silu": jax.nn.silu,
    }[name]


def dense(p: Params, x: Array) -> Array:
    y = x @ p["kernel"].astype(x.dtype)
    return y + p["bias"].astype(x.dtype) if "bias" in p else y


def layer_norm(p: Params, x: Array, eps: float) -> Array:
    x32 = x.astype(jnp.float32)
    mean = x32.mean(-1, keepdims=True)
    var = jnp.square(x32 - mean).mean(-1, keepdims=True)
    y = (x32 - mean) * jax.lax.rsqrt(var + eps)
    return (y * p["scale"].astype(jnp.float32) + p["bias"].astype(jnp.float32)).astype(x.dtype)


def rms_norm(p: Params, x: Array, eps: float) -> Array:
    # As the reference: normalise in float32, cast back, then scale in the input dtype.
    x32 = x.astype(jnp.float32)
    y = (x32 * jax.lax.rsqrt(jnp.square(x32).mean(-1, keepdims=True) + eps)).astype(x.dtype)
    return p["scale"].astype(x.dtype) * y


def rotate_half(x: Array) -> Array:
    first, second = jnp.split(x, 2, axis=-1)
    return jnp.concatenate([-second, first], axis=-1)


def attention(
    q: Float[Array, "b hq lq d"], k: Float[Array, "b hk lk d"], v: Float[Array, "b hk lk d"],
    mask: Bool[Array, "b lq lk"] | None,
) -> Float[Array, "b lq hq d"]:
    """Scaled dot-product attention with grouped key/value heads and a float32 softmax."""
    groups = q.shape[1] // k.shape[1]
    k, v = jnp.repeat(k, groups, axis=1), jnp.repeat(v, groups, axis=1)
    scores = jnp.einsum("bhqd,bhkd->bhqk", q, k) * (q.shape[-1] ** -0.5)
    scores = scores.astype(jnp.float32)
    if mask is not None:
        # A finite floor, not -inf: a fully masked row (left padding) stays finite.
        scores = jnp.where(mask[:, None], scores, jnp.finfo(jnp.float32).min)
    weights = jax.nn.softmax(scores, axis=-1).astype(v.dtype)
    return jnp.einsum("bhqk,bhkd->bqhd", weights, v)


# ---------------------------------------------------------------------------------- vision


def vision_rotary(config: VisionConfig, coords: Int[np.ndarray, "n 2"]) -> tuple[np.ndarray, np.ndarray]:
    """cos, sin [n, head_dim]: half the frequencies rotate with the row, half with the column."""
    quarter = config.head_dim // 2
    inv_freq = 1.0 / (np.float32(config.rope_theta) ** (np.arange(0, quarter, 2, dtype=np.float32) / quarter))
    freqs = coords[:, :, None].astype(np.float32) * inv_freq  # [n, 2, head_dim / 4]
    freqs = freqs.reshape(coords.shape[0], -1)  # row frequencies, then column frequencies
    angles = np.concatenate([freqs, freqs], axis=-1)
    return np.cos(angles), np.sin(angles)


def patch_merger(p: Params, x: Float[Array, "n d"], merge_unit: int, postshuffle_norm: bool, eps: float):
    """m*m consecutive patches (one merge block) -> one token of the text width. The final merger
    normalises each patch before concatenating; DeepStack mergers normalise the concatenation."""
    if postshuffle_norm:
        x = layer_norm(p["norm"], x.reshape(-1, x.shape[-1] * merge_unit), eps)
    else:
        x = layer_norm(p["norm"], x, eps).reshape(-1, x.shape[-1] * merge_unit)
    x = jax.nn.gelu(dense(p["linear_fc1"], x), approximate=False)
    return dense(p["linear_fc2"], x)


def vision_block(p: Params, config: VisionConfig, x: Float[Array, "n d"], cos: Array, sin: Array):
    n, heads = x.shape[0], config.num_heads
    h = layer_norm(p["norm1"], x, config.layer_norm_eps)
    qkv = dense(p["attn"]["qkv"], h).reshape(n, 3, heads, config.head_dim)
    q, k, v = qkv[:, 0], qkv[:, 1], qkv[:, 2]  # [n, heads, head_dim]
    cos32, sin32 = jnp.asarray(cos)[:, None], jnp.asarray(sin)[:, None]

    def rope(t):
        t32 = t.astype(jnp.float32)
        return (t32 * cos32 + rotate_half(t32) * sin32).astype(t.dtype)

    q, k = rope(q), rope(k)
    to_heads = lambda t: t.transpose(1, 0, 2)[None]  # [1, heads, n, head_dim]
    out = attention(to_heads(q), to_heads(k), to_heads(v), None)[0].reshape(n, -1)
    x = x + dense(p["attn"]["proj"], out)
    h = layer_norm(p["norm2"], x, config.layer_norm_eps)
    act = activation(config.hidden_act)
    return x + dense(p["mlp"]["linear_fc2"], act(dense(p["mlp"]["linear_fc1"], h)))


def vision_tower(
    params: Params, config: VisionConfig, pixel_patches: Float[Array, "n c"], grid_thw: tuple[int, int, int]
) -> tuple[Float[Array, "t h"], Float[Array, "k t h"]]:
    """One image's flattened patches (processor order) -> merged visual tokens and the DeepStack
    features, each [n / m^2, text width]."""
    merge = config.spatial_merge_size
    tap_index, tap_weight = positions.bilinear_taps(grid_thw, config.num_grid_per_side, merge)
    cos, sin = vision_rotary(config, positions.vision_rotary_coords(grid_thw, merge))
    dtype = params["patch_embed"]["kernel"].dtype
    x = dense(params["patch_embed"], pixel_patches.astype(dtype))
    table = params["pos_embed"]["embedding"]
    pos = (table[tap_index] * jnp.asarray(tap_weight, table.dtype)[:, :, None]).sum(1)
    x = x + pos.astype(x.dtype)
    deepstack = []
    for index, block in enumerate(params["blocks"]):
        x = vision_block(block, config, x, cos, sin)
        if index in config.deepstack_visual_indexes:
            which = config.deepstack_visual_indexes.index(index)
            deepstack.append(patch_merger(params["deepstack_merger_list"][which], x, merge**2, True,
                                          config.layer_norm_eps))
    merged = patch_merger(params["merger"], x, merge**2, False, config.layer_norm_eps)
    stacked = jnp.stack(deepstack) if deepstack else jnp.zeros((0, *merged.shape), merged.dtype)
    return merged, stacked


# ------------------------------------------------------------------------------------ text


def text_rotary(config: TextConfig, position_ids: Int[Array, "3 b l"]) -> tuple[Array, Array]:
    """Interleaved multimodal rotary: frequency j follows time, height or width by j mod 3 (for
    the first 3 * section entries of height and width; the rest follow time)."""
    half = config.head_dim // 2
    inv_freq = 1.0 / (np.float32(config.rope_theta) ** (np.arange(0, config.head_dim, 2, dtype=np.float32)
                                                          / np.float32(config.head_dim)))
    axis_of = np.zeros(half, np.int32)
    for axis in (1, 2):
        axis_of[axis : config.mrope_section[axis] * 3 : 3] = axis
    chosen = jnp.asarray(position_ids)[axis_of]  # [half, b, l]: each frequency's own axis
    freqs = jnp.moveaxis(chosen, 0, -1).astype(jnp.float32) * jnp.asarray(inv_freq)
    angles = jnp.concatenate([freqs, freqs], axis=-1)  # [b, l, head_dim]
    return jnp.cos(angles), jnp.sin(angles)


def decoder_layer(p: Params, config: TextConfig, x: Float[Array, "b l h"], cos, sin, mask):
    b, length, _ = x.shape
    eps = config.rms_norm_eps
    attn = p["self_attn"]
    h = rms_norm(p["input_layernorm"], x, eps)
    q = rms_norm(attn["q_norm"], dense(attn["q_proj"], h).reshape(b, length, -1, config.head_dim), eps)
    k = rms_norm(attn["k_norm"], dense(attn["k_proj"], h).reshape(b, length, -1, config.head_dim), eps)
    v = dense(attn["v_proj"], h).reshape(b, length, -1, config.head_dim)
    c, s = cos.astype(x.dtype)[:, :, None], sin.astype(x.dtype)[:, :, None]
    q, k = q * c + rotate_half(q) * s, k * c + rotate_half(k) * s
    heads = lambda t: t.transpose(0, 2, 1, 3)
    out = attention(heads(q), heads(k), heads(v), mask).reshape(b, length, -1)
    x = x + dense(attn["o_proj"], out)
    h = rms_norm(p["post_attention_layernorm"], x, eps)
    mlp = p["mlp"]
    act = activation(config.hidden_act)
    return x + dense(mlp["down_proj"], act(dense(mlp["gate_proj"], h)) * dense(mlp["up_proj"], h))


def language_model(
    params: Params, config: TextConfig, inputs_embeds: Float[Array, "b l h"],
    position_ids: Int[Array, "3 b l"], attention_mask: Bool[Array, "b l"],
    deepstack_residuals: Float[Array, "k b l h"] | None = None, keep_layers: bool = False,
) -> tuple[Float[Array, "b l h"], Float[Array, "n b l h"] | None]:
    """Causal Qwen3 decoder; `deepstack_residuals[i]` (zero off the visual positions) is added
    after decoder layer i."""
    length = inputs_embeds.shape[1]
    causal = jnp.tril(jnp.ones((length, length), bool))
    mask = causal[None] & attention_mask[:, None, :]
    cos, sin = text_rotary(config, position_ids)
    x = inputs_embeds
    kept = []
    for index, layer in enumerate(params["layers"]):
        x = decoder_layer(layer, config, x, cos, sin, mask)
        if deepstack_residuals is not None and index < deepstack_residuals.shape[0]:
            x = x + deepstack_residuals[index].astype(x.dtype)
        if keep_layers:
            kept.append(x)
    hidden = rms_norm(params["norm"], x, config.rms_norm_eps)
    return hidden, (jnp.stack(kept) if keep_layers else None)


def lm_head_kernel(params: Params, config: Qwen3VLConfig) -> Float[Array, "h v"]:
    if config.tie_word_embeddings:
        return params["language_model"]["embed_tokens"]["embedding"].T
    return params["lm_head"]["kernel"]


def forward(
    params: Params,
    config: Qwen3VLConfig,
    input_ids: Int[Array, "b l"],
    position_ids: Int[Array, "3 b l"],
    attention_mask: Bool[Array, "b l"] | None = None,
    pixel_values: Float[Array, "b n c"] | None = None,
    grid_thw: tuple[int, int, int] | None = None,
    return_logits: bool = True,
    keep_layers: bool = False,
) -> Qwen3VLOutput:
    """Image + text -> hidden states (and logits). `pixel_values[b]` are image b's patches as the
    processor orders them; `grid_thw` is their (static) patch grid; `position_ids` come from
    `positions.mrope_position_ids`. Jit with `config`, `grid_thw`, `return_logits` and
    `keep_layers` static (see `jit_forward`)."""
    text_params = params["language_model"]
    batch, length = input_ids.shape
    if attention_mask is None:
        attention_mask = jnp.ones((batch, length), bool)
    embeds = text_params["embed_tokens"]["embedding"][input_ids]
    image_embeds = deepstack = residuals = None
    if pixel_values is not None:
        if grid_thw is None:
            raise ValueError("pixel_values need their grid_thw")
        tower = functools.partial(vision_tower, params["visual"], config.vision, grid_thw=grid_thw)
        image_embeds, deepstack = jax.vmap(tower, out_axes=(0, 1))(pixel_values)
        num_visual = image_embeds.shape[1]
        is_image = input_ids == config.image_token_id
        # Visual token j of row b goes to the j-th image-token position of that row.
        slot = jnp.clip(jnp.cumsum(is_image, axis=1) - 1, 0, num_visual - 1)
        gather = lambda table: jnp.take_along_axis(table, slot[..., None], axis=1)
        embeds = jnp.where(is_image[..., None], gather(image_embeds).astype(embeds.dtype), embeds)
        residuals = jnp.where(is_image[None, ..., None], jax.vmap(gather)(deepstack), 0)
    hidden, layers = language_model(
        text_params, config.text, embeds, position_ids, attention_mask.astype(bool), residuals, keep_layers
    )
    logits = hidden @ lm_head_kernel(params, config).astype(hidden.dtype) if return_logits else None
    return Qwen3VLOutput(hidden, logits, layers, image_embeds, deepstack)


@functools.partial(jax.jit, static_argnames=("config", "grid_thw", "return_logits", "keep_layers"))
def jit_forward(params, config, input_ids, position_ids, attention_mask=None, pixel_values=None,
                grid_thw=None, return_logits=True, keep_layers=False) -> Qwen3VLOutput:
    """`forward` under one jit: a new image size or text length compiles anew, nothing else."""
    return forward(params, config, input_ids, position_ids, attention_mask, pixel_values, grid_thw,
                   return_logits, keep_layers)


def apply_processed(
    params: Params, config: Qwen3VLConfig, inputs: dict[str, Any], **options
) -> Qwen3VLOutput:
    """`jit_forward` on what `processing.Qwen3VLProcessor` returns."""
    pixels = inputs.get("pixel_values")
    return jit_forward(
        params, config, jnp.asarray(inputs["input_ids"]), jnp.asarray(inputs["position_ids"]),
        jnp.asarray(inputs["attention_mask"]), None if pixels is None else jnp.asarray(pixels),
        inputs.get("grid_thw"), **options,
    )
