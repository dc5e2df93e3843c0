from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psi0_jax.data.layouts import EGODEX48, G1_36
from psi0_jax.data.normalize import QUANTILE_CLIP, NormStats, StreamingStats, normalize, unnormalize


def _data(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n = 6000
    x = np.stack([
        rng.normal(0.0, 1.0, n),
        rng.normal(5.0, 10.0, n),
        rng.normal(-3.0, 0.01, n),  # tiny spread far from zero
        rng.exponential(1.0, n),  # skewed
        np.full(n, 2.5),  # constant
    ], axis=-1)
    # Later rows spread wider in both directions, so the histogram range has to grow.
    x[3000:, :4] *= np.array([4.0, 3.0, 2.0, 5.0])
    return x


@pytest.mark.parametrize("sizes", [[6000], [1, 2, 997, 3000, 1, 1999], [7] * 857 + [1]])
def test_streaming_stats_match_numpy(sizes):
    x = _data()
    stats = StreamingStats(x.shape[1])
    begin = 0
    for size in sizes:
        stats.update(x[begin:begin + size])
        begin += size
    assert begin == len(x) and stats.count == len(x)
    result = stats.finalize()
    np.testing.assert_allclose(result.mean, x.mean(axis=0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(result.std, x.std(axis=0), rtol=1e-5, atol=1e-5)
    span = np.ptp(x, axis=0) + 1e-12
    for q, got in ((0.01, result.q01), (0.99, result.q99)):
        error = np.abs(got - np.quantile(x, q, axis=0)) / np.maximum(span, 1e-6)
        assert (error < 0.01).all(), (q, error)
    assert result.q01[4] == pytest.approx(2.5, abs=1e-5) and result.std[4] == 0.0


def test_streaming_stats_reject_nan_and_bad_width():
    stats = StreamingStats(3)
    with pytest.raises(ValueError, match="NaN"):
        stats.update(np.array([[0.0, np.nan, 1.0]]))
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        stats.update(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="no data"):
        stats.finalize()


def _stats() -> NormStats:
    stats = StreamingStats(5)
    stats.update(_data(1))
    return stats.finalize()


@pytest.mark.parametrize("mode", ["zscore", "quantile"])
def test_normalize_round_trip(mode):
    stats = _stats()
    x = _data(2).astype(np.float32)
    y = normalize(x, stats, mode, clip=None)
    assert y.dtype == np.float32 and y.shape == x.shape
    np.testing.assert_allclose(unnormalize(y, stats, mode), x, rtol=1e-4, atol=1e-4)
    # The same functions on jax arrays, under jit, give the same numbers.
    y_jax = jax.jit(lambda v: normalize(v, stats, mode, clip=None))(jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(y_jax), y, rtol=1e-5, atol=1e-5)
    back = jax.jit(lambda v: unnormalize(v, stats, mode))(y_jax)
    np.testing.assert_allclose(np.asarray(back), x, rtol=1e-4, atol=1e-4)


def test_normalize_scales():
    stats = _stats()
    x = _data(1)
    z = normalize(x, stats, "zscore")
    np.testing.assert_allclose(z[:, :4].mean(axis=0), 0.0, atol=1e-5)
    np.testing.assert_allclose(z[:, :4].std(axis=0), 1.0, atol=1e-4)
    ends = normalize(np.stack([stats.q01, stats.q99]), stats, "quantile")
    np.testing.assert_allclose(ends[:, :4], [[-1.0] * 4, [1.0] * 4], atol=1e-4)
    assert np.abs(normalize(x * 100, stats, "quantile", clip=2.0)).max() <= 2.0
    assert np.abs(normalize(x * 100, stats, "quantile")).max() <= QUANTILE_CLIP  # default
    assert np.abs(normalize(x * 100, stats, "quantile", clip=None)).max() > 10
    assert np.abs(normalize(x * 100, stats, "zscore")).max() > 10  # z-scores never clipped
    # Unnormalising never clips: values past the quantiles map back past them.
    assert (unnormalize(np.full((1, 5), 3.0), stats, "quantile")[0, :4] > stats.q99[:4]).all()


def test_normalize_errors():
    stats = _stats()
    with pytest.raises(ValueError, match="mode"):
        normalize(np.zeros((2, 5)), stats, "minmax")
    with pytest.raises(ValueError, match="4 dims but the stats have 5"):
        normalize(np.zeros((2, 4)), stats, "zscore")


def test_json_round_trip_and_layout_checks():
    rng = np.random.default_rng(0)
    stats = StreamingStats(EGODEX48.dim)
    stats.update(rng.normal(size=(500, EGODEX48.dim)))
    norm = stats.finalize(EGODEX48)
    blob = json.loads(json.dumps(norm.to_json_dict()))
    assert blob["layout"] == "egodex48" and blob["dim"] == 48 and len(blob["q99"]) == 48
    back = NormStats.from_json_dict(blob, layout="egodex48")
    for name in ("mean", "std", "q01", "q99"):
        np.testing.assert_array_equal(getattr(back, name), getattr(norm, name))
        assert getattr(back, name).dtype == np.float32
    assert back.layout == "egodex48"

    with pytest.raises(ValueError, match="computed for layout 'egodex48', not 'g1_36'"):
        NormStats.from_json_dict(blob, layout=G1_36)
    unbound = dict(blob, layout="")
    with pytest.raises(ValueError, match="48 dims but layout 'g1_36' has 36"):
        NormStats.from_json_dict(unbound, layout="g1_36")
    with pytest.raises(ValueError, match="expected dim=48"):
        NormStats.from_json_dict(dict(blob, mean=blob["mean"][:-1]))
    nan_blob = dict(blob, std=[float("nan")] + blob["std"][1:])
    with pytest.raises(ValueError, match="NaN"):
        NormStats.from_json_dict(nan_blob)
    with pytest.raises(ValueError, match="has 36"):
        NormStats(norm.mean, norm.std, norm.q01, norm.q99, layout="g1_36")
