"""A worker connected as a client to a router that is restarted: once the sessions are back,
every update and diff it publishes is on its own tile's keys, and its tiles go on."""

from __future__ import annotations

import dataclasses
import threading

import pytest

from egcvmap_stream import codec
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.keyexpr import PREFIX, KeyKind, parse_tile_from_key
from egcvmap_stream.services import RouterProcess
from egcvmap_stream.tiles import split_trip
from egcvmap_stream.transport.session import SessionConfig, open_session
from egcvmap_stream.vehicle import VehiclePublisher
from egcvmap_stream.worker.config import WorkerConfig
from egcvmap_stream.worker.service import TileWorker

from .conftest import fast_updater_config, row_of_tiles, synthetic_trip, wait_for

pytestmark = pytest.mark.integration

#: Put by the worker's own session after the restart: once the observer hears it, the new
#: router routes that session's tile keys to the observer's subscription. Clients reconnect
#: on their own backoff, so without it the worker can publish before the observer is back.
PROBE_KEY = f"{PREFIX}/tiles/restart-probe"


class Versions:
    """Updates and diffs seen on the wire: per key's tile, the versions whose payload names it,
    and every one that names another tile."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.by_tile: dict[str, set[int]] = {}
        self.misplaced: list[tuple[str, str | None]] = []
        self.probed = threading.Event()

    def on_sample(self, sample) -> None:  # type: ignore[no-untyped-def]
        key = str(sample.key_expr)
        if key == PROBE_KEY:
            self.probed.set()
            return
        kind = KeyKind.UPDATE if key.endswith("/update") else KeyKind.DIFF
        tile = parse_tile_from_key(key, kind)
        payload = sample.payload.to_bytes()
        named = codec.peek_tile(payload)
        with self.lock:
            if named != tile:
                self.misplaced.append((key, named))
            elif kind is KeyKind.UPDATE:
                self.by_tile.setdefault(tile, set()).add(codec.decode_tile_update(payload).version)

    def latest(self, tile: str) -> int:
        with self.lock:
            return max(self.by_tile.get(tile, {0}))


def test_a_client_worker_publishes_on_its_own_tiles_keys_across_a_router_restart() -> None:
    tiles = row_of_tiles(4)
    batches = [dataclasses.replace(b, trip_id=f"r{i}") for i in range(6)
               for b in split_trip(synthetic_trip(tiles, i)) if b.tile in tiles]
    router = RouterProcess()
    endpoint = router.start()
    client = SessionConfig.client([endpoint], lease_ms=1000)
    sessions = [open_session(client) for _ in range(3)]
    versions = Versions()
    try:
        worker_session, vehicle_session, observer = sessions
        sub = observer.declare_subscriber(f"{PREFIX}/tiles/**", versions.on_sample)
        with TileWorker(worker_session, WorkerConfig("restarted", metrics_interval_s=0.0),
                        fast_updater_config(), ClassicalFuser()) as worker, \
                VehiclePublisher(vehicle_session) as vehicle:
            first, second = batches[: len(batches) // 2], batches[len(batches) // 2:]
            assert all(vehicle.publish_batch_acked(b, timeout_s=5.0).delivered for b in first)
            assert wait_for(lambda: all(versions.latest(t) >= 1 for t in tiles), 30.0)
            before = {t: versions.latest(t) for t in tiles}
            router.stop()
            router = RouterProcess(listen=endpoint)
            router.start()
            assert wait_for(lambda: worker_session.put(PROBE_KEY, b"") or versions.probed.is_set(),
                            30.0, interval_s=0.1), "the observer never heard the worker again"
            # Each send is retried until the worker, reconnected, answers it.
            acks = [vehicle.publish_batch_acked(b, retries=10, timeout_s=3.0) for b in second]
            assert all(a.delivered for a in acks), [(a.status, a.reason) for a in acks]
            assert wait_for(lambda: all(versions.latest(t) > before[t] for t in tiles), 30.0), \
                ({t: versions.latest(t) for t in tiles}, before)
            assert worker.metrics.counter("publish_failed") == 0 and not worker.dead.is_set()
        sub.undeclare()
        with versions.lock:
            assert versions.misplaced == []
    finally:
        for session in reversed(sessions):
            session.close()
        router.stop()
