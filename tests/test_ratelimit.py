"""The per-vehicle, per-tile rate limiter: bursts, sustained rate, bounded memory, replayability."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from egcvmap_stream.ratelimit import HOUR_NS, RateLimitConfig, RateLimiter

TILE = "1202032332303131012"
OTHER_TILE = "1202032332303131013"


def test_burst_then_refused_until_a_token_refills() -> None:
    limiter = RateLimitConfig(max_trips_per_tile_per_hour_per_vehicle=6, burst=3).build()
    t0 = 10 * HOUR_NS
    assert [limiter.allow("v1", TILE, t0) for _ in range(4)] == [True, True, True, False]
    interval = HOUR_NS // 6
    assert limiter.wait_ns("v1", TILE, t0) == interval
    assert not limiter.allow("v1", TILE, t0 + interval - 1)
    assert limiter.allow("v1", TILE, t0 + interval)
    assert (limiter.allowed, limiter.limited) == (4, 2)


def test_keys_are_independent_per_vehicle_and_tile() -> None:
    limiter = RateLimiter(RateLimitConfig(max_trips_per_tile_per_hour_per_vehicle=1, burst=1))
    assert limiter.allow("v1", TILE, 0)
    assert not limiter.allow("v1", TILE, 0)
    assert limiter.allow("v2", TILE, 0)
    assert limiter.allow("v1", OTHER_TILE, 0)


def test_sustained_rate_over_a_day_is_the_configured_rate() -> None:
    limiter = RateLimitConfig(max_trips_per_tile_per_hour_per_vehicle=12, burst=4).build()
    step = HOUR_NS // 120  # a vehicle trying ten times faster than allowed
    admitted = sum(limiter.allow("v", TILE, i * step) for i in range(24 * 120))
    assert 24 * 12 <= admitted <= 24 * 12 + 4


def test_idle_keys_are_forgotten_and_memory_is_bounded() -> None:
    limiter = RateLimitConfig(max_trips_per_tile_per_hour_per_vehicle=60, burst=2, max_keys=100).build()
    for i in range(1000):
        limiter.allow(f"v{i}", TILE, 0)
        assert len(limiter) <= 100
    assert limiter.forgotten_active == 900
    # An hour later every bucket is full again: all keys are idle and swept.
    limiter.allow("late", TILE, HOUR_NS)
    assert len(limiter) == 1


def test_a_clock_stepping_back_grants_nothing_extra() -> None:
    limiter = RateLimitConfig(max_trips_per_tile_per_hour_per_vehicle=1, burst=1).build()
    assert limiter.allow("v", TILE, HOUR_NS)
    assert not limiter.allow("v", TILE, HOUR_NS // 2)
    assert not limiter.allow("v", TILE, HOUR_NS + HOUR_NS // 2)
    assert limiter.allow("v", TILE, 2 * HOUR_NS)


@pytest.mark.parametrize("kwargs", [
    {"max_trips_per_tile_per_hour_per_vehicle": 0}, {"burst": 0}, {"max_keys": 0},
])
def test_invalid_configs_are_refused(kwargs: dict[str, int]) -> None:
    with pytest.raises(ValueError):
        RateLimitConfig(**kwargs)


@given(st.lists(st.tuples(st.sampled_from(["a", "b", "c"]), st.integers(0, 10 * HOUR_NS)), max_size=200),
       st.integers(1, 50), st.integers(1, 5))
def test_never_more_than_burst_plus_rate_in_any_span(events: list[tuple[str, int]], rate: int,
                                                     burst: int) -> None:
    limiter = RateLimitConfig(max_trips_per_tile_per_hour_per_vehicle=rate, burst=burst).build()
    admitted: dict[str, list[int]] = {}
    for vehicle, now in sorted(events, key=lambda e: e[1]):
        if limiter.allow(vehicle, TILE, now):
            admitted.setdefault(vehicle, []).append(now)
    interval = limiter.config.interval_ns
    for times in admitted.values():
        for i, start in enumerate(times):
            # In [start, start + k * interval) at most burst + k batches are admitted.
            for k in (0, 1, 3):
                inside = sum(1 for t in times[i:] if t < start + k * interval + 1)
                assert inside <= burst + k


def test_same_inputs_same_decisions() -> None:
    events = [(f"v{i % 5}", i * 7_000_000_000) for i in range(500)]
    runs = []
    for _ in range(2):
        limiter = RateLimitConfig(max_trips_per_tile_per_hour_per_vehicle=30, burst=3).build()
        runs.append([limiter.allow(v, TILE, t) for v, t in events])
    assert runs[0] == runs[1]
