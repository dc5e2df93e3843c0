"""Qwen3-VL parameters: random init, and a loader from a Hugging Face model directory.

The loader reads `config.json` and the safetensors file(s) (a single `model.safetensors` or the
shards listed in `model.safetensors.index.json`) with the `safetensors` numpy API; no torch. One
table, `tensor_specs`, names every tensor the forward pass needs, where it goes in the tree, its
shape in the checkpoint and how it is laid out, so that a missing or mis-shaped tensor is an
error naming it, raised before anything large is read.

numpy has no bfloat16, so safetensors' numpy API cannot return BF16 tensors; those are read from
the file's byte range (offsets from its JSON header) as `ml_dtypes.bfloat16`, which JAX accepts.
"""

from __future__ import annotations

import dataclasses
import json
import struct
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
from safetensors import safe_open
from safetensors.numpy import save_file

from psi0_jax.system2.qwen3_vl.config import Qwen3VLConfig, load_hf_config, to_hf_dict

Params = dict[str, Any]
SINGLE_FILE = "model.safetensors"
INDEX_FILE = "model.safetensors.index.json"
# Where the two towers live in a checkpoint: transformers >= 4.57 (and the published Qwen3-VL
# files) nest both under `model.`; earlier Qwen-VL exports put `visual.` at the top.
VISION_PREFIXES = ("model.visual.", "visual.")
TEXT_PREFIXES = ("model.language_model.", "language_model.", "model.")


class WeightsError(ValueError):
    """A checkpoint that does not fit the config; the message names the file and tensor."""


@dataclasses.dataclass(frozen=True)
class TensorSpec:
    name: str  # name in the checkpoint without the tower prefix, e.g. "blocks.0.attn.qkv.weight"
    tower: str  # "visual", "text" or "head" (lm_head sits outside both towers)
    path: tuple[str | int, ...]  # where it goes in our tree
    shape: tuple[int, ...]  # its shape in the checkpoint (torch layout)
    layout: str  # "linear": transpose [out, in] -> [in, out]; "conv": flatten to [C*T*p*p, out]; "copy"


def tensor_specs(config: Qwen3VLConfig) -> list[TensorSpec]:
    v, t = config.vision, config.text
    specs: list[TensorSpec] = []

    def add(tower, name, path, shape, layout="copy"):
        specs.append(TensorSpec(name, tower, tuple(path), tuple(shape), layout))

    def linear(tower, name, path, d_in, d_out, bias=True):
        add(tower, f"{name}.weight", [*path, "kernel"], (d_out, d_in), "linear")
        if bias:
            add(tower, f"{name}.bias", [*path, "bias"], (d_out,))

    def norm(tower, name, path, width, bias):
        add(tower, f"{name}.weight", [*path, "scale"], (width,))
        if bias:
            add(tower, f"{name}.bias", [*path, "bias"], (width,))

    d, p = v.hidden_size, v.patch_size
    add("visual", "patch_embed.proj.weight", ["visual", "patch_embed", "kernel"],
        (d, v.in_channels, v.temporal_patch_size, p, p), "conv")
    add("visual", "patch_embed.proj.bias", ["visual", "patch_embed", "bias"], (d,))
    add("visual", "pos_embed.weight", ["visual", "pos_embed", "embedding"], (v.num_position_embeddings, d))
    for i in range(v.depth):
        base = ["visual", "blocks", i]
        norm("visual", f"blocks.{i}.norm1", [*base, "norm1"], d, True)
        norm("visual", f"blocks.{i}.norm2", [*base, "norm2"], d, True)
        linear("visual", f"blocks.{i}.attn.qkv", [*base, "attn", "qkv"], d, 3 * d)
        linear("visual", f"blocks.{i}.attn.proj", [*base, "attn", "proj"], d, d)
        linear("visual", f"blocks.{i}.mlp.linear_fc1", [*base, "mlp", "linear_fc1"], d, v.intermediate_size)
        linear("visual", f"blocks.{i}.mlp.linear_fc2", [*base, "mlp", "linear_fc2"], v.intermediate_size, d)
    merged = d * v.spatial_merge_size**2
    mergers = [("merger", ["visual", "merger"], d)] + [
        (f"deepstack_merger_list.{j}", ["visual", "deepstack_merger_list", j], merged)
        for j in range(len(v.deepstack_visual_indexes))
    ]
    for name, path, norm_width in mergers:
        norm("visual", f"{name}.norm", [*path, "norm"], norm_width, True)
        linear("visual", f"{name}.linear_fc1", [*path, "linear_fc1"], merged, merged)
        linear("visual", f"{name}.linear_fc2", [*path, "linear_fc2"], merged, v.out_hidden_size)

    h, hd = t.hidden_size, t.head_dim
    add("text", "embed_tokens.weight", ["language_model", "embed_tokens", "embedding"], (t.vocab_size, h))
    for i in range(t.num_hidden_layers):
        base = ["language_model", "layers", i]
        norm("text", f"layers.{i}.input_layernorm", [*base, "input_layernorm"], h, False)
        norm("text", f"layers.{i}.post_attention_layernorm", [*base, "post_attention_layernorm"], h, False)
        attn = f"layers.{i}.self_attn"
        for proj, width in (("q_proj", t.num_attention_heads), ("k_proj", t.num_key_value_heads),
                            ("v_proj", t.num_key_value_heads)):
            linear("text", f"{attn}.{proj}", [*base, "self_attn", proj], h, width * hd, t.attention_bias)
        linear("text", f"{attn}.o_proj", [*base, "self_attn", "o_proj"], t.num_attention_heads * hd, h,
               t.attention_bias)
        norm("text", f"{attn}.q_norm", [*base, "self_attn", "q_norm"], hd, False)
        norm("text", f"{attn}.k_norm", [*base, "self_attn", "k_norm"], hd, False)
        for proj, d_in, d_out in (("gate_proj", h, t.intermediate_size), ("up_proj", h, t.intermediate_size),
                                  ("down_proj", t.intermediate_size, h)):
            linear("text", f"layers.{i}.mlp.{proj}", [*base, "mlp", proj], d_in, d_out, False)
    norm("text", "norm", ["language_model", "norm"], h, False)
    if not config.tie_word_embeddings:
        linear("head", "lm_head", ["lm_head"], h, t.vocab_size, False)
    return specs


def to_tree(array: np.ndarray, spec: TensorSpec) -> np.ndarray:
    if spec.layout == "linear":
        return array.T
    if spec.layout == "conv":
        # Conv3d with stride == kernel over patches flattened as (C, T, p, p): a plain matmul.
        return array.reshape(array.shape[0], -1).T
    return array


def from_tree(array: np.ndarray, spec: TensorSpec) -> np.ndarray:
    if spec.layout == "linear":
        return array.T
    if spec.layout == "conv":
        return array.T.reshape(spec.shape)
    return array


def _set(tree: Params, path: tuple, value: Any) -> None:
    node: Any = tree
    for key, following in zip(path[:-1], path[1:], strict=False):
        if isinstance(node, list):
            while len(node) <= key:
                node.append({} if not isinstance(following, int) else [])
            node = node[key]
        else:
            node = node.setdefault(key, [] if isinstance(following, int) else {})
    if isinstance(node, list):
        while len(node) <= path[-1]:
            node.append(None)
        node[path[-1]] = value
    else:
        node[path[-1]] = value


def _get(tree: Params, path: tuple) -> Any:
    node: Any = tree
    for key in path:
        node = node[key]
    return node


def init_params(config: Qwen3VLConfig, key: jax.Array, dtype=jnp.float32, scale: float = 0.02) -> Params:
    """Random parameters of the right shapes: norms at one, biases at zero, weights N(0, scale).
    Drawn with numpy from a seed taken from `key`: op-by-op JAX dispatch (or one jit) of a few
    hundred tensors costs tens of seconds on a busy CPU, numpy costs milliseconds."""
    seed = np.asarray(jax.random.key_data(key)).astype(np.uint32).tolist()
    rng = np.random.default_rng(seed)
    tree: Params = {}
    for spec in tensor_specs(config):
        if spec.name.endswith(".bias"):
            value = np.zeros(spec.shape, np.float32)
        elif spec.path[-1] == "scale":
            value = np.ones(spec.shape, np.float32)
        else:
            value = scale * rng.standard_normal(spec.shape, np.float32)
        _set(tree, spec.path, jnp.asarray(to_tree(value, spec), dtype))
    return tree


# ----------------------------------------------------------------------------- reading files


def _header(path: Path) -> tuple[int, dict[str, Any]]:
    with open(path, "rb") as f:
        (length,) = struct.unpack("<Q", f.read(8))
        return 8 + length, json.loads(f.read(length))


def _read_tensor(path: Path, handle, name: str) -> np.ndarray:
    sliced = handle.get_slice(name)
    if sliced.get_dtype() != "BF16":
        return handle.get_tensor(name)
    start, header = _header(path)
    begin, end = header[name]["data_offsets"]
    raw = np.memmap(path, dtype=np.uint8, mode="r", offset=start + begin, shape=(end - begin,))
    return np.asarray(raw).view(ml_dtypes.bfloat16).reshape(sliced.get_shape())


def _weight_map(model_dir: Path) -> dict[str, Path]:
    """Checkpoint tensor name -> the file holding it."""
    index = model_dir / INDEX_FILE
    if index.is_file():
        files = json.loads(index.read_text())["weight_map"]
        missing = sorted({f for f in files.values() if not (model_dir / f).is_file()})
        if missing:
            raise WeightsError(f"{index} lists shard(s) not in {model_dir}: {missing}")
        return {name: model_dir / f for name, f in files.items()}
    single = model_dir / SINGLE_FILE
    if not single.is_file():
        raise WeightsError(f"{model_dir} has neither {SINGLE_FILE} nor {INDEX_FILE}")
    with safe_open(single, framework="np") as handle:
        return {name: single for name in handle.keys()}


def _prefix(names: Iterable[str], candidates: tuple[str, ...], probe: str) -> str:
    names = set(names)
    for prefix in candidates:
        if prefix + probe in names:
            return prefix
    return candidates[0]  # the error for the missing tensor will then name the expected spelling


def load_params(
    model_dir: str | Path, config: Qwen3VLConfig | None = None, dtype=None
) -> tuple[Qwen3VLConfig, Params]:
    """(config, params) from a Hugging Face directory. `dtype` casts every tensor (e.g.
    jnp.float32 for parity); None keeps the checkpoint's. A tied checkpoint needs no lm_head; an
    untied one must have it."""
    model_dir = Path(model_dir)
    config = config or load_hf_config(model_dir)
    weight_map = _weight_map(model_dir)
    prefixes = {
        "visual": _prefix(weight_map, VISION_PREFIXES, "patch_embed.proj.weight"),
        "text": _prefix(weight_map, TEXT_PREFIXES, "embed_tokens.weight"),
        "head": "",
    }
    specs = tensor_specs(config)
    full_names = [prefixes[s.tower] + s.name for s in specs]
    missing = [n for n in full_names if n not in weight_map]
    if missing:
        shown = ", ".join(missing[:5]) + (f" (+{len(missing) - 5} more)" if len(missing) > 5 else "")
        raise WeightsError(f"{model_dir}: checkpoint is missing tensor(s) {shown}")
    by_file: dict[Path, list[tuple[str, TensorSpec]]] = {}
    for full, spec in zip(full_names, specs, strict=True):
        by_file.setdefault(weight_map[full], []).append((full, spec))
    tree: Params = {}
    for path, entries in by_file.items():
        with safe_open(path, framework="np") as handle:
            for full, spec in entries:  # shapes first: fail before reading anything large
                shape = tuple(handle.get_slice(full).get_shape())
                if shape != spec.shape:
                    raise WeightsError(f"{path.name}: tensor {full} has shape {shape}, expected {spec.shape}")
            for full, spec in entries:
                array = to_tree(_read_tensor(path, handle, full), spec)
                _set(tree, spec.path, jnp.asarray(array, dtype=dtype))
    return config, tree


def _export(params: Params, spec: TensorSpec, convert: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    return np.ascontiguousarray(convert(from_tree(np.asarray(_get(params, spec.path)), spec)))


def save_params(
    model_dir: str | Path, config: Qwen3VLConfig, params: Params, shard_count: int = 1,
    convert: Callable[[np.ndarray], np.ndarray] = lambda a: a,
) -> None:
    """Write config.json and the tensors in Hugging Face naming (`model.visual.*`,
    `model.language_model.*`, `lm_head.weight`), in one file or `shard_count` shards with an
    index. For tests, fixtures and exporting a trained `tiny`."""
    model_dir = Path(model_dir)
    model_dir.mkdir(parents=True, exist_ok=True)
    (model_dir / "config.json").write_text(json.dumps(to_hf_dict(config), indent=2))
    prefixes = {"visual": VISION_PREFIXES[0], "text": TEXT_PREFIXES[0], "head": ""}
    tensors = {
        prefixes[s.tower] + s.name: _export(params, s, convert)
        for s in tensor_specs(config)
    }
    if shard_count == 1:
        save_file(tensors, str(model_dir / SINGLE_FILE))
        return
    names = list(tensors)
    weight_map = {}
    for shard in range(shard_count):
        file = f"model-{shard + 1:05d}-of-{shard_count:05d}.safetensors"
        part = names[shard::shard_count]
        save_file({n: tensors[n] for n in part}, str(model_dir / file))
        weight_map.update(dict.fromkeys(part, file))
    (model_dir / INDEX_FILE).write_text(json.dumps({"metadata": {}, "weight_map": weight_map}, indent=2))
