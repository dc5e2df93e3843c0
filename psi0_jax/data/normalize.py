"""Per-dimension normalisation statistics: streamed once over a dataset, stored in checkpoints.

`StreamingStats` sees the data in batches of any size and keeps:
- mean and variance exactly (float64 sums merged batch by batch with Chan et al.'s parallel
  update, which stays stable where a naive sum of squares cancels);
- quantiles from a per-dimension histogram of fixed bin count whose range grows by doubling:
  when a value falls outside, the width doubles (adjacent bins merge in pairs, losing no count)
  until it fits. Memory is bounded (dims x bins) and independent of the dataset size, and the
  quantile error is at most one bin. Each doubling is forced by data beyond the old range, so
  the range stays within a few times the data's own: one bin is ~0.2% of the data's range with
  the default 2048 bins (the tests hold it to 1%).

`normalize`/`unnormalize` accept numpy or jax arrays, so the same stats serve the host-side
loader and jitted inference.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Float

from psi0_jax.data.layouts import ActionLayout, get_layout

MODES = ("zscore", "quantile")
EPS = 1e-6  # keeps constant dims (std 0, q01 == q99) from dividing by zero
_FIELDS = ("mean", "std", "q01", "q99")
# Quantile-normalised values are clipped to this bound by default: the central 98% of every dim
# maps into [-1, 1] untouched, and rare tracking glitches cannot dominate the loss. z-scores are
# not clipped, and unnormalising never clips (the model may extrapolate).
QUANTILE_CLIP = 1.5


@dataclasses.dataclass(frozen=True, eq=False)  # arrays: compare with np, not ==
class NormStats:
    """Per-dim mean, std and 1st/99th percentiles of one layout's vectors (float32 [D] each)."""

    mean: Float[np.ndarray, " D"]
    std: Float[np.ndarray, " D"]
    q01: Float[np.ndarray, " D"]
    q99: Float[np.ndarray, " D"]
    layout: str = ""  # name of the action layout these describe ("" = not bound to one)

    def __post_init__(self):
        arrays = {}
        for name in _FIELDS:
            value = np.asarray(getattr(self, name), dtype=np.float32)
            if value.ndim != 1:
                raise ValueError(f"NormStats.{name}: expected a 1-D array [D], got {value.shape}")
            if not np.isfinite(value).all():
                bad = np.flatnonzero(~np.isfinite(value))
                raise ValueError(
                    f"NormStats.{name}: expected finite values, got NaN/inf at dims "
                    f"{bad[:8].tolist()} (was a NaN in the data?)"
                )
            arrays[name] = value
        dims = {name: value.shape[0] for name, value in arrays.items()}
        if len(set(dims.values())) != 1:
            raise ValueError(f"NormStats: fields disagree on the dimension: {dims}")
        if (arrays["std"] < 0).any():
            raise ValueError("NormStats.std: expected non-negative values")
        if (arrays["q01"] > arrays["q99"]).any():
            raise ValueError("NormStats: expected q01 <= q99 in every dim")
        for name, value in arrays.items():
            value.setflags(write=False)  # shared by loader and checkpoint: keep it immutable
            object.__setattr__(self, name, value)
        if self.layout:
            self.check_layout(self.layout)

    @property
    def dim(self) -> int:
        return int(self.mean.shape[0])

    def check_layout(self, layout: ActionLayout | str) -> None:
        """Raise unless these stats describe `layout` (same name if bound, same width)."""
        layout = get_layout(layout) if isinstance(layout, str) else layout
        if self.layout and self.layout != layout.name:
            raise ValueError(
                f"normalisation stats were computed for layout {self.layout!r}, "
                f"not {layout.name!r}"
            )
        if self.dim != layout.dim:
            raise ValueError(
                f"normalisation stats have {self.dim} dims but layout {layout.name!r} has "
                f"{layout.dim}"
            )

    def to_json_dict(self) -> dict[str, Any]:
        """Plain lists of floats, so the stats travel inside a checkpoint's JSON assets."""
        out: dict[str, Any] = {"layout": self.layout, "dim": self.dim}
        out.update({name: [float(v) for v in getattr(self, name)] for name in _FIELDS})
        return out

    @classmethod
    def from_json_dict(
        cls, data: dict[str, Any], layout: ActionLayout | str | None = None
    ) -> NormStats:
        """Inverse of `to_json_dict`; with `layout`, also check the stats belong to it."""
        missing = [key for key in ("dim", *_FIELDS) if key not in data]
        if missing:
            raise ValueError(f"normalisation stats JSON lacks keys {missing}")
        dim = int(data["dim"])
        for name in _FIELDS:
            if len(data[name]) != dim:
                raise ValueError(
                    f"normalisation stats JSON: {name!r} has {len(data[name])} values, "
                    f"expected dim={dim}"
                )
        stats = cls(*(np.asarray(data[name], np.float64) for name in _FIELDS),
                    layout=str(data.get("layout", "")))
        if layout is not None:
            stats.check_layout(layout)
        return stats


class StreamingStats:
    """Accumulates NormStats over [N, D] batches without holding the data (see module doc)."""

    def __init__(self, dim: int, num_bins: int = 2048):
        if dim <= 0 or num_bins < 2 or num_bins % 2:
            raise ValueError(f"need dim > 0 and an even num_bins >= 2, got {dim}, {num_bins}")
        self.dim = dim
        self.num_bins = num_bins
        self.count = 0
        self._mean = np.zeros(dim, np.float64)
        self._m2 = np.zeros(dim, np.float64)  # sum of squared deviations from the mean
        self._lo = np.zeros(dim, np.float64)  # histogram range [lo, lo + num_bins * width)
        self._width = np.zeros(dim, np.float64)
        self._hist = np.zeros((dim, num_bins), np.int64)
        self._histogram_started = False

    def update(self, batch: Float[np.ndarray, "N D"]) -> None:
        batch = np.asarray(batch, np.float64)
        if batch.ndim != 2 or batch.shape[1] != self.dim:
            raise ValueError(f"StreamingStats.update: expected [N, {self.dim}], got {batch.shape}")
        if batch.shape[0] == 0:
            return
        if not np.isfinite(batch).all():
            rows, cols = np.nonzero(~np.isfinite(batch))
            raise ValueError(
                f"StreamingStats.update: NaN/inf at row {rows[0]}, dim {cols[0]} of the batch"
            )
        self._update_moments(batch)
        self._update_histogram(batch)

    def _update_moments(self, batch: np.ndarray) -> None:
        n_b = batch.shape[0]
        mean_b = batch.mean(axis=0)
        m2_b = ((batch - mean_b) ** 2).sum(axis=0)
        n_a = self.count
        total = n_a + n_b
        delta = mean_b - self._mean
        self._mean = self._mean + delta * (n_b / total)
        self._m2 = self._m2 + m2_b + delta**2 * (n_a * n_b / total)
        self.count = total

    def _update_histogram(self, batch: np.ndarray) -> None:
        lo_b, hi_b = batch.min(axis=0), batch.max(axis=0)
        if not self._histogram_started:  # first batch: fit the range to it
            span = hi_b - lo_b
            # A constant dim still needs a positive width; relative to its magnitude so that
            # later values nearby land in distinct bins.
            floor = 1e-6 * np.maximum(1.0, np.abs(lo_b))
            self._width = np.maximum(span, floor) * (1.0 + 1e-9) / self.num_bins
            self._lo = lo_b.copy()
            self._histogram_started = True
        for d in np.flatnonzero((lo_b < self._lo) | (hi_b >= self._hi())):
            self._grow(d, lo_b[d], hi_b[d])
        index = np.floor((batch - self._lo) / self._width).astype(np.int64)
        index = np.clip(index, 0, self.num_bins - 1)  # guards the float edge at hi
        flat = index + np.arange(self.dim)[None, :] * self.num_bins
        self._hist += np.bincount(flat.ravel(), minlength=self.dim * self.num_bins).reshape(
            self.dim, self.num_bins)

    def _hi(self) -> np.ndarray:
        return self._lo + self._width * self.num_bins

    def _grow(self, d: int, lo: float, hi: float) -> None:
        """Double dim d's range until [lo, hi] fits, merging bin pairs so no count moves wrong."""
        half = self.num_bins // 2
        while lo < self._lo[d] or hi >= self._lo[d] + self._width[d] * self.num_bins:
            merged = self._hist[d].reshape(half, 2).sum(axis=1)
            new = np.zeros(self.num_bins, np.int64)
            if lo < self._lo[d]:
                # Extend downwards: old range becomes the upper half of the new one.
                new[half:] = merged
                self._lo[d] -= self._width[d] * self.num_bins
            else:
                new[:half] = merged
            self._hist[d] = new
            self._width[d] *= 2.0

    @property
    def mean(self) -> np.ndarray:
        return self._mean.copy()

    @property
    def var(self) -> np.ndarray:
        """Population variance (ddof=0), as numpy's default."""
        return self._m2 / max(self.count, 1)

    def quantile(self, q: float) -> np.ndarray:
        """Per-dim q-quantile, linear inside the bin where the cumulative count crosses q * N."""
        if self.count == 0:
            raise ValueError("StreamingStats.quantile: no data seen yet")
        cumulative = np.cumsum(self._hist, axis=1)
        target = q * self.count
        out = np.empty(self.dim, np.float64)
        for d in range(self.dim):
            b = int(np.searchsorted(cumulative[d], target, side="left"))
            b = min(b, self.num_bins - 1)
            before = cumulative[d, b - 1] if b > 0 else 0
            in_bin = self._hist[d, b]
            frac = (target - before) / in_bin if in_bin else 0.5
            out[d] = self._lo[d] + self._width[d] * (b + float(np.clip(frac, 0.0, 1.0)))
        return out

    def finalize(self, layout: ActionLayout | str = "") -> NormStats:
        """The accumulated NormStats, optionally bound to (and checked against) a layout."""
        if self.count == 0:
            raise ValueError("StreamingStats.finalize: no data seen; is the dataset empty?")
        name = layout if isinstance(layout, str) else layout.name
        q01, q99 = self.quantile(0.01), self.quantile(0.99)
        # Within-bin interpolation could in principle cross on a degenerate (constant) dim;
        # NormStats requires q01 <= q99.
        q01, q99 = np.minimum(q01, q99), np.maximum(q01, q99)
        return NormStats(self.mean, np.sqrt(self.var), q01, q99, layout=name)


def _array_module(x: Any):
    # jax arrays (tracers included) stay in jax so the functions work under jit; anything else
    # (numpy arrays, lists, scalars) is handled by numpy on the host.
    return jnp if isinstance(x, jax.Array) else np


def _check(x: Any, stats: NormStats, mode: str) -> None:
    if mode not in MODES:
        raise ValueError(f"normalisation mode {mode!r} unknown; expected one of {MODES}")
    if x.shape[-1] != stats.dim:
        raise ValueError(
            f"normalise: last axis has {x.shape[-1]} dims but the stats have {stats.dim}"
            + (f" (layout {stats.layout!r})" if stats.layout else "")
        )


def normalize(
    x: Float[Any, "*B D"], stats: NormStats, mode: str, clip: float | None | str = "default"
) -> Float[Any, "*B D"]:
    """Map raw vectors to the model's scale: "zscore" (x - mean) / (std + eps), or "quantile"
    [q01, q99] -> [-1, 1].

    `clip` bounds the result to [-clip, clip]; None never clips; "default" (what training and
    inference both use unless told otherwise, so they always agree) clips quantile mode at
    QUANTILE_CLIP and leaves z-scores alone.
    """
    xp = _array_module(x)
    x = xp.asarray(x)
    _check(x, stats, mode)
    if clip == "default":
        clip = QUANTILE_CLIP if mode == "quantile" else None
    if mode == "zscore":
        out = (x - stats.mean) / (stats.std + EPS)
    else:
        out = 2.0 * (x - stats.q01) / (stats.q99 - stats.q01 + EPS) - 1.0
    if clip is not None:
        out = xp.clip(out, -clip, clip)
    return out.astype(x.dtype) if xp.issubdtype(x.dtype, xp.floating) else out


def unnormalize(x: Float[Any, "*B D"], stats: NormStats, mode: str) -> Float[Any, "*B D"]:
    """Inverse of `normalize` (without clipping: the model may extrapolate past the quantiles)."""
    xp = _array_module(x)
    x = xp.asarray(x)
    _check(x, stats, mode)
    if mode == "zscore":
        out = x * (stats.std + EPS) + stats.mean
    else:
        out = (x + 1.0) * 0.5 * (stats.q99 - stats.q01 + EPS) + stats.q01
    return out.astype(x.dtype) if xp.issubdtype(x.dtype, xp.floating) else out


def stats_close(a: NormStats, b: NormStats, rtol: float = 1e-5) -> bool:
    """True when two stats match (same layout, dims and values); used to verify a resume."""
    return (
        a.layout == b.layout and a.dim == b.dim
        and all(np.allclose(getattr(a, n), getattr(b, n), rtol=rtol, atol=1e-7) for n in _FIELDS)
    )

