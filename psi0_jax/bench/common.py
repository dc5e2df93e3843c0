"""What every benchmark shares: device peaks, warm-up-then-time, and the JSON + table output."""

from __future__ import annotations

import json
import os
import statistics
import time
from collections.abc import Callable
from typing import Any

import jax

# Dense bf16 peak and HBM bandwidth per card (NVIDIA data sheets, SXM parts).
DEVICE_PEAKS = {
    "H100": {"bf16_flops": 989e12, "hbm_bytes_per_s": 3.35e12},
    "H200": {"bf16_flops": 989e12, "hbm_bytes_per_s": 4.8e12},
}


def device_name() -> str:
    device = jax.devices()[0]
    return f"{device.platform}:{device.device_kind}"


def device_peaks() -> dict[str, float] | None:
    kind = jax.devices()[0].device_kind
    for name, peaks in DEVICE_PEAKS.items():
        if name in kind:
            return peaks
    return None


def time_calls(fn: Callable[[], Any], warmup: int, repeats: int) -> dict[str, float]:
    """Compile + warm up, then time `repeats` calls, each ending in block_until_ready."""
    start = time.perf_counter()
    jax.block_until_ready(fn())
    compile_s = time.perf_counter() - start
    for _ in range(warmup):
        jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return {"first_call_s": compile_s, "median_s": statistics.median(times), "min_s": min(times),
            "max_s": max(times), "repeats": repeats}


def write_results(name: str, rows: list[dict[str, Any]], out_dir: str,
                  summary: dict[str, Any] | None = None) -> str:
    os.makedirs(out_dir, exist_ok=True)
    tag = jax.devices()[0].device_kind.replace(" ", "_").replace("/", "_")
    path = os.path.join(out_dir, f"{name}_{tag}.json")
    record = {"device": device_name(), "jax": jax.__version__, "rows": rows}
    if summary is not None:
        record["summary"] = summary
    with open(path, "w") as f:
        json.dump(record, f, indent=2)
    return path


def print_table(rows: list[dict[str, Any]], columns: list[str]) -> None:
    def fmt(value):
        if isinstance(value, float):
            return f"{value:.4g}"
        return "-" if value is None else str(value)

    cells = [[fmt(row.get(c)) for c in columns] for row in rows]
    widths = [max(len(c), *(len(r[i]) for r in cells)) for i, c in enumerate(columns)]
    print(" | ".join(c.ljust(w) for c, w in zip(columns, widths, strict=True)))
    print("-+-".join("-" * w for w in widths))
    for r in cells:
        print(" | ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)))
