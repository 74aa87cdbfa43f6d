"""Vehicle -> worker -> planner over real zenoh on loopback, in one process."""

from __future__ import annotations

import pytest

from egcvmap_stream import codec
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.keyexpr import state_key
from egcvmap_stream.planner import TileChange, TileSubscriber
from egcvmap_stream.transport.queries import get_replies
from egcvmap_stream.updater.hashing import content_hash_of_update
from egcvmap_stream.vehicle import VehiclePublisher
from egcvmap_stream.worker.config import WorkerConfig
from egcvmap_stream.worker.service import TileWorker

from .conftest import fast_updater_config, row_of_tiles, synthetic_trip, wait_for

pytestmark = pytest.mark.integration


def _worker(session, worker_id: str = "w1", regions: tuple[str, ...] = ()) -> TileWorker:
    config = WorkerConfig(worker_id=worker_id, regions=regions, metrics_interval_s=0.0)
    return TileWorker(session, config, fast_updater_config(), ClassicalFuser())


def _latest_state(session, tile: str):
    result = get_replies(session, state_key(tile), timeout_s=5.0)
    updates = [codec.decode_tile_update(r.payload) for r in result.replies if r.kind == "tile_update"]
    assert len(updates) == 1, (result.errors, len(result.replies))
    return updates[0]


def _settled(worker: TileWorker, planner: TileSubscriber, tiles: list[str], trips: list[str]) -> bool:
    """Every tile's latest version fused the last trips and the planner holds that version."""
    for tile in tiles:
        version = worker.loop.history.latest_version(tile)
        replica = planner.replica(tile)
        if version is None or replica is None or replica.version != version:
            return False
        if not set(trips[-3:]) <= set(replica.trip_ids):
            return False
    return True


def test_vehicle_to_worker_to_planner(client_session) -> None:
    tiles = row_of_tiles(2)
    changes: list[TileChange] = []
    trips = []
    sent = 0
    with _worker(client_session()) as worker, \
            TileSubscriber(client_session(), tiles=tiles, on_change=changes.append) as planner, \
            VehiclePublisher(client_session()) as vehicle:
        for i in range(14):
            trip = synthetic_trip(tiles, i)
            batches = vehicle.publish_trip(trip)
            assert {b.tile for b in batches} >= set(tiles)
            sent += len(batches)
            trips.append(trip.trip_id)
        assert wait_for(lambda: _settled(worker, planner, tiles, trips), 30.0), planner.versions()
        assert wait_for(lambda: worker.metrics.counter("accepted") == sent, 10.0)
        assert worker.metrics.rejected_total() == 0
        checker = client_session()
        for tile in tiles:
            latest = _latest_state(checker, tile)
            replica = planner.replica(tile)
            assert replica is not None
            assert replica.version == latest.version
            assert replica.content_hash == latest.content_hash == content_hash_of_update(replica)
            assert [e.element_id for e in replica.elements] == [e.element_id for e in latest.elements]
            assert all(a.same_as(b) for a, b in zip(replica.elements, latest.elements, strict=True))
            assert len(latest.trip_ids) == 10
            assert len(latest.elements) >= 4  # three dividers and a crosswalk
        assert planner.hash_mismatches == 0
        assert planner.applied_diffs > 0
    for tile in tiles:
        versions = [c.version for c in changes if c.tile == tile]
        assert versions == sorted(set(versions)), versions
        assert all(c.version > c.previous_version for c in changes if c.tile == tile)


def test_late_planner_converges_and_paused_planner_resyncs(client_session) -> None:
    tiles = row_of_tiles(1)
    tile = tiles[0]
    trips: list[str] = []
    with _worker(client_session()) as worker, VehiclePublisher(client_session()) as vehicle, \
            TileSubscriber(client_session(), tiles=tiles) as early:

        def send(indices: range) -> None:
            """One trip at a time, each fused into its own version."""
            for i in indices:
                published = worker.metrics.counter("published")
                trip = synthetic_trip(tiles, i, seed=1)
                vehicle.publish_trip(trip)
                trips.append(trip.trip_id)
                assert wait_for(lambda p=published: worker.metrics.counter("published") > p, 10.0)

        send(range(6))
        assert wait_for(lambda: _settled(worker, early, tiles, trips), 20.0)
        early.pause()
        before = early.replica(tile)
        assert before is not None
        send(range(6, 10))
        assert wait_for(lambda: (worker.loop.history.latest_version(tile) or 0) >= before.version + 2, 20.0)
        with TileSubscriber(client_session(), tiles=tiles) as late:
            assert late.wait_version(tile, worker.loop.history.latest_version(tile) or 0, 10.0)
            early.resume()
            send(range(10, 16))
            assert wait_for(lambda: _settled(worker, early, tiles, trips)
                            and _settled(worker, late, tiles, trips), 20.0)
            assert late.replica(tile) == early.replica(tile)
            assert late.hash_mismatches == early.hash_mismatches == 0
        assert early.missed_diffs > 0
        assert early.resyncs >= 1
