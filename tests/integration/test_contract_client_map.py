"""A client written from the contract alone (no coverage, no scores) gets the map the fuser sees.

Trips of a simulated multi-tile district (each trip covers part of each tile it crosses)
are sent as raw msgpack maps holding only the required fields, one trip at a time, over
real zenoh; the worker fuses each tile's window with the classical fuser. The final
published maps must score (``evaluation.evaluate``) within 1 mAP of the offline fusion of
exactly the trips of each tile's final window, and a planner's ``min_score`` filters what
it sees without touching the replica.
"""

from __future__ import annotations

import msgpack
import pytest

from egcvmap_stream.domain import LocalTrip, TripBatch
from egcvmap_stream.evaluation import EvalConfig, evaluate
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.keyexpr import trips_key
from egcvmap_stream.planner import TileSubscriber
from egcvmap_stream.sim import DistrictConfig, simulate_district
from egcvmap_stream.tiles import TileFrame, split_trip
from egcvmap_stream.updater import TriggerConfig, UpdaterConfig, WindowConfig
from egcvmap_stream.worker.config import WorkerConfig
from egcvmap_stream.worker.service import TileWorker

from .conftest import wait_for

pytestmark = pytest.mark.integration

CONFIG = UpdaterConfig(
    window=WindowConfig(max_age_ns=10**18, max_future_skew_ns=10**18),
    triggers=TriggerConfig(debounce_ns=20_000_000, max_pending_trips=1, max_staleness_ns=200_000_000),
)


def _contract_payload(batch: TripBatch) -> bytes:
    """The required fields only, as a client reading ``schemas/README.md`` would write them."""
    return msgpack.packb({
        "schema": "egcvmap.trip_batch/1",
        "vehicle_id": batch.vehicle_id,
        "trip_id": batch.trip_id,
        "tile": batch.tile,
        "captured_at_ns": batch.captured_at_ns,
        "elements": [{"cls": e.cls.value, "points": [[float(x), float(y)] for x, y in e.points]}
                     for e in batch.elements],
    }, use_bin_type=True)


def test_a_contract_only_client_gets_the_offline_fusion_of_its_window(client_session) -> None:
    district = simulate_district(7, DistrictConfig(tiles_x=3, tiles_y=1, n_trips=36, change_at_fraction=None))
    sent: dict[tuple[str, str], TripBatch] = {}
    seen_scores: list[float] = []
    with TileWorker(client_session(), WorkerConfig("contract-1", metrics_interval_s=0.0), CONFIG,
                    ClassicalFuser()) as worker, \
            TileSubscriber(client_session(), tiles=list(district.tiles), min_score=0.5,
                           on_change=lambda c: seen_scores.extend(e.score or 1 for e in c.added)) as planner:
        session = client_session()
        for trip in district.trips:
            for batch in split_trip(trip):
                if batch.tile not in district.tiles or not batch.elements:
                    continue
                accepted = worker.metrics.counter("accepted")
                session.put(trips_key(batch.tile), _contract_payload(batch))
                sent[(batch.tile, batch.trip_id)] = batch
                assert wait_for(lambda a=accepted: worker.metrics.counter("accepted") > a, 10.0)
        tiles = sorted({tile for tile, _ in sent})
        assert len(tiles) == 3

        def settled() -> bool:
            for tile in tiles:
                replica = planner.replica(tile)
                last = [t for (q, t) in sent if q == tile][-1]
                if replica is None or last not in replica.trip_ids:
                    return False
            return True

        assert wait_for(settled, 30.0), planner.versions()
        truths, published, offline = [], [], []
        fuser = ClassicalFuser()
        for tile in tiles:
            replica = planner.replica(tile)
            assert replica is not None
            frame = TileFrame(tile)
            window = [sent[(tile, t)] for t in replica.trip_ids]
            trips = [LocalTrip(b.vehicle_id, b.trip_id, b.captured_at_ns,
                               tuple(e.with_points(frame.to_local(e.points)) for e in b.elements))
                     for b in window]
            offline.append(list(fuser.fuse(trips, frame.extent(5.0))))
            published.append([e.with_points(frame.to_local(e.points)) for e in replica.elements])
            truths.append(list(district.ground_truth_tile(tile)))
            # The planner's cut: elements() filters by score, the replica stays what was published.
            assert all((e.score or 1.0) >= 0.5 for e in planner.elements(tile))
            assert len(planner.elements(tile)) <= len(replica.elements)
        config = EvalConfig.for_tiles([TileFrame(t).bounds_m for t in tiles])  # each truth cut to its tile
        published_map = evaluate(truths, published, config).mean_ap
        offline_map = evaluate(truths, offline, config).mean_ap
        assert offline_map > 30.0, offline_map  # a scene with a map worth keeping
        assert published_map >= offline_map - 1.0, (published_map, offline_map)
        assert seen_scores and min(seen_scores) >= 0.5
