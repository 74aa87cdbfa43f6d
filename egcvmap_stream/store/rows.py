"""Reading and checking stored rows, written once for both tile stores (SQLite and PostgreSQL).

Each store supplies ``_read(sql, params, tile)`` (the SQL here uses ``?`` placeholders; the
PostgreSQL store writes them as ``%s``), ``_scope()`` (the ``WHERE`` clause of the tiles
it serves, or nothing) and ``_label`` (how its messages name it). Every row is read with
its checksum and verified before anything uses it.

``verify()`` reads each table once, in bulk. With ``restorable`` it also decodes every
tile into the ``UpdaterState`` a worker resumes from, and keeps it (``RestoredTile``)
until the store's next transaction: a worker that starts (or takes a shard over)
restores from that instead of reading every tile again, one query per table and tile.
``load`` hands a tile's state over (the store keeps no second copy of the window);
what stays until then is the stored wire update and diffs (the very bytes the worker's
history keeps) and the payload sizes.
"""

from __future__ import annotations

import threading
from collections import defaultdict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

from egcvmap_stream.domain import TripKey
from egcvmap_stream.errors import StateError
from egcvmap_stream.store.records import decode_counters, decode_pending, decode_published, row_checksum
from egcvmap_stream.store.values import StoredDiff, StoredTile, StoredTrip, to_updater_state
from egcvmap_stream.updater.state import PublishedState, UpdaterState

Row = tuple[Any, ...]


class _Table(NamedTuple):
    columns: str  # the checksum's columns, in its order
    order: str  # the row order within a tile (window, age, version order)
    what: Callable[[Row], str]  # a row, in messages


_TABLES = {
    "tiles": _Table("tile, next_request_id, pending, counters, updated_at_ns", "tile",
                    lambda c: f"tiles row of {c[0]}"),
    "trips": _Table("tile, vehicle_id, trip_id, captured_at_ns, received_at_ns, payload",
                    "tile, captured_at_ns, vehicle_id, trip_id",
                    lambda c: f"trip {c[1]}/{c[2]} of tile {c[0]}"),
    "seen": _Table("tile, vehicle_id, trip_id, seq", "tile, seq",
                   lambda c: f"seen key {c[1]}/{c[2]} of tile {c[0]}"),
    "publications": _Table("tile, version, state, update_payload", "tile",
                           lambda c: f"publication of tile {c[0]}"),
    "diffs": _Table("tile, from_version, to_version, payload", "tile, to_version",
                    lambda c: f"diff {c[1]}->{c[2]} of tile {c[0]}"),
}

#: The tables holding rows of a tile (each keyed by its ``tile`` column first).
TILE_TABLES = tuple(_TABLES)


@dataclass(slots=True)
class RestoredTile:
    """What ``verify`` decoded of one tile for the worker's restore; ``state`` None once loaded."""

    state: UpdaterState | None
    update_payload: bytes | None
    diffs: list[tuple[int, int, bytes]]
    trip_sizes: dict[TripKey, int]


class TileRows(NamedTuple):
    """One tile's verified rows (each with its tile column first), in their table's order."""

    tile: Row
    trips: list[Row]
    seen: list[Row]
    publication: Row | None
    diffs: list[Row]


class StoredRows:
    """The row readers, ``verify`` and the restore cache of a tile store (a mixin of ``TileStore``)."""

    restorable: bool
    _lock: threading.RLock
    _seen_cache: dict[str, dict[TripKey, int]]
    #: tile -> what ``verify`` decoded, until the next transaction (see the module docstring).
    _restored: dict[str, RestoredTile]

    @property
    def _label(self) -> str:
        raise NotImplementedError

    def _read(self, sql: str, params: Sequence[object] = (), tile: str | None = None) -> list[Row]:
        """Rows of ``sql``; ``tile``: the query reads only that tile's rows."""
        raise NotImplementedError

    def _check_open(self) -> None:
        raise NotImplementedError

    def _scope(self) -> str:
        """``WHERE ...`` limiting a query to the served tiles, with ``_scope_params()``; or empty."""
        return ""

    def _scope_params(self) -> tuple[object, ...]:
        return ()

    def _checked(self, table: str, where: str, params: Sequence[object],
                 tile: str | None = None) -> list[Row]:
        spec = _TABLES[table]
        rows = []
        for *cols, checksum in self._read(
                f"SELECT {spec.columns}, checksum FROM {table} {where} ORDER BY {spec.order}", params, tile):
            row = tuple(cols)
            self._verify(checksum, spec.what(row), *row)
            rows.append(row)
        return rows

    def _of_tile(self, table: str, tile: str) -> list[Row]:
        return self._checked(table, "WHERE tile = ?", (tile,), tile)

    def _verify(self, checksum: bytes, what: str, *columns: object) -> None:
        if row_checksum(*columns) != checksum:
            raise StateError(f"{self._label}: checksum mismatch in {what} (corrupted)")

    # -- one tile --------------------------------------------------------------------------------

    def _tile_rows(self, tile: str) -> TileRows | None:
        tiles = self._of_tile("tiles", tile)
        if not tiles:
            return None
        publications = self._of_tile("publications", tile)
        return TileRows(tiles[0], self._of_tile("trips", tile), self._of_tile("seen", tile),
                        publications[0] if publications else None, self._of_tile("diffs", tile))

    def _seen(self, tile: str) -> dict[TripKey, int]:
        """The remembered keys of ``tile`` -> their age (seq), oldest first (cached)."""
        cached = self._seen_cache.get(tile)
        if cached is None:
            cached = {TripKey(v, t, tile): seq for _, v, t, seq in self._of_tile("seen", tile)}
            self._seen_cache[tile] = cached
        return cached

    def _publication(self, tile: str) -> tuple[PublishedState | None, bytes | None]:
        rows = self._of_tile("publications", tile)
        return self._decode_publication(rows[0]) if rows else (None, None)

    def _diffs(self, tile: str) -> Iterator[StoredDiff]:
        for _, from_v, to_v, payload in self._of_tile("diffs", tile):
            yield StoredDiff(from_v, to_v, bytes(payload))

    def _decode_publication(self, row: Row) -> tuple[PublishedState, bytes | None]:
        tile, version, state, update_payload = row
        what = f"publication of tile {tile}"
        published = decode_published(state, what)
        if published.version != version:
            raise StateError(f"{self._label}: {what} says version {published.version}, its row {version}")
        return published, None if update_payload is None else bytes(update_payload)

    def _stored_tile(self, rows: TileRows) -> StoredTile:
        tile, next_request_id, pending, counters, updated_at_ns = rows.tile
        what = f"tile {tile}"
        latest, update_payload = (None, None) if rows.publication is None \
            else self._decode_publication(rows.publication)
        return StoredTile(
            tile=tile,
            trips=tuple(map(_trip, rows.trips)),
            seen=tuple(TripKey(v, t, tile) for _, v, t, _ in rows.seen),
            latest=latest,
            update_payload=update_payload,
            diffs=tuple(StoredDiff(f, t, bytes(p)) for _, f, t, p in rows.diffs),
            pending=decode_pending(pending, f"{what} pending state"),
            next_request_id=next_request_id,
            counters=decode_counters(counters, f"{what} counters"),
            updated_at_ns=updated_at_ns,
        )

    # -- every tile ------------------------------------------------------------------------------

    def verify(self) -> None:
        """Check every row's checksum (of the served tiles); raises ``StateError`` naming the first bad row.

        Every publication must decode; with ``restorable`` (a worker's state) every tile must
        also decode into an ``UpdaterState`` (payloads through the wire codec, keys matching),
        so that a restore cannot fail later. Those are kept for the restore (module docstring).
        """
        with self._lock:
            self._check_open()
            self._check_all()

    def _check_all(self) -> None:
        self._restored = {}
        self._restored = self._checked_tiles(self._scope(), self._scope_params())

    def _checked_tiles(self, where: str, params: Sequence[object]) -> dict[str, RestoredTile]:
        """Check every row of the tiles ``where`` selects; with ``restorable``, decode those tiles."""
        tables: dict[str, list[Row]] = {}
        for table in _TABLES:
            rows = self._checked(table, where, params)
            if table == "publications":
                for row in rows:
                    self._decode_publication(row)
            if self.restorable:  # kept to decode the tiles below; else one table at a time
                tables[table] = rows
        if not self.restorable:
            return {}
        grouped: dict[str, dict[str, list[Row]]] = defaultdict(lambda: defaultdict(list))
        for table, rows in tables.items():
            for row in rows:
                grouped[row[0]][table].append(row)
        restored = {}
        for tile_row in tables["tiles"]:
            of_tile = grouped[tile_row[0]]
            publications = of_tile["publications"]
            stored = self._stored_tile(TileRows(tile_row, of_tile["trips"], of_tile["seen"],
                                                publications[0] if publications else None, of_tile["diffs"]))
            restored[stored.tile] = RestoredTile(
                to_updater_state(stored), stored.update_payload, [tuple(d) for d in stored.diffs],  # type: ignore[misc]
                {trip.key: len(trip.payload) for trip in stored.trips})
        return restored

def _trip(row: Row) -> StoredTrip:
    tile, vehicle_id, trip_id, captured, received, payload = row
    return StoredTrip(TripKey(vehicle_id, trip_id, tile), bytes(payload), captured, received)
