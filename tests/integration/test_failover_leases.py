"""Shard leases across worker processes on PostgreSQL: a paused holder is fenced, one standby wins.

Each worker runs in its own working directory and shares only the store (the scratch
server) and the router with the others. Planners' view is checked on the raw update
stream: every version once, in order, none from a worker that lost its lease.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import psycopg
import pytest

from egcvmap_stream import codec
from egcvmap_stream.keyexpr import metrics_key, update_key
from egcvmap_stream.services import ChildService
from egcvmap_stream.tiles import region_of, split_trip
from egcvmap_stream.transport.queries import get_replies
from egcvmap_stream.vehicle import VehiclePublisher

from .conftest import accepted_once, row_of_tiles, synthetic_trip, wait_for
from .worker_stores import TEST_LEASE_TIMEOUT_S, WorkerStore, stored_worker

pytestmark = [pytest.mark.integration, pytest.mark.slow]


@pytest.fixture
def pg_store(postgres_server, tmp_path: Path) -> WorkerStore:
    return WorkerStore("postgresql", tmp_path / "store", postgres_server.create_database())


class UpdateLog:
    """Every ``tile_update`` put on a tile's update key, as received (no planner filtering)."""

    def __init__(self, session, tile: str) -> None:
        self.versions: list[int] = []
        self.epochs: list[int | None] = []
        self._lock = threading.Lock()
        self._subscriber = session.declare_subscriber(update_key(tile), self._on_sample)

    def _on_sample(self, sample) -> None:
        update = codec.decode_tile_update(sample.payload.to_bytes())
        with self._lock:
            self.versions.append(update.version)
            self.epochs.append(update.lease_epoch)

    def snapshot(self) -> list[int]:
        with self._lock:
            return list(self.versions)


def _holder(dsn: str, shard: str) -> tuple[str, int]:
    with psycopg.connect(dsn) as connection:
        row = connection.execute("SELECT holder, epoch FROM leases WHERE shard = %s", (shard,)).fetchone()
    assert row is not None
    return str(row[0]), int(row[1])


def _batches(tile: str, n: int, seed: int) -> list:
    return [next(b for b in split_trip(synthetic_trip([tile], i, seed=seed)) if b.tile == tile)
            for i in range(n)]


def test_a_holder_paused_past_its_lease_publishes_and_commits_nothing_after_the_takeover(
        router_endpoint: str, client_session, pg_store: WorkerStore) -> None:
    tile = row_of_tiles(1)[0]
    region = region_of(tile)
    batches = _batches(tile, 7, seed=51)
    updates = UpdateLog(client_session(), tile)
    holder = stored_worker(pg_store, router_endpoint, "holder", region)
    standby: ChildService | None = None
    try:
        holder.wait_line(r"egcvmap worker holder .* serving", 60.0)
        standby = stored_worker(pg_store, router_endpoint, "standby", region, "--standby")
        standby.wait_line(r"standby: waiting for the state", 60.0)
        vehicle_session = client_session()
        with VehiclePublisher(vehicle_session) as vehicle:
            for i, batch in enumerate(batches[:3]):
                assert accepted_once(vehicle.publish_batch_acked(batch, retries=10, timeout_s=2.0))
                assert wait_for(lambda i=i: i + 1 in updates.snapshot(), 60.0), updates.snapshot()
            os.kill(holder.proc.pid, signal.SIGSTOP)
            paused_at = time.monotonic()
            standby.wait_line(r"egcvmap worker standby .* serving", 60.0)
            takeover_s = time.monotonic() - paused_at
            # The standby answers this session once it has declared its inputs (it prints
            # "serving" after them), so the router knows its trips subscriber by then.
            assert wait_for(lambda: bool(get_replies(vehicle_session, metrics_key("standby"), 1.0).replies),
                            30.0)
            # Unacknowledged puts reach both processes: the paused holder finds this one in its
            # socket when it wakes, and tries to take it in and fuse it.
            vehicle.publish_batch(batches[3])
            assert wait_for(lambda: 4 in updates.snapshot(), 60.0), updates.snapshot()
            for batch in batches[4:6]:
                ack = vehicle.publish_batch_acked(batch, retries=10, timeout_s=2.0)
                assert accepted_once(ack), ack
            os.kill(holder.proc.pid, signal.SIGCONT)
            # It notices, says so in one line, and waits for the shard again as a standby.
            holder.wait_line(r"lost the lease: .*; stopped serving, waiting for it again as a standby", 60.0)
            holder.wait_line(r"egcvmap worker holder standby: waiting for the state", 60.0)
            assert holder.proc.poll() is None
            ack = vehicle.publish_batch_acked(batches[6], retries=10, timeout_s=2.0)
            assert accepted_once(ack), ack
            assert wait_for(lambda: 7 in updates.snapshot(), 60.0), updates.snapshot()
    finally:
        if holder.proc.poll() is None:
            os.kill(holder.proc.pid, signal.SIGCONT)
        holder.stop()
        if standby is not None:
            standby.stop()
    assert sum("lost the lease" in line for line in holder.lines) == 1, holder.lines[-10:]
    assert not any("Traceback" in line for line in holder.lines), holder.lines
    assert updates.snapshot() == list(range(1, 8))  # one sequence: nothing repeated, nothing stale
    assert updates.epochs == [1, 1, 1, 2, 2, 2, 2]  # each version carries its holder's lease epoch
    assert _holder(pg_store.dsn, region)[1] == 2
    print(f"takeover after SIGSTOP: {takeover_s:.2f} s (lease timeout {TEST_LEASE_TIMEOUT_S} s)")
    with pg_store.open() as store:
        stored = store.load_tile(tile)
    assert stored is not None and stored.version == 7
    assert {b.key for b in batches} <= set(stored.seen)


def test_of_two_standbys_exactly_one_takes_over_and_the_other_takes_over_from_it(
        router_endpoint: str, client_session, pg_store: WorkerStore) -> None:
    tile = row_of_tiles(1)[0]
    region = region_of(tile)
    batches = _batches(tile, 3, seed=61)
    updates = UpdateLog(client_session(), tile)
    workers = {"holder": stored_worker(pg_store, router_endpoint, "holder", region)}
    try:
        workers["holder"].wait_line(r"egcvmap worker holder .* serving", 60.0)
        for name in ("standby-a", "standby-b"):
            workers[name] = stored_worker(pg_store, router_endpoint, name, region, "--standby")
            workers[name].wait_line(r"standby: waiting for the state", 60.0)
        with VehiclePublisher(client_session()) as vehicle:
            assert accepted_once(vehicle.publish_batch_acked(batches[0], retries=10, timeout_s=2.0))
            assert wait_for(lambda: 1 in updates.snapshot(), 60.0)

            def serving() -> list[str]:
                return [name for name in ("standby-a", "standby-b")
                        if any(f"egcvmap worker {name} (" in line and "serving" in line
                               for line in workers[name].lines)]

            os.kill(workers["holder"].proc.pid, signal.SIGKILL)
            workers["holder"].proc.wait(timeout=30)
            assert wait_for(lambda: serving(), 60.0)
            # The other keeps waiting: still not serving several lease timeouts later.
            assert not wait_for(lambda: len(serving()) > 1, 4 * TEST_LEASE_TIMEOUT_S)
            (winner,) = serving()
            loser = "standby-b" if winner == "standby-a" else "standby-a"
            holder, epoch = _holder(pg_store.dsn, region)
            assert holder.startswith(f"{winner}/") and epoch == 2
            assert accepted_once(vehicle.publish_batch_acked(batches[1], retries=30, timeout_s=1.0))
            assert wait_for(lambda: 2 in updates.snapshot(), 60.0)
            os.kill(workers[winner].proc.pid, signal.SIGKILL)
            workers[winner].proc.wait(timeout=30)
            workers[loser].wait_line(rf"egcvmap worker {loser} .* serving", 60.0)
            assert accepted_once(vehicle.publish_batch_acked(batches[2], retries=30, timeout_s=1.0))
            assert wait_for(lambda: 3 in updates.snapshot(), 60.0)
            assert _holder(pg_store.dsn, region)[0].startswith(f"{loser}/")
    finally:
        for worker in workers.values():
            worker.stop()
    assert updates.snapshot() == [1, 2, 3]


def test_a_worker_stopped_cleanly_hands_its_lease_over_at_once(
        router_endpoint: str, pg_store: WorkerStore) -> None:
    region = region_of(row_of_tiles(1)[0])
    holder = stored_worker(pg_store, router_endpoint, "holder", region, "--lease-timeout", "60")
    standby = None
    try:
        holder.wait_line(r"egcvmap worker holder .* serving", 60.0)
        standby = stored_worker(pg_store, router_endpoint, "standby", region, "--standby",
                                "--lease-timeout", "60")
        standby.wait_line(r"standby: waiting for the state", 60.0)
        assert holder.stop() == 0  # releases its lease: no need to wait out the 60 s
        standby.wait_line(r"egcvmap worker standby .* serving", 30.0)
    finally:
        holder.stop()
        if standby is not None:
            standby.stop()


def test_bad_store_options_and_a_held_shard_are_refused_in_one_line(pg_store: WorkerStore) -> None:
    from egcvmap_stream.store.lease import ShardLeases

    region = region_of(row_of_tiles(1)[0])
    held = ShardLeases(pg_store.dsn, [region], "other-machine", timeout_s=30.0)
    held.acquire(wait_s=0.0)
    cases = [
        (["--store", "mysql://db/tiles"], 2, "--store must be a postgresql:// connection URI"),
        (["--store", pg_store.dsn, "--state-dir", "elsewhere"], 2, "--store replaces --state-dir"),
        (["--store", pg_store.dsn, "--lease-timeout", "0"], 2, "--lease-timeout must be > 0"),
        (["--store", "postgresql://worker:s3cret@127.0.0.1:1/tiles"], 3, "cannot connect to the state store"),
        (["--store", pg_store.dsn, "--region", region, "--lease-timeout", "0.5"], 3,
         f"shard {region} is held by other-machine/"),
    ]
    try:
        for args, code, message in cases:
            child = ChildService(["worker", "--listen", "tcp/127.0.0.1:0", "--worker-id", "refused", *args])
            assert child.proc.wait(timeout=120) == code, (args, child.lines)
            child.stop()
            assert any(message in line for line in child.lines), (args, child.lines)
            assert not any("Traceback" in line or "s3cret" in line for line in child.lines), child.lines
    finally:
        held.close()
