"""The durable per-tile state of a worker, in SQLite (see ``store.database`` for opening).

Per tile it keeps:

* ``trips``: the window, one row per trip batch with the payload exactly as received
  (decoded again with the wire codec at restore, so the restored window is bit-exact),
  its key fields, ``captured_at_ns`` and ``received_at_ns``;
* ``seen``: the remembered accepted trip keys, with their age order, for idempotency
  across restarts: exactly the updater's (its ``WindowConfig.seen_capacity`` bounds them);
* ``publications``: the latest published version in tile-local metres (exact floats, so
  the restored content hash matches) and, when given, its wire ``tile_update`` payload;
* ``diffs``: the last ``max_diffs`` wire diffs leading to it, for ``state?since=`` resyncs;
* ``tiles``: the pending trigger state, the next fusion request id, the counters.

There is one write, ``save(tile, snapshot, now_ns)``: the stored tile becomes the
updater's snapshot. Every write is one transaction, committed (``synchronous=FULL``:
fsynced) before the method returns; ``transaction()`` groups several into one commit. A
transaction's rows are staged in memory and sent as their net effect before its commit
(``store.staged_writes``), and a save reads nothing: the store is the only writer of its
database (one worker per state directory), so it keeps each tile's stored window keys,
remembered keys and version as it wrote or first read them (forgotten on a rollback). Each commit
counts itself (``meta.commit_seq``) and is recorded in the high-water mark beside the
database before the method returns, so a later start can tell a database that lost
commits (``store.high_water``). Every row has a
checksum, verified for the whole database at open and for each row read, so damage is
reported as ``StateError`` instead of becoming a silently wrong map.

Versions are never reused: a worker saves a version here before it publishes it, and a
restored updater continues from the stored latest version.
"""

from __future__ import annotations

import contextlib
import logging
import operator
import sqlite3
import threading
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path

from egcvmap_stream.domain import TripKey
from egcvmap_stream.errors import StateError, StorageFull
from egcvmap_stream.store import database
from egcvmap_stream.store.records import encode_published, row_checksum
from egcvmap_stream.store.rows import RestoredTile, Row, StoredRows
from egcvmap_stream.store.staged_writes import StagedWrites
from egcvmap_stream.store.values import StoredTile, to_updater_state
from egcvmap_stream.updater.remembered import RememberedKeys
from egcvmap_stream.updater.state import PublishedState, UpdaterCounters, UpdaterState
from egcvmap_stream.updater.triggers import Pending

log = logging.getLogger(__name__)

#: SQLite's primary result code for a full disk.
_SQLITE_FULL = 13


class TileStore(StoredRows):
    """A worker's durable tile state. ``TileStore.open(path)``, or ``in_dir(state_dir)``.

    Thread-safe (one lock around the connection). Also a ``worker.hooks.TileStateStore``:
    ``load(tile)`` and ``save(tile, snapshot, now_ns)``.
    """

    def __init__(self, path: str | Path, reset: bool = False, max_diffs: int = 32,
                 lock_timeout_s: float = 0.0, full_check: bool = True, restorable: bool = False,
                 accept_rollback: bool = False) -> None:
        self._init_state(max_diffs, restorable)
        self.path = Path(path)
        opened = database.open_database(self.path, reset=reset, lock_timeout_s=lock_timeout_s,
                                        full_check=full_check, accept_rollback=accept_rollback)
        self._opened = opened
        self._db = opened.connection
        self.store_id = opened.store_id
        self.created = opened.created
        self.moved_aside = opened.moved_aside
        try:
            self.verify()
        except StateError as error:
            database.release(opened)
            if not reset:
                raise
            self.moved_aside = database.move_aside(self.path, error)
            opened = database.open_database(self.path, reset=False, lock_timeout_s=lock_timeout_s)
            self._opened, self._db = opened, opened.connection
            self.store_id, self.created = opened.store_id, True
        log.info("tile state %s (store %s): %d tiles", self.path, self.store_id, len(self.tiles()))

    def _init_state(self, max_diffs: int, restorable: bool) -> None:
        """The options and in-memory state of either store, before its database is opened."""
        if max_diffs < 0:
            raise ValueError("max_diffs must be >= 0")
        self.max_diffs = max_diffs
        self.restorable = restorable
        self._lock = threading.RLock()
        self._depth = 0
        self._seen_cache: dict[str, dict[TripKey, int]] = {}
        # The remembered keys as last synced from a snapshot (the updater's own objects), so
        # the next sync finds what changed by identity instead of hashing thousands of keys.
        self._seen_order: dict[str, Sequence[TripKey]] = {}
        # What this store last wrote or read per tile (window keys, version), so a save needs
        # no reads: it is the only writer of its tiles (the flock, or the shard lease).
        self._window: dict[str, set[TripKey]] = {}
        self._versions: dict[str, int] = {}
        # The snapshot's window keys (the updater's own key objects) that the stored window
        # holds, so a save finds the few new and gone trips by identity instead of hashing
        # every key.
        self._synced: dict[str, tuple[TripKey, ...]] = {}
        self._staged = StagedWrites()
        self._restored: dict[str, RestoredTile] = {}
        self._closed = False

    @classmethod
    def open(cls, path: str | Path, reset: bool = False, **kwargs: object) -> TileStore:
        """Open (creating if missing) the state at ``path``; ``reset`` moves bad state aside."""
        return cls(path, reset=reset, **kwargs)  # type: ignore[arg-type]

    @classmethod
    def in_dir(cls, state_dir: str | Path, reset: bool = False, **kwargs: object) -> TileStore:
        """The state of a worker's ``--state-dir``: ``<state_dir>/state.sqlite3``."""
        return cls.open(Path(state_dir) / database.STATE_FILE, reset=reset, **kwargs)

    # -- transactions --------------------------------------------------------------------------

    @contextlib.contextmanager
    def transaction(self) -> Iterator[None]:
        """Group writes into one commit; nested uses join the outermost one."""
        with self._lock:
            self._check_open()
            outer = self._depth == 0
            if outer:
                self._restored.clear()  # what verify decoded may be written over from now on
                self._db.execute("BEGIN IMMEDIATE")
            self._depth += 1
            try:
                yield
            except BaseException as exc:
                self._depth -= 1
                if outer:
                    self._rollback()
                    if isinstance(exc, sqlite3.Error):
                        raise self._write_failed(exc) from exc
                raise
            self._depth -= 1
            if outer:
                mark = self._opened.mark
                commit_seq = mark.commit_seq + 1
                try:
                    self._send_staged()
                    self._db.execute("UPDATE meta SET value = ? WHERE key = 'commit_seq'", (str(commit_seq),))
                    self._db.execute("COMMIT")
                except sqlite3.Error as exc:
                    self._rollback()
                    raise self._write_failed(exc) from exc
                except BaseException:  # the staged rows failed to encode: nothing may stay half sent
                    self._rollback()
                    raise
                try:
                    mark.record(commit_seq)
                except OSError as exc:  # committed, but not to be acknowledged unrecorded
                    raise StateError(f"cannot record commit {commit_seq} in the high-water mark "
                                     f"{mark.path}: {exc}") from exc

    def _rollback(self) -> None:
        self._staged.clear()
        self._forget_written()
        # SQLite may have rolled back by itself already (a full disk, an I/O error).
        with contextlib.suppress(sqlite3.Error):
            self._db.execute("ROLLBACK")

    def _forget_written(self) -> None:
        """Drop what this store remembered of its own writes (rolled back, or another holder wrote since)."""
        self._seen_cache.clear()
        self._seen_order.clear()
        self._window.clear()
        self._versions.clear()
        self._synced.clear()

    def _send_staged(self) -> None:
        """Send the transaction's staged writes (before a read or the commit)."""
        for sql, rows in self._staged.take():
            self._db.executemany(sql, rows)

    def _write_failed(self, exc: sqlite3.Error) -> StateError:
        """``StorageFull`` for a full file system (``SQLITE_FULL``), else a ``StateError``."""
        if (getattr(exc, "sqlite_errorcode", 0) & 0xFF) == _SQLITE_FULL:
            return StorageFull(f"tile state {self.path}: no room left on its file system; "
                               "the transaction was rolled back")
        return StateError(f"tile state {self.path}: a write failed: {exc}")

    # -- writes --------------------------------------------------------------------------------

    def save(self, tile: str, snapshot: UpdaterState, now_ns: int,
             payloads: Mapping[TripKey, tuple[bytes, int]] | None = None,
             update_payload: bytes | None = None, diff: tuple[int, int, bytes] | None = None) -> None:
        """Make the stored tile equal ``snapshot`` (``TileUpdater.snapshot()``), in one commit.

        New window trips take their payload and receive time from ``payloads`` (the
        original bytes, as received) or else are encoded again with the wire codec and
        stamped ``now_ns``; trips gone from the window are deleted; the remembered keys,
        pending state, request id and counters are replaced; a latest version above the
        stored one is written with ``update_payload`` and ``diff``.
        """
        if snapshot.tile != tile:
            raise ValueError(f"snapshot of tile {snapshot.tile} saved under tile {tile}")
        payloads = payloads or {}
        with self.transaction():
            # What the save compares with, read (once per tile) before it stages anything:
            # a read after would send the staged rows first.
            self._seen(tile)
            stored_version = self._stored_version(tile)
            window_keys = snapshot.window_keys  # only the new trips' batches are made
            gone, fresh = self._window_changes(tile, window_keys)
            if gone:
                self._evict_trips(tile, gone)
            for at, key in fresh:
                batch = snapshot.window[at]
                if key in payloads:
                    payload, received_at_ns = payloads[key]
                else:
                    from egcvmap_stream import codec

                    payload, received_at_ns = codec.encode_trip_batch(batch), now_ns
                self._insert_trip(tile, key, payload, batch.captured_at_ns, received_at_ns)
            self._sync_seen(tile, snapshot.seen)
            self._write_tile(tile, snapshot.pending, snapshot.next_request_id, snapshot.counters, now_ns)
            latest = snapshot.latest
            if latest is not None and latest.version != stored_version:
                if latest.version < stored_version:
                    raise StateError(f"tile {tile}: snapshot at version {latest.version} would replace "
                                     f"the stored version {stored_version}")
                self._write_publication(tile, latest, update_payload, diff)
            self._synced[tile] = window_keys

    def _window_changes(self, tile: str, keys: tuple[TripKey, ...]
                        ) -> tuple[list[TripKey], list[tuple[int, TripKey]]]:
        """``(gone, new)``: the stored trips not in ``keys`` (the snapshot's window keys), and
        the position and key of each one of ``keys`` not stored."""
        stored = self._window_keys(tile)
        synced = self._synced.pop(tile, None)  # back once the save is staged in full
        if synced is None:
            kept = set(keys)
            return [k for k in stored if k not in kept], [(at, k) for at, k in enumerate(keys)
                                                          if k not in stored]
        # The usual change: the updater's window holds the very key objects of the last save
        # but one or two, so only those need hashing and comparing.
        synced_ids, window_ids = set(map(id, synced)), set(map(id, keys))
        arrived = {k: at for at, k in enumerate(keys) if id(k) not in synced_ids}
        left = [k for k in synced if id(k) not in window_ids]
        new = [(at, k) for k, at in arrived.items() if k not in stored]
        return [k for k in left if k not in arrived], new

    # -- reads ---------------------------------------------------------------------------------

    def tiles(self) -> list[str]:
        with self._lock:
            self._check_open()
            return [row[0] for row in self._db.execute("SELECT tile FROM tiles ORDER BY tile")]

    def load_tile(self, tile: str) -> StoredTile | None:
        """Everything stored about ``tile`` (checksums verified), or None if nothing is."""
        with self._lock:
            self._check_open()
            rows = self._tile_rows(tile)
            return None if rows is None else self._stored_tile(rows)

    def published(self, tile: str) -> tuple[bytes | None, list[tuple[int, int, bytes]]]:
        """The stored wire update of the latest version (None if not stored) and its diffs, oldest first."""
        with self._lock:
            self._check_open()
            restored = self._restored.get(tile)
            if restored is not None:
                return restored.update_payload, list(restored.diffs)
            _, update_payload = self._publication(tile)
            return update_payload, [tuple(d) for d in self._diffs(tile)]  # type: ignore[misc]

    def trip_sizes(self, tile: str) -> dict[TripKey, int]:
        """The stored payload size of each trip in ``tile``'s window (what the worker holds)."""
        with self._lock:
            self._check_open()
            restored = self._restored.get(tile)
            if restored is not None:
                return dict(restored.trip_sizes)
            return {TripKey(vehicle_id, trip_id, tile): int(size) for vehicle_id, trip_id, size in self._read(
                "SELECT vehicle_id, trip_id, length(payload) FROM trips WHERE tile = ?", (tile,), tile)}

    def load(self, tile: str) -> UpdaterState | None:
        """The stored tile as an ``UpdaterState`` to resume a ``TileUpdater`` from."""
        with self._lock:
            restored = self._restored.get(tile)
            if restored is not None and restored.state is not None:
                state, restored.state = restored.state, None
                return state
        stored = self.load_tile(tile)
        return None if stored is None else to_updater_state(stored)

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            with contextlib.suppress(sqlite3.Error):
                self._db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
            database.release(self._opened)

    def __enter__(self) -> TileStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals (called under the lock, inside a transaction for writes) -------------------

    def _check_open(self) -> None:
        if self._closed:
            raise StateError(f"tile state {self.path} is closed")

    @property
    def _label(self) -> str:
        return f"state file {self.path}"

    def _read(self, sql: str, params: Sequence[object] = (), tile: str | None = None) -> list[Row]:
        if self._staged.touches(tile):  # read this transaction's own writes
            try:
                self._send_staged()
            except sqlite3.Error as exc:
                raise self._write_failed(exc) from exc
        try:
            return self._db.execute(sql, params).fetchall()
        except sqlite3.DatabaseError as exc:
            raise StateError(f"state file {self.path} is damaged: {exc}") from exc

    def _window_keys(self, tile: str) -> set[TripKey]:
        """The keys of ``tile``'s stored window (read once, then kept as this store writes them)."""
        keys = self._window.get(tile)
        if keys is None:
            keys = {TripKey(vehicle_id, trip_id, tile) for vehicle_id, trip_id in self._read(
                "SELECT vehicle_id, trip_id FROM trips WHERE tile = ?", (tile,), tile)}
            self._window[tile] = keys
        return keys

    def _write_tile(self, tile: str, pending: Pending, next_request_id: int, counters: UpdaterCounters,
                    now_ns: int) -> None:
        self._staged.upsert_tile(tile, (next_request_id, pending, counters, now_ns))

    def _evict_trips(self, tile: str, keys: Iterable[TripKey]) -> None:
        """Remove trips from the window (they stay remembered while the snapshot's seen keeps them)."""
        window = self._window_keys(tile)
        gone = [k for k in keys if k in window]
        window.difference_update(gone)
        for key in gone:
            self._staged.delete_trip(tile, key)

    def _insert_trip(self, tile: str, key: TripKey, payload: bytes, captured_at_ns: int,
                     received_at_ns: int) -> None:
        cols = (tile, key.vehicle_id, key.trip_id, captured_at_ns, received_at_ns, bytes(payload))
        self._window_keys(tile).add(key)
        self._staged.insert_trip(tile, key, (*cols, row_checksum(*cols)))

    def _remember(self, tile: str, keys: Iterable[TripKey]) -> None:
        seen = self._seen(tile)
        self._seen_order.pop(tile, None)
        seq = next(reversed(seen.values()), 0)  # insertion order is age order
        for key in keys:
            seq += 1
            new = seen.pop(key, None) is None
            seen[key] = seq
            row = (tile, key.vehicle_id, key.trip_id, seq)
            self._staged.upsert_seen(tile, key, (*row, row_checksum(*row)), new)

    def _forget(self, tile: str, keys: list[TripKey]) -> None:
        seen = self._seen(tile)
        self._seen_order.pop(tile, None)
        for key in keys:
            seen.pop(key, None)
            self._staged.delete_seen(tile, key)

    def _sync_seen(self, tile: str, keys: Sequence[TripKey]) -> None:
        stale, fresh = self._seen_changes(tile, keys)
        if stale:
            self._forget(tile, stale)
        if fresh:
            self._remember(tile, fresh)
        self._seen_order[tile] = keys

    def _seen_changes(self, tile: str, keys: Sequence[TripKey]) -> tuple[list[TripKey], list[TripKey]]:
        """``(forgotten, new)`` keys of ``keys`` against the stored ones, oldest first."""
        old = self._seen_order.get(tile)
        if isinstance(keys, RememberedKeys) and isinstance(old, RememberedKeys):
            changes = keys.changes_since(old)  # two snapshots of one updater's packed keys
            if changes is not None:
                return changes
        if old is not None and old and keys:
            # The usual change: the oldest few dropped, the newest appended, the rest the
            # very same objects in the same order.
            first = keys[0]
            dropped = next((i for i, k in enumerate(old) if k is first), None)
            if dropped is not None:
                kept = len(old) - dropped
                if kept <= len(keys) and all(map(operator.is_, old[dropped:], keys[:kept])):
                    return list(old[:dropped]), list(keys[kept:])
        seen = self._seen(tile)
        wanted = set(keys)
        return [k for k in seen if k not in wanted], [k for k in keys if k not in seen]

    def _stored_version(self, tile: str) -> int:
        version = self._versions.get(tile)
        if version is None:
            rows = self._read("SELECT version FROM publications WHERE tile = ?", (tile,), tile)
            version = self._versions[tile] = int(rows[0][0]) if rows else 0
        return version

    def _write_publication(self, tile: str, published: PublishedState, update_payload: bytes | None,
                           diff: tuple[int, int, bytes] | None) -> None:
        state = encode_published(published)
        cols = (tile, published.version, state, update_payload)
        diff_row = None
        if diff is not None and self.max_diffs:
            from_version, to_version, payload = diff
            dcols = (tile, from_version, to_version, bytes(payload))
            diff_row = (*dcols, row_checksum(*dcols))
        self._staged.upsert_publication(tile, (*cols, row_checksum(*cols)), diff_row, self.max_diffs)
        self._versions[tile] = published.version
