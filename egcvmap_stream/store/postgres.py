"""The durable per-tile state of a worker in PostgreSQL, fenced by shard leases.

The same store as ``TileStore`` (the same tables, row checksums, rules and methods: the
worker loop cannot tell them apart) on a PostgreSQL server that every machine of a
deployment reaches, so a standby anywhere can take a shard over. What differs:

* the SQL dialect, and connections: one per store, autocommit, transactions explicit
  (``transaction()`` groups a loop turn's writes into one commit, as with SQLite); a
  connection that broke is replaced at the next transaction;
* scope: a store opened for ``shards`` lists, verifies and restores only their tiles
  (many workers share one database);
* fencing: a store opened with a ``fence`` (the worker's ``lease.ShardLeases``) checks,
  inside every transaction before its staged rows and ``COMMIT``, that each lease it claims still has the
  claimed epoch, and takes a share lock on those lease rows (``FOR SHARE``) so a takeover
  cannot slip in between the check and the commit. A commit from a superseded epoch is
  rolled back and raises ``LeaseLost``; nothing a fenced worker writes reaches the store.

Durable before acknowledged: ``COMMIT`` returns once the server flushed its WAL
(``synchronous_commit=on``); see ``postgres_database``.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator, Sequence
from typing import Any, Protocol

import psycopg

from egcvmap_stream.errors import StateError
from egcvmap_stream.store import postgres_database
from egcvmap_stream.store.lease import LeaseLost
from egcvmap_stream.store.rows import TILE_TABLES
from egcvmap_stream.store.tile_store import TileStore

log = logging.getLogger(__name__)


class Fence(Protocol):
    """The leases a store's commits must still hold (``lease.ShardLeases``)."""

    def claims(self) -> Sequence[tuple[str, int]]:
        """``(shard, epoch)`` of every lease held; raises ``LeaseLost`` once one is known lost."""
        ...

    def fenced(self, reason: str) -> None:
        """The store refused a commit: the lease is gone (``reason`` says how)."""
        ...


class PostgresTileStore(TileStore):
    """A worker's durable tile state on a PostgreSQL server: ``PostgresTileStore(dsn, shards, fence)``."""

    def __init__(self, dsn: str, shards: Sequence[str] = (), fence: Fence | None = None,
                 max_diffs: int = 32, restorable: bool = False) -> None:
        # Deliberately not TileStore.__init__: that one opens a SQLite file.
        self._init_state(max_diffs, restorable)
        self.dsn = dsn
        self.where = postgres_database.display_dsn(dsn)
        self.shards = tuple(shards)
        self.moved_aside = None
        self._fence = fence
        self._pipeline: contextlib.ExitStack | None = None
        #: tile -> a digest of its rows' versions when last decoded (``refresh``).
        self._fingerprints: dict[str, str] = {}
        opened = postgres_database.open_database(dsn)
        self._db = opened.connection  # type: ignore[assignment]
        self.store_id = opened.store_id
        self.created = opened.created
        try:
            self.verify()
        except BaseException:
            self._db.close()
            raise
        log.info("tile state %s (store %s): %d tiles", self.where, self.store_id, len(self.tiles()))

    @property
    def _pg(self) -> psycopg.Connection:
        return self._db  # type: ignore[return-value]

    # -- transactions --------------------------------------------------------------------------

    @contextlib.contextmanager
    def transaction(self) -> Iterator[None]:
        """Group writes into one commit (fenced, see the module docstring); nested uses join it."""
        with self._lock:
            self._check_open()
            outer = self._depth == 0
            if outer:
                self._begin()
            self._depth += 1
            try:
                yield
            except BaseException:
                self._depth -= 1
                if outer:
                    self._rollback()
                raise
            self._depth -= 1
            if outer:
                self._commit()

    def _begin(self) -> None:
        self._restored.clear()  # what verify decoded may be written over from now on
        self._fingerprints.clear()
        if self._pg.closed or self._pg.broken:
            log.warning("state store %s: connection lost, reconnecting", self.where)
            self._forget_caches()
            self._db = postgres_database.connect(self.dsn)  # type: ignore[assignment]
        try:
            # Pipelined: writes go out without waiting for their results, which the COMMIT's
            # sync then collects (an error in any of them fails the commit).
            self._pipeline = contextlib.ExitStack()
            self._pipeline.enter_context(self._pg.pipeline())
            self._pg.execute("BEGIN")
        except psycopg.Error as exc:
            self._rollback()
            raise StateError(f"state store {self.where}: cannot begin a transaction: {exc}") from exc

    def _end_pipeline(self) -> None:
        pipeline, self._pipeline = self._pipeline, None
        if pipeline is not None:
            pipeline.close()

    def _commit(self) -> None:
        try:
            # The fence first: a superseded holder's rows may collide with what its successor
            # wrote (the same trip taken in by both), and that must read as the lost lease.
            self._check_fence()
            self._send_staged()
            self._pg.execute("COMMIT")
            self._end_pipeline()
        except LeaseLost as lost:
            self._rollback()
            if self._fence is not None:
                self._fence.fenced(str(lost))
            raise
        except psycopg.Error as exc:
            self._rollback()
            raise StateError(f"state store {self.where}: commit failed: {exc}") from exc
        except BaseException:  # the staged rows failed to encode: nothing may stay half sent
            self._rollback()
            raise

    def _rollback(self) -> None:
        self._forget_caches()
        with contextlib.suppress(psycopg.Error):
            self._end_pipeline()
        with contextlib.suppress(psycopg.Error):
            self._pg.execute("ROLLBACK")

    def _forget_caches(self) -> None:
        self._restored.clear()
        self._fingerprints.clear()
        self._staged.clear()
        self._forget_written()

    # -- a standby's warm copy ----------------------------------------------------------------

    def refresh(self) -> list[str]:
        """Bring what ``verify`` decoded up to date; returns the tiles read again.

        A standby calls this while it waits for the lease, and once more after taking it, so
        the takeover reads only the tiles written since the last call. Which tiles changed
        comes from the row versions (PostgreSQL's ``xmin`` and ``ctid``: every insert,
        update and delete changes a tile's set of them), digested per tile on the server,
        without sending the rows; the digests and the rows read again come from one
        snapshot, so what is decoded is one committed state of the store.
        """
        with self._lock:
            self._check_open()
            if not self.restorable:
                raise StateError(f"{self._label}: refresh needs a restorable store")
            try:
                self._pg.execute("BEGIN ISOLATION LEVEL REPEATABLE READ READ ONLY")
                try:
                    changed = self._refresh_in_snapshot()
                finally:
                    self._pg.execute("ROLLBACK")
            except psycopg.Error as exc:
                self._fingerprints.clear()  # read everything again next time
                if self._pg.closed or self._pg.broken:
                    self._db = postgres_database.connect(self.dsn)  # type: ignore[assignment]
                raise StateError(f"{self._label}: refresh failed: {exc}") from exc
            return changed

    def _refresh_in_snapshot(self) -> list[str]:
        scope = self._scope()
        rows_of = " UNION ALL ".join(
            f"SELECT tile, '{table}' || xmin::text || ctid::text AS v FROM {table} {scope}"
            for table in TILE_TABLES)
        fingerprints: dict[str, str] = dict(self._read(
            f"SELECT tile, md5(string_agg(v, ',' ORDER BY v)) FROM ({rows_of}) AS r GROUP BY tile",
            self._scope_params() * len(TILE_TABLES)))
        changed = sorted(tile for tile, digest in fingerprints.items()
                         if self._fingerprints.get(tile) != digest)
        fresh = self._checked_tiles("WHERE tile = ANY(%s)", (changed,)) if changed else {}
        for tile in set(self._fingerprints) - set(fingerprints):
            self._restored.pop(tile, None)
        for tile in changed:
            self._restored.pop(tile, None)
        self._restored.update(fresh)
        self._forget_written()
        self._fingerprints = fingerprints
        return changed

    def _check_all(self) -> None:
        if not self.restorable:
            super()._check_all()
            return
        self._restored, self._fingerprints = {}, {}
        self.refresh()

    def _check_fence(self) -> None:
        if self._fence is None:
            return
        claims = dict(self._fence.claims())
        rows = self._pg.execute("SELECT shard, epoch, holder FROM leases WHERE shard = ANY(%s) FOR SHARE",
                                (list(claims),)).fetchall()
        current = {shard: (epoch, holder) for shard, epoch, holder in rows}
        for shard, epoch in claims.items():
            now = current.get(shard)
            if now is None or now[0] != epoch:
                held = "no lease" if now is None else f"epoch {now[0]} held by {now[1]}"
                raise LeaseLost(f"shard {shard}: this worker's lease epoch {epoch} is superseded ({held}); "
                                "commit refused")

    # -- writes and reads (the SQL; the rules are TileStore's) --------------------------------

    def tiles(self) -> list[str]:
        with self._lock:
            self._check_open()
            return [row[0] for row in self._read(
                f"SELECT tile FROM tiles {self._scope()} ORDER BY tile", self._scope_params())]

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            with contextlib.suppress(psycopg.Error):
                self._pg.close()

    def __enter__(self) -> PostgresTileStore:
        return self

    # -- internals -----------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise StateError(f"tile state {self.where} is closed")

    def _scope(self) -> str:
        return "WHERE tile LIKE ANY(%s)" if self.shards else ""

    def _scope_params(self) -> tuple[object, ...]:
        return ([f"{shard}%" for shard in self.shards],) if self.shards else ()

    @property
    def _label(self) -> str:
        return f"state store {self.where}"

    def _read(self, sql: str, params: Sequence[object] = (),
              tile: str | None = None) -> list[tuple[Any, ...]]:
        """Rows of ``sql`` (placeholders ``?`` as in ``store.rows``, or ``%s``); ``tile``: see ``rows``."""
        try:
            if self._staged.touches(tile):  # read this transaction's own writes
                self._send_staged()
            return self._pg.execute(sql.replace("?", "%s"), params).fetchall()
        except psycopg.Error as exc:
            raise StateError(f"state store {self.where}: {exc}") from exc

    def _send_staged(self) -> None:
        with self._pg.cursor() as cursor:
            for sql, rows in self._staged.take():
                cursor.executemany(sql.replace("?", "%s"), rows)
