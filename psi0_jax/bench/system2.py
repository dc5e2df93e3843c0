"""System-2 benchmark: Qwen3-VL image throughput, prefill latency, and System-2 + System-1 per
action chunk at batch 1.

    python -m psi0_jax.bench.system2                       # qwen3_vl_2b + psi0 on a GPU
    python -m psi0_jax.bench.system2 --preset tiny --system1-preset tiny --image-hw 64,64

The weights are random, of the preset's real shapes (bf16 on a GPU): latency depends on shapes
alone. One camera frame (`--image-hw`, H,W) goes through the reference processor's resize rules
to its patch grid; the prompt is that frame's image tokens plus `--text-tokens` tokens of chat
template and instruction. Rows:
- `encode_b{N}`: a batch of N frames with their prompts through the whole model (vision tower,
  DeepStack, the 28 decoder layers), as `make demos` and the feature cache run it: images/s;
- `prefill_b1`: the same for one frame, the latency a robot waits for System-2;
- `chunk_b1`: one frame through System-2 and then System-1's `--euler-steps`-step sampler, one
  jit, the latency of one action chunk from a camera frame.
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from psi0_jax.bench.common import device_name, print_table, time_calls, write_results
from psi0_jax.configs.system1 import FlowConfig
from psi0_jax.runs.cli import run_main
from psi0_jax.system1.action_expert import ActionExpert
from psi0_jax.system1.mmdit import count_params, get_model_preset
from psi0_jax.system2.qwen3_vl import config as qconfig
from psi0_jax.system2.qwen3_vl import processing, weights
from psi0_jax.system2.qwen3_vl.tokenizer import tiny_tokenizer
from psi0_jax.system2.qwen3_vl_features import Qwen3VLFeatures


def build_source(preset: str, image_hw: tuple[int, int], text_tokens: int, feature_dim: int,
                 dtype: str) -> tuple[Qwen3VLFeatures, np.ndarray]:
    """A Qwen3-VL source of `preset`'s shapes with the reference image rules, and one prompt of
    exactly `text_tokens` non-image tokens (its instruction padded with letters) in a bucket of
    its own length."""
    model_config = qconfig.get_preset(preset)
    tokenizer = tiny_tokenizer(model_config)
    image_config = processing.ImageProcessorConfig()
    grid = processing.smart_resize(*image_hw, image_config.factor, image_config.min_pixels,
                                   image_config.max_pixels)
    p, m = image_config.patch_size, image_config.merge_size
    image_tokens = processing.num_image_tokens((1, grid[0] // p, grid[1] // p), m)

    def load():
        params = weights.init_params(model_config, jax.random.key(0))
        return jax.tree.map(lambda x: jnp.asarray(x, jnp.dtype(dtype)), params)

    def make(bucket: int) -> Qwen3VLFeatures:
        return Qwen3VLFeatures(model_config, tokenizer, processing.DEFAULT_CHAT_TEMPLATE,
                               image_config, load, image_hw=image_hw, text_buckets=(bucket,),
                               feature_dim=feature_dim)

    probe = make(image_tokens + text_tokens + 256)
    template_only = len(probe.prompt_ids("")) - image_tokens
    if template_only > text_tokens:
        raise ValueError(f"--text-tokens {text_tokens}: the chat template alone takes "
                         f"{template_only} tokens")
    instruction = "a" * (text_tokens - template_only)
    ids = probe.prompt_ids(instruction)
    source = make(len(ids))
    return source, np.asarray([ids], np.int32)


def bench_encode(source: Qwen3VLFeatures, params, token_ids: np.ndarray, batch_size: int,
                 repeats: int, name: str) -> dict:
    images = jax.random.randint(jax.random.key(1), (batch_size, *source.image_hw, 3), 0, 256
                                ).astype(jnp.uint8)
    ids = jnp.asarray(np.repeat(token_ids, batch_size, axis=0))
    encode = jax.jit(lambda p, x, t: source.encode(p, x, t).tokens)
    timing = time_calls(lambda: encode(params, images, ids), warmup=3, repeats=repeats)
    return {"bench": name, "batch_size": batch_size, "tokens": int(ids.shape[1]),
            "image_tokens": source.num_image_tokens, "compile_s": timing["first_call_s"],
            "latency_s": timing["median_s"], "images_per_s": batch_size / timing["median_s"]}


def bench_chunk(source: Qwen3VLFeatures, params, token_ids: np.ndarray, system1_preset: str,
                chunk_len: int, euler_steps: int, repeats: int, dtype: str) -> dict:
    """Frame -> System-2 tokens -> System-1's sampled chunk, one program at batch 1."""
    model_config = dataclasses.replace(get_model_preset(system1_preset),
                                       context_dim=source.feature_dim, dtype=dtype)
    expert = ActionExpert(model_config, FlowConfig(num_sample_steps=euler_steps))
    num_tokens = source.num_tokens
    expert_params = jax.jit(lambda k: expert.init(k, chunk_len, num_tokens))(jax.random.key(2))
    expert_params = jax.tree.map(lambda x: x.astype(jnp.dtype(dtype)), expert_params)
    images = jax.random.randint(jax.random.key(3), (1, *source.image_hw, 3), 0, 256
                                ).astype(jnp.uint8)
    ids = jnp.asarray(token_ids)
    proprio = jnp.zeros((1, model_config.proprio_dim), jnp.float32)

    def chunk(p2, p1, x, t, key):
        context = source.encode(p2, x, t)
        observation = {"context_tokens": context.tokens, "context_mask": context.mask,
                       "proprio": proprio}
        return expert.sample(p1, observation, key, chunk_len, euler_steps)

    run = jax.jit(chunk)
    key = jax.random.key(4)
    timing = time_calls(lambda: run(params, expert_params, images, ids, key), warmup=3,
                        repeats=repeats)
    return {"bench": "chunk_b1", "batch_size": 1, "tokens": int(ids.shape[1]),
            "image_tokens": source.num_image_tokens, "system1_params": count_params(expert_params),
            "euler_steps": euler_steps, "chunk_len": chunk_len,
            "compile_s": timing["first_call_s"], "latency_s": timing["median_s"]}


def _hw(text: str) -> tuple[int, int]:
    height, width = (int(v) for v in text.split(","))
    return height, width


def main(argv: list[str] | None = None) -> list[dict]:
    on_gpu = jax.default_backend() == "gpu"
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="qwen3_vl_2b" if on_gpu else "tiny",
                        help="Qwen3-VL preset (random weights of its shapes)")
    parser.add_argument("--system1-preset", default="psi0" if on_gpu else "tiny")
    parser.add_argument("--image-hw", type=_hw, default=(240, 320) if on_gpu else (64, 64),
                        help="camera frame H,W before the processor's resize")
    parser.add_argument("--text-tokens", type=int, default=64,
                        help="prompt tokens besides the image's (chat template + instruction)")
    parser.add_argument("--batch-size", type=int, default=64 if on_gpu else 2)
    parser.add_argument("--chunk-len", type=int, default=30)
    parser.add_argument("--euler-steps", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=20 if on_gpu else 2)
    parser.add_argument("--parts", default="encode,prefill,chunk",
                        help="which of encode,prefill,chunk to run")
    parser.add_argument("--out", default="bench/results")
    parser.add_argument("--name", default="system2", help="results file stem")
    args = parser.parse_args(argv)
    parts = {p.strip() for p in args.parts.split(",") if p.strip()}
    known = {"encode", "prefill", "chunk"}
    if not parts or not parts <= known:
        parser.error(f"--parts takes some of {sorted(known)}, got {args.parts!r}")
    dtype = "bfloat16" if on_gpu else "float32"
    feature_dim = get_model_preset(args.system1_preset).context_dim
    source, token_ids = build_source(args.preset, args.image_hw, args.text_tokens, feature_dim,
                                     dtype)
    params = source.init_params()
    num_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(params["model"]))
    print(f"[bench] System-2 on {device_name()}, preset {args.preset} ({num_params:,} params), "
          f"frame {args.image_hw} -> {source.resized_hw}, {source.num_image_tokens} image + "
          f"{args.text_tokens} text tokens")
    benches = {
        "encode": lambda: bench_encode(source, params, token_ids, args.batch_size, args.repeats,
                                       f"encode_b{args.batch_size}"),
        "prefill": lambda: bench_encode(source, params, token_ids, 1, args.repeats, "prefill_b1"),
        "chunk": lambda: bench_chunk(source, params, token_ids, args.system1_preset,
                                     args.chunk_len, args.euler_steps, args.repeats, dtype),
    }
    rows = []
    for part in ("encode", "prefill", "chunk"):
        if part not in parts:
            continue
        row = benches[part]()
        row.update(preset=args.preset, system2_params=num_params,
                   frame_hw=list(args.image_hw), resized_hw=list(source.resized_hw))
        rows.append(row)
        path = write_results(args.name, rows, args.out)  # each row as soon as it is measured
    print_table(rows, ["bench", "preset", "batch_size", "tokens", "image_tokens", "compile_s",
                       "latency_s", "images_per_s", "euler_steps"])
    print(f"[bench] wrote {path}")
    return rows


if __name__ == "__main__":
    run_main(main)
