"""On real zenoh: a flood is fused or reported batch by batch, acknowledged vehicles and an
honest sender get through it, and a globe-long line does not freeze its tile."""

from __future__ import annotations

import dataclasses
import threading
import time

import msgpack
import numpy as np
import pytest

from egcvmap_stream import codec
from egcvmap_stream.domain import ElementClass, MapElement
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.keyexpr import PREFIX, metrics_key, trips_key
from egcvmap_stream.planner import TileSubscriber
from egcvmap_stream.tiles import split_trip
from egcvmap_stream.transport.publishers import declare_reliable_publisher, wait_matching
from egcvmap_stream.transport.queries import URGENT, get_replies
from egcvmap_stream.vehicle import VehiclePublisher
from egcvmap_stream.worker.config import WorkerConfig
from egcvmap_stream.worker.service import TileWorker

from .conftest import all_accepted_once, fast_updater_config, row_of_tiles, synthetic_trip, wait_for

pytestmark = pytest.mark.integration


class Reports:
    """Error reports seen on every error key, by reason, with the trips they name."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.trips: dict[str, set[tuple[str | None, str | None]]] = {}
        self.counted = 0

    def on_sample(self, sample) -> None:  # type: ignore[no-untyped-def]
        report = codec.decode_error_report(sample.payload.to_bytes())
        with self.lock:
            self.trips.setdefault(report.reason, set()).add((report.vehicle_id, report.trip_id))
            self.counted += report.count

    def count(self) -> int:
        with self.lock:
            return sum(len(v) for v in self.trips.values())

    def payloads(self) -> int:
        """Payloads the reports stand for (a report of refusals counts them)."""
        with self.lock:
            return self.counted

    def of_vehicle(self, vehicle_id: str) -> set[tuple[str, str | None]]:
        with self.lock:
            return {(reason, trip) for reason, trips in self.trips.items()
                    for vehicle, trip in trips if vehicle == vehicle_id}


class Flood:
    """Unacknowledged batches put as fast as one session can, round-robin over ``tiles``,
    each a distinct trip, until stopped."""

    def __init__(self, session, tiles: list[str], vehicle: str = "flooder") -> None:  # type: ignore[no-untyped-def]
        self.base = [dataclasses.replace(b, vehicle_id=vehicle) for b in split_trip(synthetic_trip(tiles, 0))
                     if b.tile in tiles]
        self.publishers = {b.tile: declare_reliable_publisher(session, trips_key(b.tile)) for b in self.base}
        for publisher in self.publishers.values():
            assert wait_matching(publisher, 5.0)
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            b = self.base[self.sent % len(self.base)]
            payload = codec.encode_trip_batch(dataclasses.replace(b, trip_id=f"f{self.sent:09d}"))
            self.publishers[b.tile].put(payload)
            self.sent += 1

    def __enter__(self) -> Flood:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(10.0)
        for publisher in self.publishers.values():
            publisher.undeclare()


def test_every_batch_of_a_flood_is_accepted_or_reported_as_overloaded(client_session) -> None:
    tiles = row_of_tiles(4)
    base = [b for b in split_trip(synthetic_trip(tiles, 0)) if b.tile in tiles]
    payloads = [(trips_key(b.tile), codec.encode_trip_batch(dataclasses.replace(b, trip_id=f"f{i:04d}-{k}")))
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
                m.counter("accepted") + reports.payloads() == len(payloads)

        assert wait_for(settled, 60.0), (worker.metrics.counter("received"),
                                         worker.metrics.counter("accepted"), reports.payloads())
        overloaded = worker.metrics.counter("rejected.overloaded")
        assert overloaded > 0  # the flood did overflow the inbox
        assert reports.payloads() == overloaded  # each refusal counted in exactly one report
        assert set(reports.trips) == {"overloaded"}
        for sub in subs:
            sub.undeclare()
        for pub in publishers.values():
            pub.undeclare()


def test_acknowledged_batches_and_the_metrics_query_get_through_a_flood(client_session) -> None:
    flood_tiles, own = row_of_tiles(4), row_of_tiles(1, row_of_tiles(6)[-1])[0]
    acked = [dataclasses.replace(b, vehicle_id="acked", trip_id=f"a{i}")
             for i in range(8) for b in split_trip(synthetic_trip([own], i)) if b.tile == own]
    config = WorkerConfig("flood-ack", queue_capacity=16, metrics_interval_s=0.0)
    with TileWorker(client_session(), config, fast_updater_config(), ClassicalFuser()) as worker, \
            VehiclePublisher(client_session()) as vehicle, Flood(client_session(), flood_tiles) as flood:
        assert wait_for(lambda: worker.metrics.counter("rejected.overloaded") > 0, 30.0)
        # generous timeouts for a loaded machine: what this tests is that the answer is an
        # acceptance (before the ingest lane every try was refused "overloaded"), not its speed
        acks = [vehicle.publish_batch_acked(b, retries=3, timeout_s=15.0) for b in acked]
        started = time.monotonic()
        answer = get_replies(client_session(), metrics_key("flood-ack"), 15.0, priority=URGENT)
        metrics_s = time.monotonic() - started
        refused_meanwhile = worker.metrics.counter("rejected.overloaded")
        sent_meanwhile = flood.sent
    assert all_accepted_once(acks) and len(acks) == len(acked), \
        [(a.status, a.reason, a.attempts) for a in acks]
    assert len(answer.replies) == 1, (answer.errors, metrics_s)
    assert msgpack.unpackb(answer.replies[0].payload)["worker_id"] == "flood-ack"
    assert refused_meanwhile > len(acked) and sent_meanwhile > refused_meanwhile  # it was a flood


def test_an_honest_sender_gets_its_share_beside_a_flooder(client_session) -> None:
    flooded, own = row_of_tiles(1)[0], row_of_tiles(1, row_of_tiles(6)[-1])[0]
    honest = [dataclasses.replace(b, vehicle_id="honest", trip_id=f"h{i}")
              for i in range(5) for b in split_trip(synthetic_trip([own], i)) if b.tile == own]
    reports = Reports()
    config = WorkerConfig("flood-fair", queue_capacity=16, metrics_interval_s=0.0)
    with TileWorker(client_session(), config, fast_updater_config(), ClassicalFuser()) as worker, \
            TileSubscriber(client_session(), tiles=[own]) as planner:
        observer = client_session()
        sub = observer.declare_subscriber(f"{PREFIX}/errors/**", reports.on_sample)
        sender = client_session()
        publisher = declare_reliable_publisher(sender, trips_key(own))
        assert wait_matching(publisher, 5.0)
        with Flood(client_session(), [flooded]):
            assert wait_for(lambda: worker.metrics.counter("rejected.overloaded") > 0, 30.0)
            for b in honest:  # slow: the next only once the last is in the tile's published window
                publisher.put(codec.encode_trip_batch(b))
                assert wait_for(lambda b=b: b.trip_id in getattr(planner.replica(own), "trip_ids", ()) or
                                bool(reports.of_vehicle("honest")), 30.0), b.trip_id
            refused = worker.metrics.counter("rejected.overloaded")
        assert reports.of_vehicle("honest") == set()
        assert refused > 0 and reports.of_vehicle("flooder")  # the flooder was refused meanwhile
        sub.undeclare()
        publisher.undeclare()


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
