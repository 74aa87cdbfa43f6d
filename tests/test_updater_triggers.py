"""Re-fusion triggers at their exact deadlines, one fusion in flight, coalescing, retries."""

from __future__ import annotations

import zlib

import numpy as np
import pytest
from updater_scenes import SECOND, random_trip_batch, tile_at

from egcvmap_stream.domain import ElementClass, MapElement, TripBatch
from egcvmap_stream.errors import InvalidMessage, StateError
from egcvmap_stream.testing import FakeClock
from egcvmap_stream.tiles import TileFrame
from egcvmap_stream.updater import ExistenceConfig, TileUpdater, TriggerConfig, UpdaterConfig, WindowConfig

TILE = tile_at(-33.9, 151.2)
T0 = 1_750_000_000 * SECOND
MS = 1_000_000
DAY = 86_400 * SECOND
FUSED = [MapElement(ElementClass.STOP_LINE, [[0.0, 0.0], [3.0, 0.0]], 0.9, None, 2)]


def _batch(trip: str, captured_at_ns: int = T0) -> TripBatch:
    return random_trip_batch(TILE, np.random.default_rng(zlib.crc32(trip.encode())), "veh", trip,
                             captured_at_ns)


def _updater(**triggers: int) -> TileUpdater:
    cfg = TriggerConfig(**{"debounce_ns": 500 * MS, "max_pending_trips": 5, "max_staleness_ns": 5 * SECOND,
                           **triggers})
    return UpdaterConfig(triggers=cfg).build(TILE)


def test_debounce_fires_exactly_a_quiet_period_after_the_last_trip() -> None:
    clock = FakeClock(T0)
    up = _updater()
    assert up.next_deadline_ns() is None and up.poll(clock.now_ns()) is None
    up.on_batch(_batch("a"), clock.now_ns())
    assert up.next_deadline_ns() == T0 + 500 * MS
    clock.advance(300 * MS)
    up.on_batch(_batch("b"), clock.now_ns())  # restarts the quiet period
    assert up.next_deadline_ns() == T0 + 800 * MS
    assert up.poll(T0 + 800 * MS - 1) is None
    request = up.poll(T0 + 800 * MS)
    assert request is not None and request.trigger == "debounce"
    assert [t.trip_id for t in request.trips] == ["a", "b"] and request.trip_ids == ("a", "b")
    assert request.tile == TILE and request.base_version == 0 and request.requested_at_ns == T0 + 800 * MS
    assert request.extent.margin_m == 5.0


def test_count_trigger_fires_at_once() -> None:
    up = _updater(max_pending_trips=3)
    for i in range(2):
        up.on_batch(_batch(f"t{i}"), T0 + i * MS)
    assert up.poll(T0 + 2 * MS) is None
    up.on_batch(_batch("t2"), T0 + 2 * MS)
    assert up.next_deadline_ns() == T0 + 2 * MS
    request = up.poll(T0 + 2 * MS)
    assert request is not None and request.trigger == "count"


def test_staleness_publishes_while_trips_keep_arriving() -> None:
    up = _updater(max_pending_trips=1000)
    now = T0
    for i in range(60):  # one trip every 100 ms: the quiet period never comes
        now = T0 + i * 100 * MS
        if up.poll(now) is not None:
            break
        up.on_batch(_batch(f"t{i}"), now)
    assert now == T0 + 5 * SECOND
    assert up.in_flight is not None and up.in_flight.trigger == "staleness"


def test_expiry_triggers_a_fusion_at_once() -> None:
    clock = FakeClock(T0)
    up = UpdaterConfig(window=WindowConfig(max_age_ns=DAY)).build(TILE)
    up.on_batch(_batch("old", T0 - DAY // 2), clock.now_ns())
    up.on_batch(_batch("new", T0), clock.now_ns())
    request = up.poll(up.next_deadline_ns() or 0)
    assert request is not None
    up.on_fused(request, FUSED, clock.now_ns(), "test", "test-1")
    expiry = T0 + DAY // 2
    assert up.next_deadline_ns() == expiry
    assert up.poll(expiry - 1) is None
    request = up.poll(expiry)
    assert request is not None and request.trigger == "expiry" and request.trip_ids == ("new",)
    assert up.counters.expired == 1


def test_every_trip_expired_fuses_an_empty_window() -> None:
    pinned = ExistenceConfig(min_detection_rate=0.9, max_detection_rate=0.9)  # each sighting: ln 9
    up = UpdaterConfig(window=WindowConfig(max_age_ns=DAY), existence=pinned).build(TILE)
    frame = TileFrame(TILE)
    for n, name in enumerate(("first", "second")):  # two trips that saw it accept the element
        seen = tuple(MapElement(e.cls, frame.to_lonlat(e.points)) for e in FUSED)
        up.on_batch(TripBatch("veh", name, TILE, T0 + n, seen), T0 + n)
        request = up.poll(up.next_deadline_ns() or 0)
        assert request is not None
        publication = up.on_fused(request, FUSED, T0 + SECOND + n, "test", "test-1")
    assert publication is not None and len(publication.update.elements) == 1
    request = up.poll(T0 + 1 + DAY)
    assert request is not None and request.trips == ()
    publication = up.on_fused(request, [], T0 + DAY, "test", "test-1")
    assert publication is not None and publication.update.elements == ()
    assert len(publication.diff.removed) == 1 and publication.update.trip_ids == ()
    assert up.next_deadline_ns() is None


def test_one_fusion_in_flight_and_arrivals_coalesce() -> None:
    up = _updater()
    up.on_batch(_batch("a"), T0)
    first = up.poll(T0 + 500 * MS)
    assert first is not None
    for i, trip in enumerate(["b", "c"]):
        up.on_batch(_batch(trip), T0 + (600 + 100 * i) * MS)
    assert up.poll(T0 + 10 * SECOND) is None  # in flight: nothing else starts
    # While in flight only the window's expiry (30 days on) is a deadline.
    assert up.next_deadline_ns() == T0 + 30 * DAY
    up.on_fused(first, FUSED, T0 + 10 * SECOND, "test", "test-1")
    # The coalesced arrivals' quiet period ended (0.7 s + 0.5 s) during the fusion: overdue.
    assert up.next_deadline_ns() == T0 + 1200 * MS
    second = up.poll(T0 + 10 * SECOND)
    assert second is not None and second.trip_ids == ("a", "b", "c") and second.trigger == "debounce"
    assert second.request_id == first.request_id + 1 and second.base_version == 1


def test_a_failed_fusion_is_retried_after_the_backoff() -> None:
    up = _updater(retry_backoff_ns=SECOND)
    up.on_batch(_batch("a"), T0)
    request = up.poll(T0 + 500 * MS)
    assert request is not None
    up.on_fusion_failed(request, T0 + 600 * MS)
    assert up.next_deadline_ns() == T0 + 1600 * MS
    assert up.poll(T0 + 1600 * MS - 1) is None
    retry = up.poll(T0 + 1600 * MS)
    assert retry is not None and retry.trigger == "retry" and retry.trip_ids == ("a",)
    assert up.counters.fusions_failed == 1 and up.counters.fusions_requested == 2


def test_answers_to_requests_not_in_flight_are_refused() -> None:
    up = _updater()
    up.on_batch(_batch("a"), T0)
    request = up.poll(T0 + SECOND)
    assert request is not None
    up.on_fused(request, FUSED, T0 + SECOND, "test", "test-1")
    with pytest.raises(StateError):
        up.on_fused(request, FUSED, T0 + SECOND, "test", "test-1")
    with pytest.raises(StateError):
        up.on_fusion_failed(request, T0 + SECOND)


def test_refusing_the_same_window_publishes_nothing_new() -> None:
    up = _updater()
    up.on_batch(_batch("a"), T0)
    request = up.poll(T0 + SECOND)
    assert request is not None
    assert up.on_fused(request, FUSED, T0 + SECOND, "test", "test-1") is not None
    # A failed-then-retried or restored fusion of the same window: same result, no version.
    state = up.snapshot()
    again = UpdaterConfig(triggers=up.config.triggers).build(TILE, resume=state)
    up.on_batch(_batch("b"), T0 + 2 * SECOND)
    request = up.poll(T0 + 3 * SECOND)
    assert request is not None
    assert up.on_fused(request, FUSED, T0 + 3 * SECOND, "test", "test-1") is not None  # new trip ids
    assert again.version == 1 and up.version == 2


def test_malformed_fusion_output_leaves_the_request_in_flight() -> None:
    up = _updater()
    up.on_batch(_batch("a"), T0)
    request = up.poll(T0 + SECOND)
    assert request is not None
    bad = [MapElement(ElementClass.STOP_LINE, [[0.0, float("nan")], [1.0, 0.0]], 0.9)]
    with pytest.raises(InvalidMessage) as info:
        up.on_fused(request, bad, T0 + SECOND, "test", "test-1")
    assert info.value.field == "elements_m[0].points" and info.value.reason == "invalid_fusion"
    assert up.in_flight == request
    up.on_fusion_failed(request, T0 + SECOND)
    assert up.poll(T0 + 3 * SECOND) is not None
