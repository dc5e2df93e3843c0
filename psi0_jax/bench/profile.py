"""Where a jitted program's device time goes: trace a few calls and sum kernel time by kind.

    summary = profile_calls(fn, "bench/results/trace_train", calls=5, hlo_text=compiled.as_text())

A benchmark row says how fast; this says why. It runs `fn` under `jax.profiler.trace`, reads
the trace back with `jax.profiler.ProfileData`, keeps the events that carry an `hlo_op` (one
per kernel on a GPU, one per thunk on the CPU) and sums their durations:

- by kind: matmul (cuBLAS / CUTLASS GEMMs), attention (cuDNN fused attention), fusion
  (XLA's elementwise and reduction kernels) and other (copies, collectives, the rest);
- by HLO instruction, the top ones with the JAX source op that produced them, taken from the
  compiled module's metadata when its text is given;
- by scope: the first name-stack component of that source after the `jit(...)` wrappers, so a
  train step splits into `jvp(flow_loss)` (forward), `transpose(jvp(flow_loss))` (backward) and
  the `jax.named_scope`s of `psi0_jax.system1.step` (`optimizer`, `ema`, `guard`, `metrics`).

XLA's GPU command buffers replay many kernels as one thunk, so every kernel they hold carries the
buffer's name (`command_buffer_7`) as its `hlo_op`. Those kernels are attributed by their own
name instead, which XLA derives from the HLO instruction it emits (`loop_add_fusion_3` for
`loop_add_fusion.3`); library GEMMs and attention kernels keep their library names, and so
land in scope "(none)". For a full split by scope, GEMMs included, profile with command buffers
off: `XLA_FLAGS=--xla_gpu_enable_command_buffer=` (timings then include the launch gaps the
buffers hide).

`busy_fraction` is summed kernel time over wall time: well below 1 means the device waits
(launch gaps, host work), whatever the kernels do.
"""

from __future__ import annotations

import collections
import glob
import os
import re
import time
from collections.abc import Callable
from typing import Any

import jax

# Substrings of kernel names, lower-cased, that identify each kind. GEMMs appear as cuBLAS
# ("gemm", "nvjet", "xmma", "cutlass") or as XLA's Triton GEMM fusions ("triton_gemm").
KERNEL_KINDS = (
    ("attention", ("cudnn", "fmha", "flash", "attention")),
    ("matmul", ("gemm", "nvjet", "xmma", "cutlass", "cublas", "dot")),
    ("fusion", ("fusion", "loop_", "input_", "reduce", "convert", "transpose", "triton")),
)

CONTAINER_OPS = ("while", "conditional", "call")
COMMAND_BUFFER_OP = "command_buffer"

_METADATA = re.compile(r"^\s*%?([\w.\-]+) = .*?metadata=\{[^}]*op_name=\"([^\"]+)\"", re.M)


def kernel_kind(name: str) -> str:
    lowered = name.lower()
    for kind, needles in KERNEL_KINDS:
        if any(needle in lowered for needle in needles):
            return kind
    return "other"


def op_names(hlo_text: str) -> dict[str, str]:
    """HLO instruction name -> the JAX op_name in its metadata (a compiled module's text)."""
    return {name: op for name, op in _METADATA.findall(hlo_text)}


def kernel_symbol(hlo_name: str) -> str:
    """The kernel name XLA gives the code it emits for HLO instruction `hlo_name`."""
    return re.sub(r"[.\-]", "_", hlo_name)


def scope_of(source: str) -> str:
    """The first name-stack component of a JAX op_name after its `jit(...)` wrappers
    ("jit(step)/optimizer/mul" -> "optimizer"); "(none)" for an op with no scope."""
    parts = [p for p in source.split("/") if p]
    while parts and parts[0].startswith(("jit(", "pjit(")):
        parts.pop(0)
    return parts[0] if len(parts) >= 2 else "(none)"


def device_events(trace_dir: str) -> list[tuple[str, str, float]]:
    """(kernel name, hlo_op, duration in seconds) of every traced event tied to an HLO op, on
    the accelerator planes where there are any, else on the host (the CPU backend)."""
    paths = sorted(glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True))
    if not paths:
        raise FileNotFoundError(f"{trace_dir}: no *.xplane.pb trace written by jax.profiler")
    data = jax.profiler.ProfileData.from_file(paths[-1])
    planes = [p for p in data.planes if p.name.startswith("/device:")]
    if not planes:
        planes = [p for p in data.planes if p.name.startswith("/host:")]
    events = []
    for plane in planes:
        for line in plane.lines:
            for event in line.events:
                stats = dict(event.stats)
                # A host-side while/conditional thunk spans the kernels of its body: counting
                # it as well would count that time twice.
                if "hlo_op" in stats and not str(stats["hlo_op"]).startswith(CONTAINER_OPS):
                    events.append((event.name, str(stats["hlo_op"]), event.duration_ns * 1e-9))
    return events


def summarize_events(events: list[tuple[str, str, float]], wall_s: float, calls: int,
                     hlo_text: str | None = None, top: int = 15) -> dict[str, Any]:
    """Per-call device seconds by kind and by HLO instruction (the `top` largest)."""
    sources = op_names(hlo_text) if hlo_text else {}
    instruction_of_kernel = {kernel_symbol(name): name for name in sources}
    by_kind: dict[str, float] = collections.defaultdict(float)
    by_op: dict[str, float] = collections.defaultdict(float)
    by_scope: dict[str, float] = collections.defaultdict(float)
    kernel_of: dict[str, str] = {}
    count: dict[str, int] = collections.defaultdict(int)
    for name, hlo_op, seconds in events:
        if hlo_op.startswith(COMMAND_BUFFER_OP):
            hlo_op = instruction_of_kernel.get(name, name)
        by_kind[kernel_kind(name)] += seconds
        by_op[hlo_op] += seconds
        by_scope[scope_of(sources.get(hlo_op, ""))] += seconds
        kernel_of.setdefault(hlo_op, name)
        count[hlo_op] += 1
    busy = sum(by_kind.values())
    ops = sorted(by_op.items(), key=lambda item: -item[1])[:top]
    return {
        "calls": calls,
        "wall_s_per_call": wall_s / calls,
        "device_s_per_call": busy / calls,
        "busy_fraction": busy / wall_s if wall_s > 0 else None,
        "kernels_per_call": len(events) / calls,
        "by_kind_s_per_call": {k: v / calls for k, v in sorted(by_kind.items())},
        "by_kind_share": {k: v / busy for k, v in sorted(by_kind.items())} if busy else {},
        # Only meaningful with `hlo_text`: without it every kernel lands in "(none)".
        "by_scope_s_per_call": {k: v / calls for k, v in
                                sorted(by_scope.items(), key=lambda item: -item[1])},
        "top_ops": [{"hlo_op": op, "kernel": kernel_of[op][:80], "kind": kernel_kind(kernel_of[op]),
                     "s_per_call": seconds / calls, "launches_per_call": count[op] / calls,
                     "source": sources.get(op, "")[-120:]} for op, seconds in ops],
    }


def profile_calls(fn: Callable[[], Any], trace_dir: str, calls: int = 5,
                  hlo_text: str | None = None) -> dict[str, Any]:
    """Trace `calls` calls of `fn` (already compiled and warm) and summarise the kernels."""
    jax.block_until_ready(fn())
    with jax.profiler.trace(trace_dir):
        start = time.perf_counter()
        for _ in range(calls):
            jax.block_until_ready(fn())
        wall_s = time.perf_counter() - start
    return summarize_events(device_events(trace_dir), wall_s, calls, hlo_text)


def print_profile(label: str, summary: dict[str, Any]) -> None:
    shares = ", ".join(f"{k} {v:.0%}" for k, v in summary["by_kind_share"].items())
    print(f"[profile] {label}: {summary['wall_s_per_call'] * 1e3:.2f} ms/call wall, "
          f"{summary['device_s_per_call'] * 1e3:.2f} ms in kernels "
          f"(busy {summary['busy_fraction']:.0%}, {summary['kernels_per_call']:.0f} kernels); "
          f"{shares}")
    scopes = ", ".join(f"{k} {v * 1e3:.2f}" for k, v in
                       list(summary.get("by_scope_s_per_call", {}).items())[:6])
    if scopes:
        print(f"    by scope (ms/call): {scopes}")
    for op in summary["top_ops"][:8]:
        print(f"    {op['s_per_call'] * 1e3:7.3f} ms  x{op['launches_per_call']:<5g} "
              f"{op['kind']:<9} {op['hlo_op']:<24} {op['source']}")
