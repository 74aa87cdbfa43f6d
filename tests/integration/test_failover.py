"""Failover with real worker processes: on a shared state directory (SQLite, ``flock``) and across
machines on PostgreSQL (leases with fencing); refusing damaged state.

The PostgreSQL workers run in working directories of their own and share only the store
and the router (``worker_stores``); the fencing tests are in ``test_failover_leases``."""

from __future__ import annotations

import os
import queue
import signal
from pathlib import Path

import pytest

from egcvmap_stream import codec
from egcvmap_stream.keyexpr import WORKERS_ALL_KEY, state_key
from egcvmap_stream.planner import TileChange, TileSubscriber
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.store import STATE_FILE
from egcvmap_stream.tiles import region_of, split_trip
from egcvmap_stream.transport.queries import get_replies
from egcvmap_stream.vehicle import VehiclePublisher

from .conftest import accepted_once, row_of_tiles, synthetic_trip, wait_for
from .processes import Service
from .worker_stores import WorkerStore, stored_worker

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def _worker(endpoint: str, state_dir: Path, worker_id: str, *extra: str) -> Service:
    return Service(["worker", "--connect", endpoint, "--state-dir", str(state_dir), "--worker-id", worker_id,
                    "--fuser", "classical", "--window-trips", "6", "--debounce-ms", "20",
                    "--max-pending-trips", "1", "--metrics-interval", "0", *extra])


def _version(session, tile: str) -> int | None:
    result = get_replies(session, state_key(tile), timeout_s=2.0)
    updates = [codec.decode_tile_update(r.payload) for r in result.replies
               if r.kind == MessageKind.TILE_UPDATE]
    return updates[0].version if updates else None


def test_a_standby_takes_over_when_the_worker_dies_without_version_regression(
        router_endpoint: str, client_session, worker_store: WorkerStore) -> None:
    tile = row_of_tiles(1)[0]
    region = region_of(tile)
    batches = [next(b for b in split_trip(synthetic_trip([tile], i, seed=31)) if b.tile == tile)
               for i in range(8)]
    tokens: queue.Queue[tuple[str, str]] = queue.Queue()
    watcher = client_session()
    watcher.liveliness().declare_subscriber(
        WORKERS_ALL_KEY, lambda s: tokens.put((str(s.kind), str(s.key_expr).rsplit("/", 1)[-1])))
    changes: list[TileChange] = []
    acknowledged = []
    primary = stored_worker(worker_store, router_endpoint, "primary", region)
    standby = None
    try:
        primary.wait_line(r"egcvmap worker primary .* serving", 60.0)
        standby = stored_worker(worker_store, router_endpoint, "standby", region, "--standby")
        standby.wait_line(r"standby: waiting for the state", 60.0)
        checker = client_session()
        with TileSubscriber(client_session(), tiles=[tile], on_change=changes.append), \
                VehiclePublisher(client_session()) as vehicle:
            for i, batch in enumerate(batches):
                if i == 4:
                    os.kill(primary.proc.pid, signal.SIGKILL)
                    primary.proc.wait(timeout=30)
                ack = vehicle.publish_batch_acked(batch, retries=30, timeout_s=1.0)
                assert accepted_once(ack), (i, ack)
                acknowledged.append(batch.key)
                assert wait_for(lambda i=i: _version(checker, tile) == i + 1, 60.0), \
                    (i, _version(checker, tile), primary.lines[-5:])
            assert "standby" in standby.wait_line(r"egcvmap worker (standby) .* serving", 5.0).group(1)
            events = []
            while not tokens.empty():
                events.append(tokens.get())
            assert ("SampleKind.DELETE", "primary") in events
            assert ("SampleKind.PUT", "standby") in events
            assert wait_for(lambda: changes and changes[-1].version == len(batches), 30.0)
    finally:
        primary.stop()
        if standby is not None:
            standby.stop()
    versions = [c.version for c in changes]
    assert versions == sorted(set(versions)), versions  # the planner never went back
    assert all(c.version > c.previous_version for c in changes)
    with worker_store.open() as store:  # every acknowledged trip is remembered by the store
        stored = store.load_tile(tile)
    assert stored is not None and stored.version == len(batches)
    assert set(acknowledged) <= set(stored.seen)


def test_damaged_state_stops_the_worker_unless_reset(router_endpoint: str, tmp_path: Path) -> None:
    state_dir = tmp_path / "state"
    state_dir.mkdir()
    (state_dir / STATE_FILE).write_bytes(b"not a database" * 100)
    refused = _worker(router_endpoint, state_dir, "w1")
    assert refused.proc.wait(timeout=60) == 3
    refused.stop()
    assert any("refusing to start on damaged state" in line and "not a readable SQLite database" in line
               for line in refused.lines), refused.lines
    reset = _worker(router_endpoint, state_dir, "w1", "--reset-state")
    try:
        reset.wait_line(r"damaged state moved aside to .*state\.sqlite3\.corrupt-1", 60.0)
        reset.wait_line(r"egcvmap worker w1 .* serving", 60.0)
    finally:
        assert reset.stop() == 0
    assert (state_dir / f"{STATE_FILE}.corrupt-1").read_bytes().startswith(b"not a database")


def test_acknowledged_ingestion_survives_a_router_restart(tmp_path: Path) -> None:
    from egcvmap_stream.transport.session import SessionConfig, open_session

    from .processes import endpoint_from

    tile = row_of_tiles(1)[0]
    batches = [next(b for b in split_trip(synthetic_trip([tile], i, seed=41)) if b.tile == tile)
               for i in range(3)]
    router = Service(["router", "--listen", "tcp/127.0.0.1:0"])
    worker = None
    try:
        endpoint = endpoint_from(router.wait_line(r"listening on (.*)", 60.0))
        worker = _worker(endpoint, tmp_path / "state", "w1")
        worker.wait_line(r"egcvmap worker w1 .* serving", 60.0)
        with open_session(SessionConfig.client([endpoint])) as session, VehiclePublisher(session) as vehicle:
            assert accepted_once(vehicle.publish_batch_acked(batches[0], retries=10, timeout_s=1.0))
            os.kill(router.proc.pid, signal.SIGKILL)  # the link drops for worker and vehicle alike
            router.proc.wait(timeout=30)
            router = Service(["router", "--listen", endpoint])
            router.wait_line(r"listening on", 60.0)
            for batch in batches[1:]:  # both clients reconnect; retries cover the gap
                ack = vehicle.publish_batch_acked(batch, retries=30, timeout_s=1.0)
                assert accepted_once(ack), ack
            assert wait_for(lambda: _version(session, tile) == len(batches), 60.0)
    finally:
        if worker is not None:
            worker.stop()
        router.stop()
