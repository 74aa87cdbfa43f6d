"""The trip keys a tile remembers for duplicate detection, oldest first, packed.

A tile remembers up to ``WindowConfig.seen_capacity`` keys (4,096 by default); as Python
objects (a ``TripKey`` and its trip-id string, a set slot, a deque slot) each costs about
190 B. ``KeyMemory`` packs them instead, per ``CHUNK`` keys in age order: their vehicle ids
(references to strings every key of the vehicle shares), their trip ids' UTF-8 bytes
joined in one ``bytes`` and where each ends; only the newest, not yet a full chunk, stay
the ``TripKey`` objects they came as. Lookups scan one ``int64`` array of the keys' hashes
(``hash((vehicle_id, trip_id))``, in the same age order as a ring), and every hash that
matches is checked against the key itself, so a lookup is exact: two keys sharing a hash
cost one comparison more, never a wrong answer.

``snapshot()`` is a ``RememberedKeys``: an immutable sequence of the keys, sharing the
sealed chunks (never changed once made) with the table, so taking one costs a copy of the
open chunk, not of the keys. ``RememberedKeys.changes_since(older)`` tells a store which
keys were forgotten and which added between two snapshots of one table without reading the
others.
"""

from __future__ import annotations

import sys
from array import array
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from itertools import accumulate, islice
from typing import overload

import numpy as np

from egcvmap_stream.domain import TripKey

#: Keys per packed chunk: the newest ``CHUNK - 1`` at most stay objects.
CHUNK = 64
_FIRST_HASHES = 16  # the hash ring starts this small and doubles up to the capacity


@dataclass(frozen=True, slots=True)
class _Chunk:
    """``CHUNK`` keys of one tile, the first of them the ``start``-th the table remembered."""

    start: int
    vehicles: tuple[str, ...]
    trips: bytes  # the trip ids' UTF-8 (surrogates passed: any ``str`` comes back as it was)
    ends: array[int]  # where each trip id's bytes end in ``trips``

    def key(self, at: int, tile: str) -> TripKey:
        begin = self.ends[at - 1] if at else 0
        trip_id = self.trips[begin : self.ends[at]].decode("utf-8", "surrogatepass")
        return TripKey(self.vehicles[at], trip_id, tile)

    def keys(self, tile: str, begin: int = 0, end: int = CHUNK) -> Iterator[TripKey]:
        return (self.key(at, tile) for at in range(begin, end))


def key_hash(vehicle_id: str, trip_id: str) -> int:
    """The hash a key is looked up by (a 64-bit ``int``; equal hashes are told apart exactly)."""
    return hash((vehicle_id, trip_id))


def _packed(start: int, keys: Sequence[TripKey]) -> _Chunk:
    trips = [k.trip_id.encode("utf-8", "surrogatepass") for k in keys]
    return _Chunk(start, tuple(sys.intern(k.vehicle_id) for k in keys), b"".join(trips),
                  array("I", accumulate(map(len, trips))))


class RememberedKeys(Sequence[TripKey]):
    """An immutable view of a ``KeyMemory``'s keys, oldest first (``KeyMemory.snapshot``).

    Equal to any sequence of the same keys (a tuple, as a store restores them)."""

    __slots__ = ("_lineage", "_open", "_open_start", "_sealed", "_tile", "end", "first")

    def __init__(self, tile: str, sealed: tuple[_Chunk, ...], open_keys: tuple[TripKey, ...], open_start: int,
                 first: int, end: int, lineage: object) -> None:
        self._tile = tile
        self._sealed = sealed
        self._open = open_keys
        self._open_start = open_start
        #: The age numbers of the oldest key held and of the next one the table takes.
        self.first = first
        self.end = end
        self._lineage = lineage

    def __len__(self) -> int:
        return self.end - self.first

    @overload
    def __getitem__(self, at: int) -> TripKey: ...

    @overload
    def __getitem__(self, at: slice) -> tuple[TripKey, ...]: ...

    def __getitem__(self, at: int | slice) -> TripKey | tuple[TripKey, ...]:
        if isinstance(at, slice):
            return tuple(islice(self, *at.indices(len(self)))) if (at.step or 1) > 0 else tuple(self)[at]
        n = len(self)
        if not -n <= at < n:
            raise IndexError("remembered key index out of range")
        return self._key(self.first + at % n)

    def __iter__(self) -> Iterator[TripKey]:
        return self._between(self.first, self.end)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Sequence) and len(self) == len(other) and tuple(self) == tuple(other)

    def __hash__(self) -> int:
        return hash(tuple(self))

    def __repr__(self) -> str:
        return f"RememberedKeys({tuple(self)!r})"

    def changes_since(self, older: RememberedKeys) -> tuple[list[TripKey], list[TripKey]] | None:
        """``(forgotten, added)``, oldest first, from ``older`` (an earlier snapshot of the same
        table) to this one; None when ``older`` is of another table."""
        if older._lineage is not self._lineage or not (older.first <= self.first and older.end <= self.end):
            return None
        return (list(older._between(older.first, min(self.first, older.end))),
                list(self._between(max(older.end, self.first), self.end)))

    def _key(self, seq: int) -> TripKey:
        if seq >= self._open_start:
            return self._open[seq - self._open_start]
        chunk = self._sealed[(seq - self._sealed[0].start) // CHUNK]
        return chunk.key(seq - chunk.start, self._tile)

    def _between(self, begin: int, end: int) -> Iterator[TripKey]:
        """The keys numbered ``begin`` to ``end`` (exclusive), oldest first."""
        for chunk in self._sealed:
            lo, hi = max(begin, chunk.start), min(end, chunk.start + CHUNK)
            if lo < hi:
                yield from chunk.keys(self._tile, lo - chunk.start, hi - chunk.start)
        lo = max(begin, self._open_start)
        yield from self._open[lo - self._open_start : max(lo, end) - self._open_start]


class KeyMemory:
    """The remembered keys of one tile's window: at most ``capacity``, the oldest forgotten
    first. Every key is of ``tile``."""

    def __init__(self, tile: str, capacity: int) -> None:
        self._tile = tile
        self._capacity = capacity
        self._reset()

    def _reset(self) -> None:
        self._hashes = np.zeros(min(_FIRST_HASHES, self._capacity), dtype=np.int64)  # a ring, oldest at _head
        self._head = 0
        self._first = 0  # age number of the oldest key held
        self._end = 0  # age number the next key gets
        self._sealed: list[_Chunk] = []  # (a list: an empty deque alone holds a 0.5 KiB block)
        self._open: list[TripKey] = []
        self._open_start = 0
        self._lineage = object()  # what tells this table's snapshots from another's
        self._snapshot: RememberedKeys | None = None

    def __len__(self) -> int:
        return self._end - self._first

    def __contains__(self, key: TripKey) -> bool:
        if key.tile != self._tile:
            return False
        n = self._end - self._first
        head, size = self._head, len(self._hashes)
        live = self._hashes if n == size else self._hashes[:n]  # below capacity the ring has not wrapped
        hit = live == key_hash(key.vehicle_id, key.trip_id)
        if not np.count_nonzero(hit):  # (faster than ``any`` on small arrays)
            return False
        snapshot = self.snapshot()
        return any(snapshot._key(self._first + (int(at) - head) % size) == key for at in np.flatnonzero(hit))

    def remember(self, key: TripKey) -> None:
        """Remember ``key`` as the newest (it must not be remembered already)."""
        if self._end - self._first == self._capacity:
            self._forget_oldest()
        n, size = self._end - self._first, len(self._hashes)
        if n == size:
            self._grow()
            size = len(self._hashes)
        self._hashes[(self._head + n) % size] = key_hash(key.vehicle_id, key.trip_id)
        self._end += 1
        self._open.append(key)
        if len(self._open) == CHUNK:
            self._sealed.append(_packed(self._open_start, self._open))
            self._open, self._open_start = [], self._end
        self._snapshot = None

    def restore(self, keys: Iterable[TripKey]) -> None:
        """Remember ``keys`` in order after those remembered; a key remembered or listed again
        counts as remembered at its last listing (the newest)."""
        listed = [*self.snapshot(), *keys]
        if any(k.tile != self._tile for k in listed):
            raise ValueError(f"a remembered key of another tile restored into tile {self._tile}")
        latest = list(dict.fromkeys(reversed(listed)))[::-1]  # each key where it was listed last
        self._reset()
        for key in latest[max(0, len(latest) - self._capacity) :]:
            self.remember(key)

    def snapshot(self) -> RememberedKeys:
        if self._snapshot is None:
            self._snapshot = RememberedKeys(self._tile, tuple(self._sealed), tuple(self._open),
                                            self._open_start, self._first, self._end, self._lineage)
        return self._snapshot

    def _forget_oldest(self) -> None:
        self._head = (self._head + 1) % len(self._hashes)
        self._first += 1
        if self._sealed and self._first >= self._sealed[0].start + CHUNK:
            del self._sealed[0]
        if self._first > self._open_start:  # a capacity below one chunk: the open keys are the oldest
            del self._open[: self._first - self._open_start]
            self._open_start = self._first
        self._snapshot = None

    def _grow(self) -> None:
        """Double the hash ring (up to the capacity); below the capacity it never wrapped."""
        size = min(2 * len(self._hashes), self._capacity)
        grown = np.zeros(size, dtype=np.int64)
        grown[: len(self._hashes)] = self._hashes
        self._hashes = grown
