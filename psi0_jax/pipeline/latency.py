"""A latency simulator for the closed loop: how long System-1 takes to answer, per chunk.

A delay in milliseconds is drawn from a configured distribution, once per chunk or once per
episode, and turned into control steps: rounded up at the control rate (an answer 1 ms late
misses that step) and clipped to `replan_every - 1`, since the executors keep one chunk in
flight and a request must be answered before the next one goes out. The result is a table
[episodes, chunks] of step delays that the executors read per episode (`executors.py`), so
episodes of one rollout see different delays while the replan branch stays shared.

Distributions (`LatencyConfig.distribution`):
- "constant": `constant_ms` every time.
- "uniform": U[`low_ms`, `high_ms`].
- "histogram": an empirical histogram, measured on the robot or from a benchmark: bin edges
  `histogram_edges_ms` (ascending, one more than the counts) and `histogram_counts`; a draw picks
  a bin with probability proportional to its count, then a uniform point inside it.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int, PRNGKeyArray

from psi0_jax.configs.base import ConfigError, check, check_choice

LATENCY_DISTRIBUTIONS = ("constant", "uniform", "histogram")
LATENCY_PER = ("chunk", "episode")

# ms / control period can land a hair above an integer (100 ms at 30 Hz is 3.0000000000000004
# steps); a delay within this many steps of an integer counts as that integer before rounding up.
_STEP_TOLERANCE = 1e-6


@dataclasses.dataclass(frozen=True)
class LatencyConfig:
    """Which inference delays the rollout simulates (module doc)."""

    distribution: str = "constant"  # "constant", "uniform" or "histogram"
    per: str = "chunk"  # "chunk": a fresh draw per request; "episode": one draw per episode
    constant_ms: float = 0.0  # the delay of "constant"
    low_ms: float = 0.0  # lower bound of "uniform"
    high_ms: float = 0.0  # upper bound of "uniform"
    histogram_edges_ms: tuple[float, ...] = ()  # bin edges of "histogram", ascending
    histogram_counts: tuple[float, ...] = ()  # counts (or weights) per bin of "histogram"

    def validate(self, prefix: str = "latency") -> None:
        check_choice(self.distribution, LATENCY_DISTRIBUTIONS, f"{prefix}.distribution")
        check_choice(self.per, LATENCY_PER, f"{prefix}.per")
        if self.distribution == "constant":
            check(self.constant_ms >= 0.0, f"{prefix}.constant_ms", "must be >= 0")
        elif self.distribution == "uniform":
            check(0.0 <= self.low_ms <= self.high_ms, f"{prefix}.low_ms",
                  f"need 0 <= low_ms <= high_ms, got {self.low_ms}, {self.high_ms}")
        else:
            edges, counts = self.histogram_edges_ms, self.histogram_counts
            check(len(counts) >= 1 and len(edges) == len(counts) + 1,
                  f"{prefix}.histogram_edges_ms",
                  f"need one more edge than counts, got {len(edges)} edges, {len(counts)} counts")
            check(edges[0] >= 0.0 and all(np.diff(edges) > 0.0),
                  f"{prefix}.histogram_edges_ms", f"must be >= 0 and ascending, got {edges}")
            check(all(c >= 0.0 for c in counts) and sum(counts) > 0.0,
                  f"{prefix}.histogram_counts", f"must be >= 0 with a positive sum, got {counts}")

    @property
    def max_ms(self) -> float:
        """The longest delay this distribution can draw."""
        if self.distribution == "constant":
            return float(self.constant_ms)
        if self.distribution == "uniform":
            return float(self.high_ms)
        counts = self.histogram_counts
        last = max(i for i, c in enumerate(counts) if c > 0)
        return float(self.histogram_edges_ms[last + 1])


def constant_latency(delay_ms: float) -> LatencyConfig:
    return LatencyConfig(distribution="constant", constant_ms=float(delay_ms))


def ms_to_steps(delay_ms: Float[Array, "..."] | float, control_dt: float, replan_every: int
                ) -> Int[Array, "..."]:
    """Delays in ms -> control steps: ceil(ms / (1000 * control_dt)), clipped to
    [0, replan_every - 1] (one chunk in flight)."""
    if control_dt <= 0.0:
        raise ConfigError(f"control_dt must be positive, got {control_dt}")
    if replan_every < 1:
        raise ConfigError(f"replan_every must be >= 1, got {replan_every}")
    steps = jnp.asarray(delay_ms, jnp.float32) / jnp.float32(1000.0 * control_dt)
    steps = jnp.ceil(steps - _STEP_TOLERANCE)
    return jnp.clip(steps, 0, replan_every - 1).astype(jnp.int32)


def max_delay_steps(config: LatencyConfig, control_dt: float, replan_every: int) -> int:
    """The most control steps a draw of `config` can come to (for the executors' checks)."""
    return int(ms_to_steps(config.max_ms, control_dt, replan_every))


def draw_delay_ms(key: PRNGKeyArray, config: LatencyConfig, shape: tuple[int, ...]
                  ) -> Float[Array, "..."]:
    """Delays in ms of `shape` from the configured distribution (no per-episode sharing)."""
    if config.distribution == "constant":
        return jnp.full(shape, config.constant_ms, jnp.float32)
    if config.distribution == "uniform":
        return jax.random.uniform(key, shape, jnp.float32, config.low_ms, config.high_ms)
    bin_key, within_key = jax.random.split(key)
    del key
    counts = np.asarray(config.histogram_counts, np.float64)
    edges = jnp.asarray(config.histogram_edges_ms, jnp.float32)
    bins = jax.random.choice(bin_key, len(counts), shape, p=jnp.asarray(counts / counts.sum()))
    fraction = jax.random.uniform(within_key, shape, jnp.float32)
    return edges[bins] + fraction * (edges[bins + 1] - edges[bins])


def draw_delay_steps(episode_keys: PRNGKeyArray, config: LatencyConfig, num_chunks: int,
                     control_dt: float, replan_every: int) -> Int[Array, "e k"]:
    """The delay in control steps of every chunk of every episode, [episodes, num_chunks].

    Each episode draws from its own key, so episode i's delays do not depend on how many
    episodes run; with `per` = "episode" one draw fills the episode's row.
    """
    config.validate()
    if num_chunks < 1:
        raise ConfigError(f"num_chunks must be >= 1, got {num_chunks}")

    def one(key):
        if config.per == "episode":
            return jnp.broadcast_to(draw_delay_ms(key, config, ()), (num_chunks,))
        return draw_delay_ms(key, config, (num_chunks,))

    return ms_to_steps(jax.vmap(one)(episode_keys), control_dt, replan_every)


def num_chunks(num_steps: int, replan_every: int) -> int:
    """Requests in an episode of `num_steps` control steps: one every `replan_every` from 0."""
    return max(1, math.ceil(num_steps / replan_every))


def parse_latency(spec: str) -> LatencyConfig:
    """A command-line latency: "constant:MS", "uniform:LOW:HIGH" or
    "histogram:E0,E1,...,En:C1,...,Cn" (ms edges, then counts), with "@episode" appended for
    one draw per episode (default: per chunk). E.g. "uniform:50:200@episode"."""
    body, _, per = spec.partition("@")
    kind, _, rest = body.partition(":")
    parts = rest.split(":") if rest else []
    try:
        if kind == "constant" and len(parts) == 1:
            config = constant_latency(float(parts[0]))
        elif kind == "uniform" and len(parts) == 2:
            config = LatencyConfig(distribution="uniform", low_ms=float(parts[0]),
                                   high_ms=float(parts[1]))
        elif kind == "histogram" and len(parts) == 2:
            config = LatencyConfig(
                distribution="histogram",
                histogram_edges_ms=tuple(float(x) for x in parts[0].split(",")),
                histogram_counts=tuple(float(x) for x in parts[1].split(",")))
        else:
            raise ValueError
    except ValueError:
        raise ConfigError(f"latency {spec!r}: expected constant:MS, uniform:LOW:HIGH or "
                          "histogram:EDGES:COUNTS (comma-separated ms), optionally @episode"
                          ) from None
    config = dataclasses.replace(config, per=per or "chunk")
    config.validate()
    return config
