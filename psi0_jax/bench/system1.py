"""System-1 benchmark: train-step throughput / MFU and batch-1 sampling latency.

    python -m psi0_jax.bench.system1 --preset psi0 --batch-size 128

MFU counts matmul FLOPs analytically (3x the forward pass for forward + backward) against the
card's dense bf16 peak. Sampling latency is compared with the time needed just to read the
bf16 weights once per Euler step from HBM, the bound for batch-1 inference.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import jax
import jax.numpy as jnp

from psi0_jax.bench.common import device_name, device_peaks, print_table, time_calls, write_results
from psi0_jax.bench.profile import print_profile, profile_calls
from psi0_jax.configs.system1 import FlowConfig, OptimizerConfig
from psi0_jax.data.loader import CONTEXT_POSITIONS_KEY, HAND_POSITIONS_KEY
from psi0_jax.runs.cli import run_main
from psi0_jax.runs.optimizer import make_optimizer
from psi0_jax.system1 import flow
from psi0_jax.system1.action_expert import ActionExpert
from psi0_jax.system1.mmdit import count_params, forward_flops_per_sample, get_model_preset
from psi0_jax.system1.state import create_train_state
from psi0_jax.system1.step import make_train_step


def synthetic_batch(key, model_config, batch_size, chunk_len, num_context_tokens):
    """Random inputs of a batch; with `rope_3d`, also scene points within 2 m of the torso
    and hands within 0.5 m (their values do not change the cost)."""
    keys = jax.random.split(key, 5)
    batch = {
        "context_tokens": jax.random.normal(keys[0], (batch_size, num_context_tokens,
                                                      model_config.context_dim)),
        "context_mask": jnp.ones((batch_size, num_context_tokens), bool),
        "proprio": jax.random.normal(keys[1], (batch_size, model_config.proprio_dim)),
        "actions": jax.random.normal(keys[2], (batch_size, chunk_len, model_config.action_dim)),
        "action_mask": jnp.ones((batch_size, model_config.action_dim), bool),
    }
    if model_config.rope_3d:
        batch[CONTEXT_POSITIONS_KEY] = jax.random.uniform(
            keys[3], (batch_size, num_context_tokens, 3), minval=-2.0, maxval=2.0)
        batch[HAND_POSITIONS_KEY] = jax.random.uniform(
            keys[4], (batch_size, 2, 3), minval=-0.5, maxval=0.5)
    return batch


# What a sampler reads of a batch: the observation, without the chunk to predict.
OBSERVATION_KEYS = ("context_tokens", "context_mask", "proprio", CONTEXT_POSITIONS_KEY,
                    HAND_POSITIONS_KEY)


# The executed prefix the clean-prefix sampling bench conditions on: a typical delay.
RTC_BENCH_DELAY = 4


def compile_ahead(fn, *args, **jit_kwargs):
    """`jax.jit(fn)` lowered and compiled for `args`: the executable (which takes the same
    arguments), its optimised HLO text (for the profile's source names) and the seconds spent."""
    start = time.perf_counter()
    compiled = jax.jit(fn, **jit_kwargs).lower(*args).compile()
    return compiled, compiled.as_text(), time.perf_counter() - start


def bench_train_step(model_config, batch_size, chunk_len, num_context_tokens, repeats,
                     profile_dir: str | None = None, training_rtc: bool = False):
    """One optimizer step; `training_rtc` trains with training-time real-time chunking (per
    action token flow time, the modulation of the action stream per token)."""
    expert = ActionExpert(model_config, FlowConfig(training_rtc=training_rtc))
    optimizer = make_optimizer(OptimizerConfig(warmup_steps=10), 1000)
    init = jax.jit(lambda k: create_train_state(
        expert.init(k, chunk_len, num_context_tokens), optimizer))
    state = init(jax.random.key(0))
    batch = synthetic_batch(jax.random.key(1), model_config, batch_size, chunk_len,
                            num_context_tokens)
    key = jax.random.key(2)
    step, hlo_text, compile_s = compile_ahead(make_train_step(expert, optimizer, 0.999), state,
                                              batch, key, donate_argnums=0)
    holder = {"state": state}

    def one_step():
        holder["state"], metrics = step(holder["state"], batch, key)
        return metrics["loss"]

    timing = time_calls(one_step, warmup=3, repeats=repeats)
    flops = 3.0 * forward_flops_per_sample(model_config, chunk_len, num_context_tokens,
                                           per_token_time=training_rtc) * batch_size
    tflops = flops / timing["median_s"] / 1e12
    peaks = device_peaks()
    row = {
        "bench": "train_step_rtc" if training_rtc else "train_step",
        "preset": model_config_name(model_config),
        "num_params": count_params(holder["state"].params), "batch_size": batch_size,
        "chunk_len": chunk_len, "context_tokens": num_context_tokens,
        "compile_s": compile_s + timing["first_call_s"], "step_s": timing["median_s"],
        "samples_per_s": batch_size / timing["median_s"], "tflops": tflops,
        "mfu": tflops * 1e12 / peaks["bf16_flops"] if peaks else None,
    }
    if profile_dir:
        row["profile"] = profile_calls(one_step, os.path.join(profile_dir, "train_step"),
                                       calls=min(repeats, 5), hlo_text=hlo_text)
        print_profile(f"train step, batch {batch_size}", row["profile"])
    return row


def bench_step_breakdown(model_config, batch_size, chunk_len, num_context_tokens, repeats,
                         profile_dir: str | None = None):
    """Where a train step's time goes: the loss alone (forward), loss and gradients (forward +
    backward), and the whole step (plus clipping, AdamW, EMA and the non-finite guard), each
    jitted on its own on the same batch; the differences are the backward and optimizer
    shares."""
    expert = ActionExpert(model_config, FlowConfig())
    params = jax.jit(lambda k: expert.init(k, chunk_len, num_context_tokens))(jax.random.key(0))
    batch = synthetic_batch(jax.random.key(1), model_config, batch_size, chunk_len,
                            num_context_tokens)
    key = jax.random.key(2)
    forward = jax.jit(lambda p, b, k: expert.loss(p, b, k)[0])
    gradients = jax.jit(lambda p, b, k: jax.grad(lambda q: expert.loss(q, b, k)[0])(p))
    rows = []
    flops = forward_flops_per_sample(model_config, chunk_len, num_context_tokens) * batch_size
    for part, fn, part_flops in (("forward", lambda: forward(params, batch, key), flops),
                                 ("forward_backward", lambda: gradients(params, batch, key),
                                  3.0 * flops)):
        timing = time_calls(fn, warmup=3, repeats=repeats)
        rows.append({"bench": f"train_{part}", "preset": model_config_name(model_config),
                     "batch_size": batch_size, "compile_s": timing["first_call_s"],
                     "step_s": timing["median_s"],
                     "tflops": part_flops / timing["median_s"] / 1e12})
    params = None  # free the weights before the full step allocates its own train state
    full = bench_train_step(model_config, batch_size, chunk_len, num_context_tokens, repeats,
                            profile_dir)
    backward_s = rows[1]["step_s"]
    rows.append({**full, "bench": "train_full_step",
                 "optimizer_share": (full["step_s"] - backward_s) / full["step_s"]})
    return rows


def bench_sampling(model_config, chunk_len, num_context_tokens, num_steps, repeats,
                   hoisted: bool = True, paired: bool = False,
                   profile_dir: str | None = None, clean_prefix: bool = False):
    """10-step sampling latency at batch 1. `hoisted=False` is the baseline: every Euler step
    computes the time conditioning itself (`velocity_fn`) instead of looking it up. `paired`
    samples with paired streams, the weights converted once before timing, as a deployed
    policy converts them at load. `clean_prefix` samples conditioned on an executed prefix of
    RTC_BENCH_DELAY rows (training-time real-time chunking, the "rtc_trained" executor)."""
    if paired:
        model_config = dataclasses.replace(model_config, paired_stream_sampling=True)
    expert = ActionExpert(model_config, FlowConfig(num_sample_steps=num_steps))
    params = jax.jit(lambda k: expert.init(k, chunk_len, num_context_tokens))(jax.random.key(0))
    # Inference params in the compute dtype: batch-1 sampling is bound by reading weights.
    params = jax.tree.map(lambda p: p.astype(jnp.dtype(model_config.dtype)), params)
    if paired:
        expert, params = expert.sampling_layout(params)
    batch = synthetic_batch(jax.random.key(1), model_config, 1, chunk_len, num_context_tokens)
    observation = {k: batch[k] for k in OBSERVATION_KEYS if k in batch}
    shape = (1, chunk_len, model_config.action_dim)

    prefix = jnp.zeros(shape, jnp.float32)
    prefix_len = jnp.full((1,), min(RTC_BENCH_DELAY, chunk_len - 1), jnp.int32)

    def sample(p, obs, k):
        if hoisted and clean_prefix:
            return expert.sample(p, obs, k, chunk_len, num_steps, prefix=prefix,
                                 prefix_len=prefix_len)
        if hoisted:
            return expert.sample(p, obs, k, chunk_len, num_steps)
        return flow.sample_actions_from_key(expert.velocity_fn(p, obs), k, shape, num_steps,
                                            expert.flow_config.max_sample_steps)

    key = jax.random.key(3)
    compiled, hlo_text, compile_s = compile_ahead(sample, params, observation, key)
    timing = time_calls(lambda: compiled(params, observation, key), warmup=5, repeats=repeats)
    param_bytes = sum(p.size * p.dtype.itemsize for p in jax.tree.leaves(params))
    peaks = device_peaks()
    bound = param_bytes * num_steps / peaks["hbm_bytes_per_s"] if peaks else None
    row = {
        "bench": ("sample_b1_paired" if paired else "sample_b1") + (
            "_prefix" if clean_prefix else "") if hoisted else "sample_b1_per_step_time",
        "preset": model_config_name(model_config),
        "num_params": count_params(params), "euler_steps": num_steps, "chunk_len": chunk_len,
        "compile_s": compile_s + timing["first_call_s"], "latency_s": timing["median_s"],
        "weights_read_bound_s": bound,
        "latency_over_bound": timing["median_s"] / bound if bound else None,
    }
    if profile_dir:
        row["profile"] = profile_calls(lambda: compiled(params, observation, key),
                                       os.path.join(profile_dir, row["bench"]),
                                       calls=min(repeats, 10), hlo_text=hlo_text)
        print_profile(row["bench"], row["profile"])
    return row


def model_config_name(model_config) -> str:
    scanned = ("-stacked" if model_config.unroll_stacked else "-scan") if model_config.scan_layers else ""
    rope_3d = "-rope3d" if model_config.rope_3d else ""
    return f"w{model_config.width}d{model_config.depth}h{model_config.num_heads}{scanned}{rope_3d}"


def main(argv: list[str] | None = None) -> list[dict]:
    on_gpu = jax.default_backend() == "gpu"
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--preset", default="psi0" if on_gpu else "tiny")
    parser.add_argument("--batch-size", type=int, default=128 if on_gpu else 8)
    parser.add_argument("--chunk-len", type=int, default=30)
    parser.add_argument("--context-tokens", type=int, default=64)
    parser.add_argument("--euler-steps", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=20 if on_gpu else 3)
    parser.add_argument("--attention", default="cudnn" if on_gpu else "xla")
    parser.add_argument("--parts", default="train,sample",
                        help="which of train,train_rtc,sample,sample_prefix,sample_baseline,"
                             "sample_paired,breakdown to run (train_rtc: the step with "
                             "training-time real-time chunking; sample_prefix: sampling "
                             "conditioned on a clean executed prefix; breakdown: forward, "
                             "forward+backward and full step timed apart; sample_baseline: "
                             "sampling without the hoisted time conditioning; sample_paired: "
                             "with paired streams)")
    parser.add_argument("--scan-layers", action="store_true",
                        help="run the MM-DiT's blocks as one nn.scan over stacked weights")
    parser.add_argument("--unroll-stacked", action="store_true",
                        help="with --scan-layers: keep the weights stacked but train unrolled")
    parser.add_argument("--rope-3d", action="store_true",
                        help="with 3D relative rotary attention (model.rope_3d) on synthetic "
                             "scene points and hand positions")
    parser.add_argument("--profile", action="store_true",
                        help="also trace the train step and the samplers and sum kernel time by "
                             "kind (matmul, attention, fusion) and by HLO op")
    parser.add_argument("--out", default="bench/results")
    parser.add_argument("--name", default="system1", help="results file stem")
    args = parser.parse_args(argv)
    parts = {p.strip() for p in args.parts.split(",") if p.strip()}
    known = {"train", "train_rtc", "sample", "sample_prefix", "sample_baseline",
             "sample_paired", "breakdown"}
    if not parts or not parts <= known:
        parser.error(f"--parts takes some of {sorted(known)}, got {args.parts!r}")
    profile_dir = os.path.join(args.out, f"trace_{args.name}") if args.profile else None

    model_config = dataclasses.replace(
        get_model_preset(args.preset), attention_impl=args.attention,
        dtype="bfloat16" if on_gpu else "float32", scan_layers=args.scan_layers,
        unroll_stacked=args.unroll_stacked, rope_3d=args.rope_3d,
    )
    model_config.validate()
    print(f"[bench] System-1 on {device_name()}, preset {args.preset}")
    rows = []
    if "train" in parts:
        rows.append(bench_train_step(model_config, args.batch_size, args.chunk_len,
                                     args.context_tokens, args.repeats, profile_dir))
    if "train_rtc" in parts:
        rows.append(bench_train_step(model_config, args.batch_size, args.chunk_len,
                                     args.context_tokens, args.repeats, profile_dir,
                                     training_rtc=True))
    if "breakdown" in parts:
        rows += bench_step_breakdown(model_config, args.batch_size, args.chunk_len,
                                     args.context_tokens, args.repeats, profile_dir)
    if "sample" in parts:
        rows.append(bench_sampling(model_config, args.chunk_len, args.context_tokens,
                                   args.euler_steps, args.repeats, profile_dir=profile_dir))
    if "sample_prefix" in parts:
        rows.append(bench_sampling(model_config, args.chunk_len, args.context_tokens,
                                   args.euler_steps, args.repeats, profile_dir=profile_dir,
                                   clean_prefix=True))
    if "sample_baseline" in parts:
        rows.append(bench_sampling(model_config, args.chunk_len, args.context_tokens,
                                   args.euler_steps, args.repeats, hoisted=False,
                                   profile_dir=profile_dir))
    if "sample_paired" in parts:
        rows.append(bench_sampling(model_config, args.chunk_len, args.context_tokens,
                                   args.euler_steps, args.repeats, paired=True,
                                   profile_dir=profile_dir))
    print_table(rows, ["bench", "preset", "num_params", "batch_size", "compile_s", "step_s",
                       "samples_per_s", "tflops", "mfu", "optimizer_share", "latency_s",
                       "weights_read_bound_s", "latency_over_bound"])
    print(f"[bench] wrote {write_results(args.name, rows, args.out)}")
    return rows


if __name__ == "__main__":
    run_main(main)
