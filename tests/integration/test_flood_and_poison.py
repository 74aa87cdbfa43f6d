"""On real zenoh: a flood is fused or reported batch by batch, and a globe-long line does not
freeze its tile."""

from __future__ import annotations

import dataclasses
import threading

import numpy as np
import pytest

from egcvmap_stream import codec
from egcvmap_stream.domain import ElementClass, MapElement
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.keyexpr import PREFIX, trips_key
from egcvmap_stream.planner import TileSubscriber
from egcvmap_stream.tiles import split_trip
from egcvmap_stream.transport.publishers import declare_reliable_publisher, wait_matching
from egcvmap_stream.vehicle import VehiclePublisher
from egcvmap_stream.worker.config import WorkerConfig
from egcvmap_stream.worker.service import TileWorker

from .conftest import fast_updater_config, row_of_tiles, synthetic_trip, wait_for

pytestmark = pytest.mark.integration


class Reports:
    """Error reports seen on every error key, by reason, with the trips they name."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.trips: dict[str, set[tuple[str | None, str | None]]] = {}

    def on_sample(self, sample) -> None:  # type: ignore[no-untyped-def]
        report = codec.decode_error_report(sample.payload.to_bytes())
        with self.lock:
            self.trips.setdefault(report.reason, set()).add((report.vehicle_id, report.trip_id))

    def count(self) -> int:
        with self.lock:
            return sum(len(v) for v in self.trips.values())


def test_every_batch_of_a_flood_is_accepted_or_reported_as_overloaded(client_session) -> None:
    tiles = row_of_tiles(4)
    base = [b for b in split_trip(synthetic_trip(tiles, 0)) if b.tile in tiles]
    payloads = [(trips_key(b.tile), codec.encode_trip_batch(dataclasses.replace(b, trip_id=f"f{i}-{k}")))
                for i in range(150) for k, b in enumerate(base)]
    reports = Reports()
    config = WorkerConfig("flood-1", queue_capacity=20, metrics_interval_s=0.0)
    with TileWorker(client_session(), config, fast_updater_config(), ClassicalFuser()) as worker:
        observer = client_session()
        subs = [observer.declare_subscriber(f"{PREFIX}/errors/**", reports.on_sample)]
        sender = client_session()
        publishers = {}
        for tile in tiles:
            publishers[trips_key(tile)] = declare_reliable_publisher(sender, trips_key(tile))
            assert wait_matching(publishers[trips_key(tile)], 5.0)
        for key, payload in payloads:  # as fast as one sender can: far beyond the loop's pace
            publishers[key].put(payload)

        def settled() -> bool:
            m = worker.metrics
            return m.counter("received") == len(payloads) and \
                m.counter("accepted") + reports.count() == len(payloads)

        assert wait_for(settled, 60.0), (worker.metrics.counter("received"),
                                         worker.metrics.counter("accepted"), reports.count())
        overloaded = worker.metrics.counter("rejected.overloaded")
        assert overloaded > 0  # the flood did overflow the inbox
        assert len(reports.trips["overloaded"]) == overloaded
        assert set(reports.trips) == {"overloaded"}
        for sub in subs:
            sub.undeclare()
        for pub in publishers.values():
            pub.undeclare()


def test_a_globe_long_line_does_not_freeze_its_tile(client_session) -> None:
    tile = row_of_tiles(1)[0]
    honest = [next(b for b in split_trip(synthetic_trip([tile], i)) if b.tile == tile) for i in range(4)]
    lat = float(honest[0].elements[0].points[0, 1])
    line = MapElement(ElementClass.LANE_DIVIDER, np.array([[-179.9, lat], [179.9, lat]]))
    hostile = [dataclasses.replace(b, trip_id=f"long{i}", vehicle_id=f"evil{i}", elements=(*b.elements, line))
               for i, b in enumerate(honest[:2])]
    with TileWorker(client_session(), WorkerConfig("poison-live", metrics_interval_s=0.0),
                    fast_updater_config(), ClassicalFuser()) as worker, \
            VehiclePublisher(client_session()) as vehicle, \
            TileSubscriber(client_session(), tiles=[tile]) as planner:
        for b in hostile:
            assert vehicle.publish_batch_acked(b, timeout_s=10.0).delivered
        assert planner.wait_version(tile, 1, 20.0)
        for b in honest[2:]:
            assert vehicle.publish_batch_acked(b, timeout_s=10.0).delivered
        wanted = {b.trip_id for b in honest[2:]}
        assert wait_for(lambda: wanted <= set(getattr(planner.replica(tile), "trip_ids", ())), 20.0)
        assert worker.metrics.counter("fusion_failed") == 0
