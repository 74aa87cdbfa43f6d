"""Malformed and hostile payloads on trip keys: error reports, counted reasons, no crash."""

from __future__ import annotations

import logging
import threading

import msgpack
import numpy as np
import pytest

from egcvmap_stream import codec
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.keyexpr import PREFIX, trips_key
from egcvmap_stream.planner import TileSubscriber
from egcvmap_stream.protocol import MessageKind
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
        (trips_key(tile), msgpack.packb({"kind": MessageKind.TRIP_BATCH})),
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


def _rss_bytes() -> int:
    with open("/proc/self/statm", encoding="ascii") as f:
        return int(f.read().split()[1]) * 4096


@pytest.mark.slow
def test_a_fuzz_corpus_of_ten_thousand_payloads_is_answered_without_crash(client_session, caplog) -> None:
    """Random bytes, random msgpack and damaged valid batches: each accepted or reported, none crashes."""
    # Keep pytest from holding 10,000 warning records, which would dwarf the worker's own memory.
    caplog.set_level(logging.ERROR, logger="egcvmap_stream.worker.loop")
    (tile,) = row_of_tiles(1)
    good = codec.encode_trip_batch(next(b for b in split_trip(synthetic_trip([tile], 0, seed=5))
                                        if b.tile == tile))
    rng = np.random.default_rng(20261212)
    corpus: list[bytes] = []
    for k in range(10_000):
        form = k % 4
        if form == 0:  # random bytes of random length
            corpus.append(bytes(rng.integers(0, 256, int(rng.integers(0, 3000)), dtype=np.uint8)))
        elif form == 1:  # a truncated valid batch
            corpus.append(good[: int(rng.integers(0, len(good)))])
        elif form == 2:  # a valid batch with a few bytes flipped
            damaged = bytearray(good)
            for at in rng.integers(0, len(good), int(rng.integers(1, 6))):
                damaged[at] = int(rng.integers(0, 256))
            corpus.append(bytes(damaged))
        else:  # well-formed msgpack of the wrong shape
            junk = [[float(x)] for x in rng.normal(size=int(rng.integers(0, 20)))]
            corpus.append(msgpack.packb({"schema": "egcvmap.trip_batch/1", "tile": tile, "elements": junk,
                                         "vehicle_id": int(rng.integers(0, 9))}))
    reports = 0
    lock = threading.Lock()

    def on_report(_sample) -> None:
        nonlocal reports
        with lock:
            reports += 1

    with TileWorker(client_session(), WorkerConfig("fuzz-1", metrics_interval_s=0.0),
                    fast_updater_config(), ClassicalFuser()) as worker:
        observer = client_session()
        sub = observer.declare_subscriber(f"{PREFIX}/errors/**", on_report)
        attacker = client_session()
        pub = declare_reliable_publisher(attacker, trips_key(tile))
        assert wait_matching(pub, 5.0)
        rss_before = _rss_bytes()
        for start in range(0, len(corpus), 500):
            for payload in corpus[start:start + 500]:
                pub.put(payload)
            # Let the error reports keep pace, so none is only counted for lack of room.
            handled = start + len(corpus[start:start + 500])
            assert wait_for(lambda n=handled: worker.metrics.counter("accepted")
                            + worker.metrics.rejected_total() >= n, 30.0)
            assert wait_for(lambda: reports >= worker.metrics.rejected_total(), 30.0)
        rss_growth = _rss_bytes() - rss_before
        pub.undeclare()
        sub.undeclare()
        accepted = worker.metrics.counter("accepted")
        rejected = worker.metrics.rejected_total()
        assert accepted + rejected == len(corpus)
        assert worker.metrics.counter("rejected.internal_error") == 0
        assert reports == rejected
        assert rss_growth < 64 * 2**20, f"resident memory grew {rss_growth / 2**20:.0f} MiB"
