"""A transaction's writes to the tile tables, staged and sent as their net effect (both stores).

The worker loop saves a tile's whole snapshot after every trip of a turn, so within one
transaction the same tile row is rewritten many times, and a trip inserted early in a
long turn may leave the window again before the turn ends. ``StagedWrites`` keeps, per
table, only the last row written under each key and drops an insert that a later delete
cancels; ``take`` gives what is left as one batch of rows per statement, in an order
that keeps every key's outcome (deletes before inserts), for the store to send with one
``executemany`` each. A store sends them before any read and before its commit, so it
always reads its own writes.

Rows are full column tuples with their checksum, except a tile's row: it is staged as
its values and encoded (with its checksum) only when taken, so the many rewrites of a
turn cost one encoding. The SQL uses ``?`` placeholders (the PostgreSQL store writes
them as ``%s``); its upserts are the syntax both SQLite and PostgreSQL accept.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from egcvmap_stream.domain import TripKey
from egcvmap_stream.store.records import encode_counters, encode_pending, row_checksum
from egcvmap_stream.updater.state import UpdaterCounters
from egcvmap_stream.updater.triggers import Pending

_DELETE_TRIP = "DELETE FROM trips WHERE tile = ? AND vehicle_id = ? AND trip_id = ?"
_INSERT_TRIP = ("INSERT INTO trips (tile, vehicle_id, trip_id, captured_at_ns, received_at_ns, payload, "
                "checksum) VALUES (?, ?, ?, ?, ?, ?, ?)")
_DELETE_SEEN = "DELETE FROM seen WHERE tile = ? AND vehicle_id = ? AND trip_id = ?"
_UPSERT_SEEN = ("INSERT INTO seen (tile, vehicle_id, trip_id, seq, checksum) VALUES (?, ?, ?, ?, ?) "
                "ON CONFLICT (tile, vehicle_id, trip_id) DO UPDATE SET seq = EXCLUDED.seq, "
                "checksum = EXCLUDED.checksum")
_UPSERT_TILE = ("INSERT INTO tiles (tile, next_request_id, pending, counters, updated_at_ns, checksum) "
                "VALUES (?, ?, ?, ?, ?, ?) ON CONFLICT (tile) DO UPDATE SET "
                "next_request_id = EXCLUDED.next_request_id, pending = EXCLUDED.pending, "
                "counters = EXCLUDED.counters, updated_at_ns = EXCLUDED.updated_at_ns, "
                "checksum = EXCLUDED.checksum")
_UPSERT_PUBLICATION = ("INSERT INTO publications (tile, version, state, update_payload, checksum) "
                       "VALUES (?, ?, ?, ?, ?) ON CONFLICT (tile) DO UPDATE SET "
                       "version = EXCLUDED.version, state = EXCLUDED.state, "
                       "update_payload = EXCLUDED.update_payload, checksum = EXCLUDED.checksum")
_UPSERT_DIFF = ("INSERT INTO diffs (tile, from_version, to_version, payload, checksum) "
                "VALUES (?, ?, ?, ?, ?) ON CONFLICT (tile, to_version) DO UPDATE SET "
                "from_version = EXCLUDED.from_version, payload = EXCLUDED.payload, "
                "checksum = EXCLUDED.checksum")
_TRIM_DIFFS = ("DELETE FROM diffs WHERE tile = ? AND to_version NOT IN "
               "(SELECT to_version FROM diffs WHERE tile = ? ORDER BY to_version DESC LIMIT ?)")

Row = tuple[object, ...]
#: A tile row's values before encoding: next request id, pending state, counters, update time.
TileValues = tuple[int, Pending, UpdaterCounters, int]


@dataclass
class StagedWrites:
    """Net writes of one transaction, keyed as the tables are (dicts keep the staging order)."""

    trip_deletes: dict[tuple[str, TripKey], Row] = field(default_factory=dict)
    trip_inserts: dict[tuple[str, TripKey], Row] = field(default_factory=dict)
    seen_deletes: dict[tuple[str, TripKey], Row] = field(default_factory=dict)
    seen_upserts: dict[tuple[str, TripKey], Row] = field(default_factory=dict)
    tiles: dict[str, TileValues] = field(default_factory=dict)
    publications: dict[str, Row] = field(default_factory=dict)
    diffs: dict[tuple[str, int], Row] = field(default_factory=dict)
    diff_trims: dict[str, int] = field(default_factory=dict)
    #: Remembered keys first written by this transaction (no stored row to delete later).
    seen_new: set[tuple[str, TripKey]] = field(default_factory=set)
    #: The tiles with a staged write (a read of another tile's rows needs nothing sent first).
    touched: set[str] = field(default_factory=set)

    def __bool__(self) -> bool:
        return bool(self.touched)

    def touches(self, tile: str | None) -> bool:
        """Whether a read of ``tile``'s rows (None: of any rows) must have the staged writes sent first."""
        return bool(self.touched) if tile is None else tile in self.touched

    def insert_trip(self, tile: str, key: TripKey, row: Row) -> None:
        self.touched.add(tile)
        self.trip_inserts[(tile, key)] = row

    def delete_trip(self, tile: str, key: TripKey) -> None:
        # An insert of this transaction is cancelled; a stored row (deleted before any
        # re-insert, which the store only makes for a key not in the window) is deleted.
        self.touched.add(tile)
        if self.trip_inserts.pop((tile, key), None) is None:
            self.trip_deletes[(tile, key)] = (tile, key.vehicle_id, key.trip_id)

    def upsert_seen(self, tile: str, key: TripKey, row: Row, new: bool) -> None:
        """``new``: the key was not remembered before (so no stored row, or its delete is staged)."""
        self.touched.add(tile)
        self.seen_upserts[(tile, key)] = row
        if new:
            self.seen_new.add((tile, key))

    def delete_seen(self, tile: str, key: TripKey) -> None:
        self.touched.add(tile)
        cancelled = self.seen_upserts.pop((tile, key), None) is not None and (tile, key) in self.seen_new
        self.seen_new.discard((tile, key))
        if not cancelled:
            self.seen_deletes[(tile, key)] = (tile, key.vehicle_id, key.trip_id)

    def upsert_tile(self, tile: str, values: TileValues) -> None:
        self.touched.add(tile)
        self.tiles[tile] = values

    def upsert_publication(self, tile: str, row: Row, diff: Row | None, max_diffs: int) -> None:
        self.touched.add(tile)
        self.publications[tile] = row
        if diff is not None:
            self.diffs[(tile, int(diff[2]))] = diff  # type: ignore[call-overload]
            self.diff_trims[tile] = max_diffs

    def take(self) -> list[tuple[str, list[Row]]]:
        """Every staged write as ``(sql, rows)`` batches to send in order (none empty); forgets them."""
        batches: list[tuple[str, list[Row]]] = [
            (_DELETE_TRIP, list(self.trip_deletes.values())),
            (_INSERT_TRIP, list(self.trip_inserts.values())),
            (_DELETE_SEEN, list(self.seen_deletes.values())),
            (_UPSERT_SEEN, list(self.seen_upserts.values())),
            (_UPSERT_TILE, [_tile_row(tile, values) for tile, values in self.tiles.items()]),
            (_UPSERT_PUBLICATION, list(self.publications.values())),
            (_UPSERT_DIFF, list(self.diffs.values())),
            (_TRIM_DIFFS, [(tile, tile, keep) for tile, keep in self.diff_trims.items()]),
        ]
        self.clear()
        return [(sql, rows) for sql, rows in batches if rows]

    def clear(self) -> None:
        for staged in (self.trip_deletes, self.trip_inserts, self.seen_deletes, self.seen_upserts, self.tiles,
                       self.publications, self.diffs, self.diff_trims, self.seen_new, self.touched):
            staged.clear()


def _tile_row(tile: str, values: TileValues) -> Row:
    next_request_id, pending, counters, now_ns = values
    p, c = encode_pending(pending), encode_counters(counters)
    return (tile, next_request_id, p, c, now_ns, row_checksum(tile, next_request_id, p, c, now_ns))
