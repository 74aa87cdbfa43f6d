"""Window admission: duplicates, stale, expired, future and outside-tile batches, eviction order."""

from __future__ import annotations

import zlib

import numpy as np
from updater_scenes import SECOND, random_trip_batch, tile_at, to_batch

from egcvmap_stream.domain import ElementClass, LocalTrip, MapElement, TripBatch, TripKey
from egcvmap_stream.tiles import TileFrame
from egcvmap_stream.updater import UpdaterConfig, WindowConfig

TILE = tile_at(48.1)
T0 = 1_700_000_000 * SECOND
DAY = 86_400 * SECOND


def _batch(trip: str, captured_at_ns: int, vehicle: str = "veh", tile: str = TILE) -> TripBatch:
    rng = np.random.default_rng(zlib.crc32(f"{vehicle}/{trip}".encode()))
    return random_trip_batch(tile, rng, vehicle, trip, captured_at_ns)



def test_window_keeps_the_most_recent_trips_in_capture_order() -> None:
    up = UpdaterConfig(window=WindowConfig(max_trips=3)).build(TILE)
    now = T0 + 100 * SECOND
    for i, captured in enumerate([50, 10, 30, 40]):
        outcome = up.on_batch(_batch(f"t{i}", T0 + captured * SECOND), now)
        assert outcome.accepted and outcome.status == "accepted"
    # t1 (captured 10 s) was the oldest when the fourth trip made the window overflow.
    assert [k.trip_id for k in up.window_keys] == ["t2", "t3", "t0"]
    assert up.counters.accepted == 4 and up.counters.evicted == 1


def test_equal_capture_times_order_by_vehicle_then_trip() -> None:
    up = UpdaterConfig(window=WindowConfig(max_trips=3)).build(TILE)
    for vehicle, trip in [("b", "1"), ("a", "2"), ("a", "1"), ("c", "0")]:
        up.on_batch(_batch(trip, T0, vehicle), T0)
    assert [(k.vehicle_id, k.trip_id) for k in up.window_keys] == [("a", "2"), ("b", "1"), ("c", "0")]


def test_duplicates_are_refused_in_the_window_and_after_eviction() -> None:
    up = UpdaterConfig(window=WindowConfig(max_trips=2, seen_capacity=3)).build(TILE)
    now = T0 + 100 * SECOND
    assert up.on_batch(_batch("a", T0 + 1), now).accepted
    again = up.on_batch(_batch("a", T0 + 1), now)
    assert (again.status, again.reason) == ("duplicate", "duplicate_trip")
    for i, trip in enumerate(["b", "c"]):
        up.on_batch(_batch(trip, T0 + 10 + i), now)
    assert TripKey("veh", "a", TILE) not in up.window_keys  # evicted...
    assert up.on_batch(_batch("a", T0 + 50), now).reason == "duplicate_trip"  # ...still a duplicate
    # The memory is bounded: after `seen_capacity` newer accepted keys, "a" is forgotten.
    up.on_batch(_batch("d", T0 + 20), now)
    assert up.on_batch(_batch("a", T0 + 50), now).accepted
    assert up.counters.duplicate_trip == 2


def test_same_trip_id_of_another_vehicle_is_not_a_duplicate() -> None:
    up = UpdaterConfig().build(TILE)
    assert up.on_batch(_batch("t", T0, "v1"), T0).accepted
    assert up.on_batch(_batch("t", T0, "v2"), T0).accepted


def test_stale_trips_older_than_a_full_window_are_ignored() -> None:
    up = UpdaterConfig(window=WindowConfig(max_trips=2)).build(TILE)
    now = T0 + 100 * SECOND
    assert up.on_batch(_batch("old", T0 + 5), now).accepted  # window not full: accepted
    up.on_batch(_batch("x", T0 + 10), now)
    up.on_batch(_batch("y", T0 + 20), now)
    outcome = up.on_batch(_batch("older", T0 + 9), now)
    assert (outcome.status, outcome.reason) == ("rejected", "stale_trip")
    assert up.on_batch(_batch("between", T0 + 15), now).accepted
    assert up.counters.stale_trip == 1


def test_trips_past_the_maximum_age_are_stale() -> None:
    up = UpdaterConfig(window=WindowConfig(max_age_ns=30 * DAY)).build(TILE)
    now = T0 + 30 * DAY
    assert up.on_batch(_batch("edge", T0), now).reason == "stale_trip"  # exactly max age: expired
    assert up.on_batch(_batch("young", T0 + 1), now).accepted


def test_future_trips_beyond_the_skew_tolerance_are_rejected() -> None:
    up = UpdaterConfig(window=WindowConfig(max_future_skew_ns=60 * SECOND)).build(TILE)
    assert up.on_batch(_batch("ok", T0 + 60 * SECOND), T0).accepted
    outcome = up.on_batch(_batch("ahead", T0 + 60 * SECOND + 1), T0)
    assert (outcome.status, outcome.reason) == ("rejected", "future_trip")
    assert up.counters.future_trip == 1


def _local_batch(points: list[list[float]], cls: ElementClass = ElementClass.LANE_DIVIDER) -> TripBatch:
    trip = LocalTrip("veh", "geo", T0, (MapElement(cls, points, 0.9),))
    return to_batch(TILE, trip)


def test_batches_entirely_outside_the_tile_and_margin_are_rejected() -> None:
    half = TileFrame(TILE).extent(5.0).size_m / 2
    far = half + 5.5
    up = UpdaterConfig().build(TILE)
    outcome = up.on_batch(_local_batch([[far, far], [far + 10, far]]), T0)
    assert (outcome.status, outcome.reason) == ("rejected", "outside_tile")
    # Inside the margin is fine; so is a segment crossing the tile with both ends outside.
    assert UpdaterConfig().build(TILE).on_batch(_local_batch([[half + 4, 0], [half + 9, 0]]), T0).accepted
    assert UpdaterConfig().build(TILE).on_batch(_local_batch([[-far, 0], [far, 0]]), T0).accepted
    ring = [[-far, -far], [far, -far], [far, far], [-far, far]]
    assert UpdaterConfig().build(TILE).on_batch(_local_batch(ring, ElementClass.CROSSWALK), T0).accepted
    # A batch without elements is an observation of an empty tile.
    empty = TripBatch("veh", "empty", TILE, T0, ())
    assert UpdaterConfig().build(TILE).on_batch(empty, T0).accepted
    assert up.counters.outside_tile == 1


def test_a_batch_for_another_tile_is_outside() -> None:
    other = tile_at(48.2)
    up = UpdaterConfig().build(TILE)
    outcome = up.on_batch(_batch("t", T0, tile=other), T0)
    assert outcome.reason == "outside_tile" and other in outcome.detail


def test_eviction_is_reported() -> None:
    up = UpdaterConfig(window=WindowConfig(max_trips=1)).build(TILE)
    up.on_batch(_batch("a", T0), T0)
    outcome = up.on_batch(_batch("b", T0 + 1), T0)
    assert outcome.evicted == (TripKey("veh", "a", TILE),)
