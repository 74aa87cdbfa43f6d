"""Vehicle -> worker -> planner over real zenoh on loopback, in one process."""

from __future__ import annotations

import time

import pytest

from egcvmap_stream import codec
from egcvmap_stream.domain import TileDiff, TileUpdate
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.keyexpr import diff_key, state_key
from egcvmap_stream.planner import TileChange, TileSubscriber
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.tiles import tile_xy_to_quadkey
from egcvmap_stream.transport.publishers import declare_reliable_publisher, is_matching
from egcvmap_stream.transport.queries import declare_queryable, get_replies, reply
from egcvmap_stream.updater.diff import EMPTY_CONTENT_HASH
from egcvmap_stream.updater.hashing import content_hash_of_update
from egcvmap_stream.vehicle import VehiclePublisher
from egcvmap_stream.viewer.live import LiveSource
from egcvmap_stream.viewer.model import ViewModel
from egcvmap_stream.worker.config import WorkerConfig
from egcvmap_stream.worker.service import TileWorker

from .conftest import fast_updater_config, row_of_tiles, synthetic_trip, wait_for

pytestmark = pytest.mark.integration


def _worker(session, worker_id: str = "w1", regions: tuple[str, ...] = ()) -> TileWorker:
    config = WorkerConfig(worker_id=worker_id, regions=regions, metrics_interval_s=0.0)
    return TileWorker(session, config, fast_updater_config(), ClassicalFuser())


def _latest_state(session, tile: str):
    result = get_replies(session, state_key(tile), timeout_s=5.0)
    updates = [codec.decode_tile_update(r.payload) for r in result.replies
               if r.kind == MessageKind.TILE_UPDATE]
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


def _send_one_by_one(worker: TileWorker, vehicle: VehiclePublisher, tile: str, trips: list[str],
                     indices: range, seed: int) -> None:
    """One trip at a time, each fused into a version of ``tile`` of its own."""
    for i in indices:
        version = worker.loop.history.latest_version(tile) or 0
        trip = synthetic_trip([tile], i, seed=seed)
        vehicle.publish_trip(trip)
        trips.append(trip.trip_id)
        assert wait_for(lambda v=version: (worker.loop.history.latest_version(tile) or 0) > v, 10.0)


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
            _send_one_by_one(worker, vehicle, tile, trips, indices, seed=1)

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


def test_a_planner_that_missed_the_last_diffs_catches_up_without_another_one(client_session) -> None:
    """No later diff reveals the gap: the dropped diffs themselves make it resync."""
    tiles = row_of_tiles(1)
    tile = tiles[0]
    trips: list[str] = []
    with _worker(client_session()) as worker, VehiclePublisher(client_session()) as vehicle, \
            TileSubscriber(client_session(), tiles=tiles) as planner:
        _send_one_by_one(worker, vehicle, tile, trips, range(4), seed=2)
        assert wait_for(lambda: _settled(worker, planner, tiles, trips), 20.0)
        planner.pause()  # the last two versions' diffs are dropped
        _send_one_by_one(worker, vehicle, tile, trips, range(4, 6), seed=2)
        assert wait_for(lambda: planner.missed_diffs >= 2, 10.0), planner.missed_diffs
        planner.resume()  # and no trip follows
        assert wait_for(lambda: _settled(worker, planner, tiles, trips), 10.0), planner.versions()
        assert planner.replica(tile) == _latest_state(client_session(), tile)


def test_a_tile_first_seen_before_its_state_can_be_fetched_is_fetched_again(client_session) -> None:
    """A diff names version 2 of a tile nobody answers for yet; once its state is served, the
    planner takes it by itself (retrying every ``retry_s``), with no further diff."""
    tile = row_of_tiles(1)[0]
    update = TileUpdate(tile, 2, 1, 2, ("t",), "test", "test-1", EMPTY_CONTENT_HASH, ())
    diff = TileDiff(tile, 1, 2, 2, (), (), (), EMPTY_CONTENT_HASH, ("t",))
    server = client_session()
    with TileSubscriber(client_session(), tiles=[tile], query_timeout_s=0.5, retry_s=0.3) as planner:
        publisher = declare_reliable_publisher(server, diff_key(tile))
        try:
            assert wait_for(lambda: is_matching(publisher.matching_status), 10.0)
            publisher.put(codec.encode_tile_diff(diff), attachment=MessageKind.TILE_DIFF.encode())
            time.sleep(1.0)  # the diff arrived; its state query found no one
            assert planner.replica(tile) is None
            payload = codec.encode_tile_update(update)
            queryable = declare_queryable(server, state_key(tile),
                                          lambda q: reply(q, state_key(tile), payload,
                                                          MessageKind.TILE_UPDATE))
            try:
                assert planner.wait_version(tile, 2, 10.0), planner.versions()
            finally:
                queryable.undeclare()
        finally:
            publisher.undeclare()
    assert planner.replica(tile) == update


def test_two_workers_split_one_region_by_shard(client_session) -> None:
    """A busy region served by two workers, each a finer shard (quadkey prefix) of it: every
    batch reaches the one worker whose shard holds its tile, and a planner of the whole
    region sees both workers' tiles."""
    tiles = row_of_tiles(4, start=tile_xy_to_quadkey(278_912 + 4, 181_600))
    shards = (tiles[0][:18], tiles[2][:18])
    assert len({t[:12] for t in tiles}) == 1 and shards[0] != shards[1]
    assert [t[:18] for t in tiles] == [shards[0], shards[0], shards[1], shards[1]]
    sent: dict[str, int] = dict.fromkeys(tiles, 0)
    trips: list[str] = []
    view = ViewModel()
    with _worker(client_session(), "shard-a", (shards[0],)) as worker_a, \
            _worker(client_session(), "shard-b", (shards[1],)) as worker_b, \
            TileSubscriber(client_session(), region=tiles[0][:12]) as planner, \
            LiveSource(client_session(), view, regions=(shards[1],)), \
            LiveSource(client_session(), ViewModel(), regions=(shards[1], tiles[0][:12])) as whole, \
            VehiclePublisher(client_session()) as vehicle:
        for i in range(12):
            trip = synthetic_trip(tiles, i, seed=4)
            for batch in vehicle.publish_trip(trip):
                if batch.tile in sent:
                    sent[batch.tile] += 1
            trips.append(trip.trip_id)
        assert all(sent.values())
        for worker, mine in ((worker_a, tiles[:2]), (worker_b, tiles[2:])):
            expected = sum(sent[t] for t in mine)
            assert wait_for(lambda w=worker, n=expected: w.metrics.counter("accepted") == n, 20.0)
            assert worker.metrics.rejected_total() == 0  # no batch of the other shard reached it
            assert sorted(worker.loop.history.tiles()) == sorted(mine)
            assert wait_for(lambda w=worker, m=mine: _settled(w, planner, m, trips), 30.0), planner.versions()
        # a view of one shard replicates that shard's tiles only, at the planner's versions
        expected_view = {t: planner.versions()[t] for t in tiles[2:]}
        assert wait_for(lambda: view.versions() == expected_view, 20.0), view.versions()
        assert whole.regions() == [tiles[0][:12]]  # the shard inside the region is not replicated twice
