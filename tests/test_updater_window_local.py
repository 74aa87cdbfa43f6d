"""The window's tile-local trips, made in one pass over the batches, against a batch-by-batch,
element-by-element reference; the one-pass admission box test against the element-wise one;
the remembered keys' order and bound."""

from __future__ import annotations

import dataclasses
import zlib

import numpy as np
import pytest
from updater_scenes import SECOND, tile_at

from egcvmap_stream.domain import Condition, ElementClass, LocalTrip, MapElement, TripBatch, TripKey
from egcvmap_stream.tiles import TileFrame
from egcvmap_stream.updater import TriggerConfig, UpdaterConfig, WindowConfig
from egcvmap_stream.updater.window import _LOCAL_TRIP_SETTERS, TripWindow, converted, local_trips

TILE = tile_at(48.1)
FRAME = TileFrame(TILE)
T0 = 1_700_000_000 * SECOND
HALF = FRAME.extent(5.0).size_m / 2


def _random_batch(rng: np.random.Generator, trip_id: str, captured_at_ns: int) -> TripBatch:
    """A batch in WGS84 with every kind of element and field: rings, scores and none, ids,
    support, a coverage ring or none; points inside, across or outside the tile."""
    elements = []
    for _ in range(int(rng.integers(0, 6))):
        cls = ElementClass(rng.choice([c.value for c in ElementClass]))
        points_m = rng.uniform(-2 * HALF, 2 * HALF, (int(rng.integers(cls.min_points, 9)), 2))
        score = None if rng.random() < 0.3 else float(rng.random())
        element_id = None if rng.random() < 0.5 else f"e{int(rng.integers(1000))}"
        support = None if rng.random() < 0.5 else int(rng.integers(1, 9))
        elements.append(MapElement(cls, FRAME.to_lonlat(points_m), score, element_id, support))
    coverage = None if rng.random() < 0.4 else FRAME.to_lonlat(rng.uniform(-HALF, HALF, (5, 2)))
    return TripBatch(f"veh{int(rng.integers(3))}", trip_id, TILE, captured_at_ns, tuple(elements),
                     Condition.RAIN, coverage)


def _reference(batch: TripBatch) -> LocalTrip:
    """The batch converted element by element (the conversion is point by point)."""
    local = FRAME.frame
    elements = tuple(MapElement(e.cls, local.to_local(e.points), e.score, e.element_id, e.support)
                     for e in batch.elements)
    coverage = None if batch.coverage is None else local.to_local(batch.coverage)
    return LocalTrip(batch.vehicle_id, batch.trip_id, batch.captured_at_ns, elements, batch.condition,
                     coverage)


def _same_trip(a: LocalTrip, b: LocalTrip) -> bool:
    coverage_same = (a.coverage_m is None) == (b.coverage_m is None) and (
        a.coverage_m is None or bool(np.array_equal(a.coverage_m, b.coverage_m)))
    return (
        (a.vehicle_id, a.trip_id, a.captured_at_ns, a.condition)
        == (b.vehicle_id, b.trip_id, b.captured_at_ns, b.condition)
        and len(a.elements) == len(b.elements)
        and all(x.same_as(y) for x, y in zip(a.elements, b.elements, strict=True))
        and coverage_same
    )


def test_the_fast_local_trip_constructor_sets_every_field() -> None:
    assert tuple(f.name for f in dataclasses.fields(LocalTrip)) == tuple(
        s.__self__.__name__ for s in _LOCAL_TRIP_SETTERS)  # type: ignore[attr-defined]


@pytest.mark.parametrize("seed", range(20))
def test_local_trips_of_a_window_equal_each_batch_converted_element_by_element(seed: int) -> None:
    rng = np.random.default_rng(seed)
    batches = [_random_batch(rng, f"t{k}", T0 + k) for k in range(int(rng.integers(0, 8)))]
    made = local_trips(batches, FRAME.frame)
    assert len(made) == len(batches)
    for trip, batch in zip(made, batches, strict=True):
        assert _same_trip(trip, _reference(batch))
        arrays = [e.points for e in trip.elements] + ([] if trip.coverage_m is None else [trip.coverage_m])
        for points in arrays:  # read-only (N, 2) float64, as every MapElement's points
            assert points.dtype == np.float64 and points.ndim == 2 and points.shape[1] == 2
            assert not points.flags.writeable
            with pytest.raises(ValueError):
                points[0, 0] = 0.0


def test_a_fusion_request_carries_the_window_in_local_metres_oldest_first() -> None:
    rng = np.random.default_rng(7)
    up = UpdaterConfig(window=WindowConfig(max_trips=4), triggers=TriggerConfig(debounce_ns=0)).build(TILE)
    offered = [dataclasses.replace(_random_batch(rng, f"t{k}", T0 + (9 - k) * SECOND),
                                   elements=(MapElement(ElementClass.STOP_LINE, FRAME.to_lonlat(
                                       np.array([[0.0, k], [3.0, k]]))),)) for k in range(6)]
    for batch in offered:
        assert up.on_batch(batch, T0 + 20 * SECOND).accepted or batch.trip_id in ("t4", "t5")
    request = up.poll(T0 + 20 * SECOND)
    assert request is not None
    kept = sorted(offered[:4], key=lambda b: b.captured_at_ns)
    assert [t.trip_id for t in request.trips] == [b.trip_id for b in kept] == list(request.trip_ids)
    assert all(_same_trip(t, _reference(b)) for t, b in zip(request.trips, kept, strict=True))


def _touches_reference(window: TripWindow, batch: TripBatch) -> bool:
    """The admission test element by element: any element touching the tile and its margin."""
    local = FRAME.frame
    return any(window._touches(e, local.to_local(e.points)) for e in batch.elements)


def _random_touch_batch(seed: int) -> TripBatch:
    rng = np.random.default_rng(seed)
    elements = []
    for _ in range(int(rng.integers(1, 5))):
        cls = ElementClass(rng.choice([c.value for c in ElementClass]))
        scale = float(rng.choice([0.5, 1.5, 3.0])) * HALF  # inside, around or far outside the box
        points_m = rng.uniform(-scale, scale, (int(rng.integers(cls.min_points, 6)), 2))
        if rng.random() < 0.5:
            points_m += rng.choice([-1, 1], 2) * 2.5 * HALF  # moved off the tile
        if rng.random() < 0.15:
            points_m[0, 0] = np.nan  # a non-finite vertex never touches
        elements.append(MapElement(cls, FRAME.to_lonlat(points_m)))
    return TripBatch("veh", f"t{seed}", TILE, T0, tuple(elements))


def test_the_one_pass_admission_box_agrees_with_the_element_wise_test() -> None:
    window = TripWindow(WindowConfig(), FRAME)
    outcomes = []
    for seed in range(60):
        batch = _random_touch_batch(seed)
        expected = _touches_reference(window, batch)
        assert window._touches_any(batch.elements, converted((batch,), FRAME.frame)) == expected, seed
        outcomes.append(expected)
    assert 10 < sum(outcomes) < 50  # batches that touch the tile and batches that miss it


def test_a_non_finite_vertex_of_another_element_does_not_hide_a_touching_one() -> None:
    window = TripWindow(WindowConfig(), FRAME)
    inside = MapElement(ElementClass.LANE_DIVIDER, FRAME.to_lonlat(np.array([[0.0, 0.0], [5.0, 0.0]])))
    broken = MapElement(ElementClass.LANE_DIVIDER, FRAME.to_lonlat(np.array([[np.nan, 0.0], [5.0, 1.0]])))
    both = TripBatch("veh", "t", TILE, T0, (broken, inside))
    assert window._touches_any(both.elements, converted((both,), FRAME.frame))
    alone = TripBatch("veh", "t", TILE, T0, (broken,))
    assert not window._touches_any(alone.elements, converted((alone,), FRAME.frame))


def _key_batch(trip: str, captured_at_ns: int) -> TripBatch:
    rng = np.random.default_rng(zlib.crc32(trip.encode()))
    points = FRAME.to_lonlat(rng.uniform(-HALF / 2, HALF / 2, (3, 2)))
    # the tile string made anew, as a decoder makes it for every batch
    element = MapElement(ElementClass.LANE_DIVIDER, points)
    return TripBatch("veh", trip, "".join(TILE), captured_at_ns, (element,))


def test_remembered_keys_keep_their_order_and_bound_and_share_the_tile_string() -> None:
    window = TripWindow(WindowConfig(max_trips=2, seen_capacity=3), FRAME)
    for k, trip in enumerate(["a", "b", "c", "d"]):
        assert window.offer(_key_batch(trip, T0 + k), T0).reason is None
    assert window.seen_keys == tuple(TripKey("veh", t, TILE) for t in ["b", "c", "d"])
    assert all(k.tile is FRAME.quadkey for k in window.seen_keys)
    assert window.offer(_key_batch("a", T0 + 4), T0).reason is None  # forgotten: taken again
    assert window.offer(_key_batch("b", T0 + 5), T0).reason is None
    assert window.offer(_key_batch("d", T0 + 6), T0).reason == "duplicate_trip"
    assert [k.trip_id for k in window.seen_keys] == ["d", "a", "b"]


def test_a_restored_list_that_repeats_a_key_remembers_it_as_the_newest() -> None:
    window = TripWindow(WindowConfig(max_trips=2, seen_capacity=3), FRAME)
    keys = [TripKey("veh", t, TILE) for t in ["a", "b", "a", "c", "d"]]
    window.restore((), keys)
    assert [k.trip_id for k in window.seen_keys] == ["a", "c", "d"]


def test_a_restored_window_holds_the_same_local_trips_as_one_that_took_its_batches_one_by_one() -> None:
    rng = np.random.default_rng(11)
    batches = [dataclasses.replace(_random_batch(rng, f"t{k}", T0 + (k * 7919) % 13), elements=(
        MapElement(ElementClass.LANE_DIVIDER, FRAME.to_lonlat(np.array([[0.0, k], [4.0, k], [8.0, k]]))),
        *_random_batch(rng, "x", T0).elements)) for k in range(8)]
    offered = TripWindow(WindowConfig(max_trips=8), FRAME)
    for batch in batches:
        assert offered.offer(batch, T0).reason is None
    restored = TripWindow(WindowConfig(max_trips=8), FRAME)
    restored.restore(batches, ())
    ordered = sorted(batches, key=lambda b: (b.captured_at_ns, b.vehicle_id, b.trip_id))
    assert [t.trip_id for t in restored.local_trips] == [b.trip_id for b in ordered]
    for window in (offered, restored):
        assert all(_same_trip(t, _reference(b)) for t, b in zip(window.local_trips, ordered, strict=True))


def _bits(points: np.ndarray | None) -> bytes | None:
    return None if points is None else np.ascontiguousarray(points).tobytes()


def _same_batch(a: TripBatch, b: TripBatch) -> bool:
    """Field for field, every point bit for bit."""
    return (
        (a.vehicle_id, a.trip_id, a.tile, a.captured_at_ns, a.condition, a.sent_at_ns)
        == (b.vehicle_id, b.trip_id, b.tile, b.captured_at_ns, b.condition, b.sent_at_ns)
        and [(e.cls, e.score, e.element_id, e.support, _bits(e.points)) for e in a.elements]
        == [(e.cls, e.score, e.element_id, e.support, _bits(e.points)) for e in b.elements]
        and _bits(a.coverage) == _bits(b.coverage)
    )


@pytest.mark.parametrize("seed", range(10))
def test_the_snapshot_gives_back_every_batch_as_offered_bit_for_bit(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    inside = MapElement(ElementClass.STOP_LINE, FRAME.to_lonlat(np.array([[0.0, 1.0], [3.0, 1.0]])))
    count = int(rng.integers(1, 9))
    offered = [dataclasses.replace(_random_batch(rng, f"t{k}", T0 + k), sent_at_ns=None if k % 3 else T0 + k)
               for k in range(count)]
    offered = [dataclasses.replace(b, elements=(*b.elements, inside)) for b in offered]
    offered[0] = dataclasses.replace(offered[0], elements=(MapElement(ElementClass.LANE_DIVIDER, np.array(
        [[121.5, -0.0], [121.5 + 1e-9, 31.2]])), inside))  # a signed zero kept as it came
    up = UpdaterConfig(window=WindowConfig(max_trips=8)).build(TILE)
    for batch in offered:
        assert up.on_batch(batch, T0).accepted
    snapshot = up.snapshot()
    assert len(snapshot.window) == len(offered)
    assert all(_same_batch(a, b) for a, b in zip(snapshot.window, offered, strict=True))
    assert snapshot.window_keys == tuple(b.key for b in offered) == tuple(b.key for b in snapshot.window)
    assert all(_same_batch(a, b) for a, b in zip(snapshot.window[1:], offered[1:], strict=True))
    # the window holds neither the offered batches nor their points
    for entry in up._window.entries:
        assert not any(np.shares_memory(entry.lonlat, e.points) for b in offered for e in b.elements)
    restored = UpdaterConfig(window=WindowConfig(max_trips=8)).build(TILE, resume=snapshot)
    again = restored.snapshot()
    assert all(_same_batch(a, b) for a, b in zip(again.window, offered, strict=True))
    assert [t.trip_id for t in restored.poll(T0 + 10 * SECOND).trips] == [b.trip_id for b in offered]  # type: ignore[union-attr]
