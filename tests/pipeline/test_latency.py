"""The latency simulator: ms -> control steps by hand, each distribution's draws, per-chunk
and per-episode tables, and episodes that keep their delays whatever their number."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psi0_jax.configs.base import ConfigError
from psi0_jax.pipeline.latency import (
    LatencyConfig,
    constant_latency,
    draw_delay_ms,
    draw_delay_steps,
    max_delay_steps,
    ms_to_steps,
    num_chunks,
)

DT_30HZ = 1.0 / 30.0


@pytest.mark.parametrize("delay_ms, replan_every, expected", [
    (0.0, 10, 0),
    (1.0, 10, 1),  # 1 ms late misses the step
    (33.0, 10, 1),
    (100.0 / 3.0, 10, 1),  # exactly one period
    (34.0, 10, 2),
    (66.0, 10, 2),
    (100.0, 10, 3),  # 3.0000000000000004 periods in floating point
    (160.0, 10, 5),  # 4.8
    (200.0, 10, 6),
    (300.0, 10, 9),
    (300.0, 5, 4),  # clipped to replan_every - 1
    (1e4, 10, 9),
    (50.0, 1, 0),  # one step per replan: nothing can be in flight
])
def test_ms_to_steps_by_hand(delay_ms, replan_every, expected):
    assert int(ms_to_steps(delay_ms, DT_30HZ, replan_every)) == expected


def test_ms_to_steps_at_50hz_and_vectorised():
    steps = ms_to_steps(jnp.array([0.0, 19.0, 20.0, 21.0, 30.0]), 0.02, 8)
    np.testing.assert_array_equal(np.asarray(steps), [0, 1, 1, 2, 2])
    assert steps.dtype == jnp.int32
    with pytest.raises(ConfigError, match="control_dt"):
        ms_to_steps(10.0, 0.0, 4)


def _keys(n, seed=0):
    return jax.random.split(jax.random.key(seed), n)


def test_constant_table():
    table = draw_delay_steps(_keys(3), constant_latency(100.0), 4, DT_30HZ, 10)
    np.testing.assert_array_equal(np.asarray(table), np.full((3, 4), 3))
    assert max_delay_steps(constant_latency(100.0), DT_30HZ, 10) == 3


def test_uniform_draws_stay_in_bounds_and_vary_per_chunk():
    config = LatencyConfig(distribution="uniform", low_ms=20.0, high_ms=180.0)
    ms = np.asarray(draw_delay_ms(jax.random.key(1), config, (20000,)))
    assert ms.min() >= 20.0 and ms.max() <= 180.0
    assert abs(ms.mean() - 100.0) < 2.0
    table = np.asarray(draw_delay_steps(_keys(64), config, 6, DT_30HZ, 10))
    assert table.shape == (64, 6) and table.min() >= 1 and table.max() <= 6
    assert (table != table[:, :1]).any()  # per chunk: not constant along an episode
    assert max_delay_steps(config, DT_30HZ, 10) == 6


def test_per_episode_draws_one_delay_per_episode():
    config = LatencyConfig(distribution="uniform", low_ms=0.0, high_ms=300.0, per="episode")
    table = np.asarray(draw_delay_steps(_keys(64), config, 5, DT_30HZ, 10))
    np.testing.assert_array_equal(table, np.broadcast_to(table[:, :1], table.shape))
    assert len(np.unique(table[:, 0])) > 3


def test_histogram_draws_follow_the_counts():
    """Bins [0, 30), [30, 60), [60, 120) ms with counts 1 : 0 : 3: the empty bin is never
    drawn, each draw lies in its bin, and the others come in ratio 1 : 3."""
    config = LatencyConfig(distribution="histogram", histogram_edges_ms=(0.0, 30.0, 60.0, 120.0),
                           histogram_counts=(1.0, 0.0, 3.0))
    ms = np.asarray(draw_delay_ms(jax.random.key(2), config, (40000,)))
    assert ms.min() >= 0.0 and ms.max() <= 120.0
    assert not ((ms >= 30.0) & (ms < 60.0)).any()
    np.testing.assert_allclose(np.mean(ms < 30.0), 0.25, atol=0.01)
    assert config.max_ms == 120.0
    # Trailing empty bins do not count towards the longest delay.
    trailing = LatencyConfig(distribution="histogram", histogram_edges_ms=(0.0, 50.0, 400.0),
                             histogram_counts=(2.0, 0.0))
    assert trailing.max_ms == 50.0 and max_delay_steps(trailing, DT_30HZ, 10) == 2


def test_an_episode_keeps_its_delays_whatever_the_number_of_episodes():
    config = LatencyConfig(distribution="uniform", low_ms=0.0, high_ms=300.0)
    keys = _keys(8, seed=3)
    few = np.asarray(draw_delay_steps(keys[:3], config, 4, DT_30HZ, 10))
    many = np.asarray(draw_delay_steps(keys, config, 4, DT_30HZ, 10))
    np.testing.assert_array_equal(few, many[:3])


def test_num_chunks():
    assert num_chunks(10, 4) == 3 and num_chunks(8, 4) == 2 and num_chunks(1, 10) == 1


@pytest.mark.parametrize("config, field", [
    (LatencyConfig(distribution="gaussian"), "latency.distribution"),
    (LatencyConfig(per="step"), "latency.per"),
    (LatencyConfig(constant_ms=-1.0), "latency.constant_ms"),
    (LatencyConfig(distribution="uniform", low_ms=5.0, high_ms=1.0), "latency.low_ms"),
    (LatencyConfig(distribution="histogram", histogram_edges_ms=(0.0, 1.0),
                   histogram_counts=(1.0, 2.0)), "latency.histogram_edges_ms"),
    (LatencyConfig(distribution="histogram", histogram_edges_ms=(0.0, 2.0, 1.0),
                   histogram_counts=(1.0, 2.0)), "latency.histogram_edges_ms"),
    (LatencyConfig(distribution="histogram", histogram_edges_ms=(0.0, 1.0),
                   histogram_counts=(0.0,)), "latency.histogram_counts"),
])
def test_bad_configs_name_the_field(config, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        config.validate()


def test_parse_latency():
    from psi0_jax.pipeline.latency import parse_latency

    assert parse_latency("constant:100") == constant_latency(100.0)
    uniform = parse_latency("uniform:50:200@episode")
    assert (uniform.distribution, uniform.low_ms, uniform.high_ms, uniform.per) == (
        "uniform", 50.0, 200.0, "episode")
    histogram = parse_latency("histogram:0,30,60:1,3")
    assert histogram.histogram_edges_ms == (0.0, 30.0, 60.0)
    assert histogram.histogram_counts == (1.0, 3.0)
    for bad in ("gauss:1", "uniform:1", "constant:x", "uniform:5:1", "constant:1@step"):
        with pytest.raises(ConfigError):
            parse_latency(bad)
