"""Malformed and hostile payloads on trip keys: error reports, counted reasons, no crash."""

from __future__ import annotations

import threading

import msgpack
import numpy as np
import pytest

from egcvmap_stream import codec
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


def test_bad_payloads_get_error_reports_and_the_worker_keeps_serving(client_session) -> None:
    tile, other = row_of_tiles(2)
    good = next(b for b in split_trip(synthetic_trip([tile], 0, seed=3)) if b.tile == tile)
    good_payload = codec.encode_trip_batch(good)
    nan_form = msgpack.unpackb(good_payload)
    nan_form["trip_id"] = "nan"
    nan_form["elements"][0]["points"] = [[float("nan"), 48.1]] * 3
    injected = msgpack.unpackb(good_payload)
    injected["vehicle_id"] = "veh/../*"
    rng = np.random.default_rng(7)
    hostile: list[tuple[str, bytes]] = [
        (trips_key(tile), b""),
        (trips_key(tile), b"\xc1\xc1\xc1"),
        (trips_key(tile), msgpack.packb([1, 2, 3])),
        (trips_key(tile), msgpack.packb({"kind": "trip_batch"})),
        (trips_key(tile), msgpack.packb({"vehicle_id": "x" * 10_000, "tile": tile})),
        (trips_key(tile), good_payload[: len(good_payload) // 2]),
        (trips_key(other), good_payload),  # payload names another tile than its key
        (f"{PREFIX}/trips/{tile[:12]}/not-a-tile", good_payload),
        (trips_key(tile), bytes(rng.integers(0, 256, 2000, dtype=np.uint8))),
        (trips_key(tile), msgpack.packb(nan_form)),
        (trips_key(tile), msgpack.packb(injected)),
    ]
    reports = []
    lock = threading.Lock()

    def on_report(sample) -> None:
        with lock:
            reports.append((str(sample.key_expr), codec.decode_error_report(sample.payload.to_bytes())))

    with TileWorker(client_session(), WorkerConfig("hostile-1", metrics_interval_s=0.0),
                    fast_updater_config(), ClassicalFuser()) as worker:
        observer = client_session()
        subs = [observer.declare_subscriber(f"{PREFIX}/errors/**", on_report),
                observer.declare_subscriber(f"{PREFIX}/workers/*/errors", on_report)]
        attacker = client_session()
        for key, payload in hostile:
            pub = declare_reliable_publisher(attacker, key)
            assert wait_matching(pub, 5.0)
            pub.put(payload)
            pub.undeclare()
        # The same good trip twice: accepted once, then a duplicate.
        with VehiclePublisher(client_session()) as vehicle, \
                TileSubscriber(client_session(), tiles=[tile]) as planner:
            vehicle.publish_batch(good)
            vehicle.publish_batch(good)
            assert wait_for(lambda: len(reports) >= len(hostile) + 1, 20.0), [r[1].reason for r in reports]
            assert planner.wait_version(tile, 1, 20.0)
        for sub in subs:
            sub.undeclare()
        assert worker.metrics.counter("accepted") == 1
        assert worker.metrics.rejected_total() == len(hostile) + 1
        assert worker.metrics.counter("rejected.internal_error") == 0
    reasons = [r.reason for _, r in reports]
    assert "duplicate_trip" in reasons
    assert "wrong_tile" in reasons
    assert "invalid_key" in reasons
    for key, report in reports:
        assert report.detail
        if report.key.endswith("not-a-tile"):
            assert key == f"{PREFIX}/workers/hostile-1/errors"
        else:
            assert key.startswith(f"{PREFIX}/errors/")
