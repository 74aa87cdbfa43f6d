"""One valid-looking batch must not freeze a tile: cut at admission, bounded fusion, quarantine."""

from __future__ import annotations

import dataclasses
import tracemalloc
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from road_trips import BEFORE, SECOND_NS, TILE, road_batch

from egcvmap_stream import codec
from egcvmap_stream.admission.cut import CUT_SLACK_M, cut_to_tile
from egcvmap_stream.domain import ElementClass, LocalTrip, MapElement, TileExtent, TripBatch
from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.fusion.clustering import cluster_elements
from egcvmap_stream.keyexpr import errors_key, trips_key
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.store import TileStore
from egcvmap_stream.testing import FakeClock
from egcvmap_stream.tiles import TileFrame
from egcvmap_stream.transport.subscribers import Received
from egcvmap_stream.updater import TriggerConfig, UpdaterConfig, WindowConfig
from egcvmap_stream.worker.config import WorkerConfig
from egcvmap_stream.worker.loop import WorkerLoop
from egcvmap_stream.worker.outbox import list_outbox

MARGIN_M = 5.0
CONFIG = UpdaterConfig(window=WindowConfig(max_trips=10, max_age_ns=10**18, max_future_skew_ns=10**18,
                                           margin_m=MARGIN_M),
                       triggers=TriggerConfig(debounce_ns=0, max_pending_trips=1))


def _antimeridian_batch(index: int) -> TripBatch:
    """An honest batch plus a lane divider from lon -179.9 to 179.9 through the tile."""
    honest = road_batch(TILE, BEFORE, index)
    lat = float(honest.elements[0].points[0, 1])
    line = MapElement(ElementClass.LANE_DIVIDER, np.array([[-179.9, lat], [179.9, lat]]))
    return dataclasses.replace(honest, trip_id=f"long-{index}", elements=(*honest.elements, line))


def _loop(clock: FakeClock, store: TileStore | None = None, fuser: object = None
          ) -> tuple[WorkerLoop, list[tuple[str, bytes, str]]]:
    outbox, sent = list_outbox()
    worker = WorkerConfig("poison-1", queue_capacity=100, metrics_interval_s=0)
    loop = WorkerLoop(worker, CONFIG, fuser or ClassicalFuser(), outbox, clock=clock, store=store,  # type: ignore[arg-type]
                      inline_fusion=True)
    return loop, sent


def _send(loop: WorkerLoop, clock: FakeClock, batch: TripBatch) -> None:
    clock.advance(SECOND_NS)
    assert loop.offer(Received(trips_key(TILE), codec.encode_trip_batch(batch), None, clock.now_ns()))
    loop.step()


def _versions(sent: Sequence[tuple[str, bytes, str]]) -> list[int]:
    return [codec.decode_tile_update(p).version for _, p, kind in sent if kind == MessageKind.TILE_UPDATE]


def test_lines_across_the_globe_are_cut_and_honest_batches_keep_producing_versions() -> None:
    clock = FakeClock(road_batch(TILE, BEFORE, 0).captured_at_ns)
    loop, sent = _loop(clock)
    for i in (20, 21):  # two trips agreeing on the long line: a cluster to fuse
        _send(loop, clock, _antimeridian_batch(i))
    for i in range(3):
        _send(loop, clock, road_batch(TILE, BEFORE, i))
    assert _versions(sent) == [1, 2, 3, 4, 5]
    assert loop.metrics.counter("fusion_failed") == 0
    half = TileFrame(TILE).context_bounds_m(MARGIN_M + CUT_SLACK_M)[2]
    update = codec.decode_tile_update(sent[-2][1])
    local = [TileFrame(TILE).to_local(e.points) for e in update.elements]
    assert max(float(np.abs(p).max()) for p in local) <= half + 1e-6


def test_after_a_restart_with_the_store_the_cut_trips_are_restored_and_versions_go_on(tmp_path: Path) -> None:
    clock = FakeClock(road_batch(TILE, BEFORE, 0).captured_at_ns)
    with TileStore.in_dir(tmp_path) as store:
        loop, sent = _loop(clock, store)
        for i in (20, 21):
            _send(loop, clock, _antimeridian_batch(i))
        loop.close()
        assert _versions(sent) == [1, 2]
    frame = TileFrame(TILE)
    with TileStore.in_dir(tmp_path) as store:
        stored = store.load_tile(TILE)
        assert stored is not None
        for trip in stored.trips:  # the admitted, cut form is what was stored
            batch = codec.decode_trip_batch(trip.payload)
            assert max(float(np.abs(frame.to_local(e.points)).max()) for e in batch.elements) < 40.0
        loop, sent = _loop(clock, store)
        assert loop.restore() == 1
        for i in range(3):
            _send(loop, clock, road_batch(TILE, BEFORE, i))
        loop.close()
        assert _versions(sent) == [3, 4, 5]


def test_a_cut_keeps_elements_inside_and_cuts_a_crossing_line_at_the_box_edges() -> None:
    frame = TileFrame(TILE)
    xmin, _, xmax, _ = frame.context_bounds_m(MARGIN_M + CUT_SLACK_M)
    honest = cut_to_tile(road_batch(TILE, BEFORE, 0), MARGIN_M)  # its lines run 34 m each way
    assert cut_to_tile(honest, MARGIN_M) is honest  # what was cut once is kept as it is
    lines = [frame.to_local(e.points) for e in honest.elements if e.cls is ElementClass.LANE_DIVIDER]
    assert [sorted((p[0, 0], p[-1, 0])) for p in lines] == [pytest.approx([xmin, xmax], abs=1e-6)] * 6
    cut = cut_to_tile(_antimeridian_batch(0), MARGIN_M)
    assert cut.elements[:-1] == honest.elements
    piece = frame.to_local(cut.elements[-1].points)
    assert len(piece) == 2
    assert sorted(piece[:, 0]) == pytest.approx([xmin, xmax], abs=1e-6)
    far = MapElement(ElementClass.STOP_LINE, np.array([[100.0, 10.0], [100.1, 10.0]]))
    with pytest.raises(InvalidMessage, match="no element inside") as caught:
        cut_to_tile(dataclasses.replace(honest, elements=(far,)), MARGIN_M)
    assert caught.value.reason == "outside_tile"


def test_a_cut_into_more_pieces_than_a_batch_holds_is_refused() -> None:
    frame = TileFrame(TILE)
    # Saw-teeth leaving and re-entering the box: 500 pieces each.
    x = np.linspace(-20.0, 20.0, 1000)
    y = np.where(np.arange(1000) % 2 == 0, 0.0, 1000.0)
    tooth = MapElement(ElementClass.LANE_DIVIDER, frame.to_lonlat(np.c_[x, y]))
    batch = dataclasses.replace(road_batch(TILE, BEFORE, 0), elements=(tooth, tooth))
    with pytest.raises(InvalidMessage, match="more than 500 pieces") as caught:
        cut_to_tile(batch, MARGIN_M)
    assert caught.value.reason == "outside_tile"


def _zigzag_trip(index: int, extent: TileExtent) -> LocalTrip:
    """A lane divider of 1000 points zigzagging across the whole tile (about 60 km long)."""
    h = extent.size_m / 2.0
    x = np.linspace(-h, h, 1000)
    y = np.where(np.arange(1000) % 2 == 0, -h, h) + 0.01 * index
    elements = tuple(MapElement(ElementClass.LANE_DIVIDER, np.c_[x, y + k * 0.1]) for k in range(3))
    return LocalTrip(f"v{index}", f"z{index}", index, elements)


def test_a_fusion_of_the_longest_lines_a_tile_can_hold_stays_within_fifty_mib() -> None:
    extent = TileFrame(TILE).extent(MARGIN_M)
    trips = [_zigzag_trip(i, extent) for i in range(4)]
    tracemalloc.start()
    try:
        clusters = cluster_elements(trips, extent)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert clusters and peak < 50 * 2**20, peak


class FailingWith:
    """The classical fuser, except that it runs out of memory on any window holding ``trip_id``
    (what an unbounded fusion did with a hostile element)."""

    def __init__(self, trip_id: str) -> None:
        self.inner = ClassicalFuser()
        self.trip_id = trip_id
        self.name, self.model_id = self.inner.name, self.inner.model_id

    def fuse(self, trips: Sequence[LocalTrip], extent: TileExtent) -> list[MapElement]:
        if any(t.trip_id == self.trip_id for t in trips):
            raise MemoryError("Unable to allocate 5.10 PiB")
        return self.inner.fuse(trips, extent)


def test_a_trip_the_fusion_fails_with_is_quarantined_reported_and_the_rest_is_fused() -> None:
    clock = FakeClock(road_batch(TILE, BEFORE, 0).captured_at_ns)
    loop, sent = _loop(clock, fuser=FailingWith("t0-1"))
    for i in range(4):
        _send(loop, clock, road_batch(TILE, BEFORE, i))
    updates = [codec.decode_tile_update(p) for _, p, kind in sent if kind == MessageKind.TILE_UPDATE]
    # The window without the poisoned trip is version 1's: nothing new to publish for it.
    assert [u.trip_ids for u in updates] == [("t0-0",), ("t0-0", "t0-2"), ("t0-0", "t0-2", "t0-3")]
    assert loop.tiles() == [TILE] and loop.metrics.counter("published") == 3
    reports = [codec.decode_error_report(p) for key, p, kind in sent if kind == MessageKind.ERROR_REPORT]
    assert [(r.reason, r.trip_id, r.key) for r in reports] == [("unfusable_trip", "t0-1", trips_key(TILE))]
    assert {key for key, _, kind in sent if kind == MessageKind.ERROR_REPORT} == {errors_key(TILE)}
    assert loop.metrics.counter("fusion_failed") == 1  # retried as it was once, then isolated
    # Resent, the quarantined trip is a duplicate: it is not fused again.
    _send(loop, clock, road_batch(TILE, BEFORE, 1))
    assert loop.metrics.counter("rejected.duplicate_trip") == 1
