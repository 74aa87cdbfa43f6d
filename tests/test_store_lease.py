"""Shard leases and fenced commits on a real PostgreSQL server (the scratch cluster)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import psycopg
import pytest
from store_writes import TileWindow

from egcvmap_stream.domain import TripKey
from egcvmap_stream.store.lease import LeaseHeld, LeaseLost, ShardLeases
from egcvmap_stream.store.postgres import PostgresTileStore

SHARD = "120210233"
TILE = SHARD + "0123012301"
T0 = 1_767_225_600 * 1_000_000_000


def _expire(dsn: str, shard: str) -> None:
    """What the server sees when a holder stops renewing: its row's time runs out."""
    with psycopg.connect(dsn, autocommit=True) as connection:
        connection.execute("UPDATE leases SET expires_at = '-infinity' WHERE shard = %s", (shard,))


def test_a_held_lease_is_refused_and_a_released_one_is_taken_at_a_newer_epoch(postgres_dsn: str) -> None:
    first = ShardLeases(postgres_dsn, [SHARD], "first", timeout_s=5.0)
    second = ShardLeases(postgres_dsn, [SHARD], "second", timeout_s=5.0)
    try:
        assert first.acquire(wait_s=0.0) == {SHARD: 1}
        assert first.valid() and first.renew()
        with pytest.raises(LeaseHeld, match=r"held by first/"):
            second.acquire(wait_s=0.3, poll_s=0.05)
        first.release()
        assert second.acquire(wait_s=0.0) == {SHARD: 2}
    finally:
        first.close()
        second.close()


@contextmanager
def _superseded(dsn: str) -> Iterator[tuple[ShardLeases, ShardLeases, PostgresTileStore, TileWindow]]:
    """``(old, new, stale, window)``: ``old`` held the shard at epoch 1 and stored trip "before"
    through ``stale``; its lease ran out and ``new`` holds epoch 2."""
    old = ShardLeases(dsn, [SHARD], "old", timeout_s=5.0)
    new = ShardLeases(dsn, [SHARD], "new", timeout_s=5.0)
    old.acquire(wait_s=0.0)
    stale = PostgresTileStore(dsn, shards=[SHARD], fence=old)
    try:
        window = TileWindow(TILE)
        window.add(stale, TripKey("v", "before", TILE), b"a", T0, T0)
        _expire(dsn, SHARD)
        assert new.acquire(wait_s=1.0, poll_s=0.05) == {SHARD: 2}
        yield old, new, stale, window
    finally:
        stale.close()
        old.close()
        new.close()


def test_a_commit_from_a_superseded_epoch_is_refused_and_writes_nothing(postgres_dsn: str) -> None:
    with _superseded(postgres_dsn) as (old, new, stale, window):
        with pytest.raises(LeaseLost, match="epoch 1 is superseded"):
            window.add(stale, TripKey("v", "after", TILE), b"b", T0, T0)
        assert old.lost.is_set() and not old.valid()
        with pytest.raises(LeaseLost):  # known lost: refused before reaching the server
            window.add(stale, TripKey("v", "later", TILE), b"c", T0, T0)
        with PostgresTileStore(postgres_dsn, shards=[SHARD], fence=new) as current:
            stored = current.load_tile(TILE)
            assert stored is not None and [t.key.trip_id for t in stored.trips] == ["before"]
            TileWindow.loaded(current, TILE).add(current, TripKey("v", "after", TILE), b"b", T0, T0)
            stored = current.load_tile(TILE)
            assert stored is not None and sorted(t.key.trip_id for t in stored.trips) == ["after", "before"]
        assert not old.renew()  # the renewal finds the newer epoch too


def test_a_superseded_commit_that_collides_with_its_successors_rows_reads_as_the_lost_lease(
        postgres_dsn: str) -> None:
    """Both holders took in the same trip (it reached both); the stale one's commit would break
    the trips table's key, and must be refused as superseded, not fail the store."""
    with _superseded(postgres_dsn) as (old, new, stale, window):
        with PostgresTileStore(postgres_dsn, shards=[SHARD], fence=new) as current:
            TileWindow.loaded(current, TILE).add(current, TripKey("v", "both", TILE), b"b", T0, T0)
        with pytest.raises(LeaseLost, match="epoch 1 is superseded"):
            window.add(stale, TripKey("v", "both", TILE), b"b", T0, T0)
        assert old.lost.is_set()


def test_a_lease_not_renewed_in_time_is_no_longer_valid_locally(postgres_dsn: str) -> None:
    now = [100.0]
    leases = ShardLeases(postgres_dsn, [SHARD], "paused", timeout_s=5.0, monotonic=lambda: now[0])
    try:
        leases.acquire(wait_s=0.0)
        assert leases.expiry_s == 4.0  # the timeout less the standby's fifth to take over
        now[0] += 3.9
        assert leases.valid()
        now[0] += 0.2  # a pause (SIGSTOP, GC) past the lease row's life: the local deadline has passed
        assert not leases.valid() and leases.lost.is_set()
        assert "not renewed within 4 s" in leases.lost_reason
    finally:
        leases.close()


def test_of_many_contenders_for_a_free_shard_exactly_one_wins(postgres_dsn: str) -> None:
    contenders = [ShardLeases(postgres_dsn, [SHARD], f"c{i}", timeout_s=5.0) for i in range(6)]
    start = threading.Barrier(len(contenders))
    won: list[str] = []

    def contend(leases: ShardLeases) -> None:
        start.wait()
        try:
            leases.acquire(wait_s=0.0)
            won.append(leases.holder)
        except LeaseHeld:
            pass

    threads = [threading.Thread(target=contend, args=(c,)) for c in contenders]
    try:
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=30)
        assert len(won) == 1
        with psycopg.connect(postgres_dsn) as connection:
            assert connection.execute("SELECT holder, epoch FROM leases").fetchall() == [(won[0], 1)]
    finally:
        for leases in contenders:
            leases.close()


def test_a_shard_overlapping_a_held_one_is_not_taken(postgres_dsn: str) -> None:
    region = ShardLeases(postgres_dsn, [SHARD], "region", timeout_s=5.0)
    inner = ShardLeases(postgres_dsn, [SHARD + "01"], "inner", timeout_s=5.0)
    everything = ShardLeases(postgres_dsn, [], "everything", timeout_s=5.0)
    disjoint = ShardLeases(postgres_dsn, ["120210232"], "disjoint", timeout_s=5.0)
    try:
        region.acquire(wait_s=0.0)
        with pytest.raises(LeaseHeld, match=rf"held by region/\w+ \(on the overlapping shard {SHARD}\)"):
            inner.acquire(wait_s=0.0)
        with pytest.raises(LeaseHeld, match="overlapping shard"):
            everything.acquire(wait_s=0.0)
        assert disjoint.acquire(wait_s=0.0) == {"120210232": 2}  # epochs count takes on every shard
        region.release()
        assert inner.acquire(wait_s=0.0) == {SHARD + "01": 3}
    finally:
        for leases in (region, inner, everything, disjoint):
            leases.close()


_HOLDER = """
import sys, threading
from egcvmap_stream.store.lease import ShardLeases
leases = ShardLeases(sys.argv[1], [sys.argv[2]], "child", timeout_s=60.0)
print(leases.acquire(wait_s=0.0)[sys.argv[2]], flush=True)
threading.Event().wait()
"""


@contextmanager
def _holder_process(dsn: str) -> Iterator[subprocess.Popen[str]]:
    """Another process holding ``SHARD`` with a 60 s lease; it prints its epoch once it holds it."""
    child = subprocess.Popen([sys.executable, "-c", _HOLDER, dsn, SHARD], stdout=subprocess.PIPE, text=True,
                             env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)))
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == "1"
        yield child
    finally:
        child.kill()
        child.wait(timeout=30)


def test_a_killed_holder_is_taken_over_at_once_not_after_its_lease(postgres_dsn: str) -> None:
    standby = ShardLeases(postgres_dsn, [SHARD], "standby", timeout_s=60.0)
    try:
        with _holder_process(postgres_dsn) as child:
            with pytest.raises(LeaseHeld, match="held by child/"):
                standby.acquire(wait_s=0.5, poll_s=0.05)
            child.kill()  # its kernel closes the lease connection: the server drops the holder's lock
            child.wait(timeout=30)
            # Well inside the dead holder's 60 s lease.
            assert standby.acquire(wait_s=20.0, poll_s=0.05) == {SHARD: 2}
    finally:
        standby.close()


def test_a_paused_holder_keeps_its_lease_until_it_runs_out(postgres_dsn: str) -> None:
    standby = ShardLeases(postgres_dsn, [SHARD], "standby", timeout_s=60.0)
    try:
        with _holder_process(postgres_dsn) as child:
            os.kill(child.pid, signal.SIGSTOP)  # silent, as a machine cut off: its connection stays open
            with pytest.raises(LeaseHeld, match="held by child/"):
                standby.acquire(wait_s=1.0, poll_s=0.05)
            _expire(postgres_dsn, SHARD)
            assert standby.acquire(wait_s=5.0, poll_s=0.05) == {SHARD: 2}
    finally:
        standby.close()
