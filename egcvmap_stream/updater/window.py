"""The per-tile sliding window of trips: admission rules, eviction, expiry, duplicates.

Rules, checked in this order for each offered batch (``reason`` codes are the error report
codes):

1. ``outside_tile``: the batch names another tile, or it has elements and none of them
   touches the tile's square plus ``margin_m`` (``TileExtent.context_bounds_m``). A batch
   with no elements is a valid observation of an empty tile and is admitted.
2. ``duplicate_trip``: its ``(vehicle_id, trip_id, tile)`` is in the window or among the
   last ``seen_capacity`` accepted keys.
3. ``future_trip``: ``captured_at_ns > now_ns + max_future_skew_ns``.
4. ``stale_trip``: already expired (``now_ns >= captured_at_ns + max_age_ns``), or the
   window is full and the trip orders before every trip in it.

Order within the window is ``(captured_at_ns, vehicle_id, trip_id)``; when an admitted trip
makes the window exceed ``max_trips``, the first in that order leaves.
"""

from __future__ import annotations

import bisect
import sys
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import overload

import numpy as np
import shapely

from egcvmap_stream.domain import FloatArray, LocalTrip, MapElement, TripBatch, TripKey
from egcvmap_stream.geometry.points import split_rows
from egcvmap_stream.limits import new_elements, new_trip_batch
from egcvmap_stream.protocol import Reason
from egcvmap_stream.tiles import LocalFrame, TileFrame
from egcvmap_stream.updater.config import DAY_NS, SECOND_NS, require
from egcvmap_stream.updater.remembered import KeyMemory, RememberedKeys

OrderKey = tuple[int, str, str]


@dataclass(frozen=True, slots=True)
class WindowConfig:
    """The per-tile sliding window of trips (the rules: module docstring).

    ``max_trips``: the most recent trips kept. ``max_age_ns``: a trip leaves the window once
    ``now_ns >= captured_at_ns + max_age_ns``. ``max_future_skew_ns``: how far ahead of
    ``now_ns`` a batch may be captured. ``seen_capacity``: how many accepted trip keys are
    remembered (oldest forgotten first), window or not, so a retried trip that already left
    the window is still a duplicate. ``margin_m``: the context margin around the tile
    (admission, and the extent fusion requests carry).
    """

    max_trips: int = 10
    max_age_ns: int = 30 * DAY_NS
    max_future_skew_ns: int = 60 * SECOND_NS
    seen_capacity: int = 4096
    margin_m: float = 5.0

    def __post_init__(self) -> None:
        require(self, "window", "max_trips", self.max_trips >= 1, "must be >= 1")
        require(self, "window", "max_age_ns", self.max_age_ns > 0, "must be > 0")
        require(self, "window", "max_future_skew_ns", self.max_future_skew_ns >= 0, "must be >= 0")
        require(self, "window", "seen_capacity", self.seen_capacity >= self.max_trips, "must be >= max_trips")
        require(self, "window", "margin_m", self.margin_m >= 0, "must be >= 0")


@dataclass(frozen=True, slots=True)
class WindowEntry:
    """One admitted trip: its tile-local form (every point of it in one read-only buffer), the
    WGS84 points as received (``lonlat``: the elements' points one after another, then the
    coverage ring's, in one read-only buffer), its key and its place in the window's order.

    The batch as received is made again from these when read (``batch``): the tile-local
    elements carry the same class, score, id and support, so the window holds the points of
    a batch in both frames but its elements once."""

    local: LocalTrip
    lonlat: FloatArray
    sent_at_ns: int | None
    order_key: OrderKey
    key: TripKey

    @property
    def batch(self) -> TripBatch:
        """The batch as received (WGS84), equal field for field and bit for bit."""
        local = self.local
        source = local.elements
        sizes = [len(e.points) for e in source]
        if local.coverage_m is not None:
            sizes.append(len(local.coverage_m))
        views = split_rows(self.lonlat, np.array(sizes, dtype=np.int64))
        elements = new_elements([e.cls for e in source], views[: len(source)], [e.score for e in source],
                                [e.element_id for e in source], [e.support for e in source])
        coverage = None if local.coverage_m is None else views[-1]
        return new_trip_batch(local.vehicle_id, local.trip_id, self.key.tile, local.captured_at_ns,
                              tuple(elements), local.condition, coverage, self.sent_at_ns)

    @property
    def captured_at_ns(self) -> int:
        return self.order_key[0]


@dataclass(frozen=True, slots=True)
class Admission:
    """What ``TripWindow.offer`` decided: ``reason`` is None when admitted."""

    reason: Reason | None
    detail: str
    evicted: tuple[WindowEntry, ...] = ()


class WindowBatches(Sequence[TripBatch]):
    """A window's batches as received, oldest first, each made when read from the window's
    entry of it (``WindowEntry.batch``): a snapshot holds the entries, not a
    second form of every batch. ``keys``: the batches' trip keys, read without making them.
    Equal to any sequence of equal batches (a tuple of them, as a store restores)."""

    __slots__ = ("_entries", "keys")

    def __init__(self, entries: tuple[WindowEntry, ...]) -> None:
        self._entries = entries
        self.keys: tuple[TripKey, ...] = tuple(e.key for e in entries)

    def __len__(self) -> int:
        return len(self._entries)

    @overload
    def __getitem__(self, at: int) -> TripBatch: ...

    @overload
    def __getitem__(self, at: slice) -> tuple[TripBatch, ...]: ...

    def __getitem__(self, at: int | slice) -> TripBatch | tuple[TripBatch, ...]:
        if isinstance(at, slice):
            return tuple(e.batch for e in self._entries[at])
        return self._entries[at].batch

    def __iter__(self) -> Iterator[TripBatch]:
        return (e.batch for e in self._entries)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Sequence) and tuple(self) == tuple(other)

    def __hash__(self) -> int:
        return hash(tuple(self))

    def __repr__(self) -> str:
        return f"WindowBatches({tuple(self)!r})"


def order_key(batch: TripBatch) -> OrderKey:
    return (batch.captured_at_ns, batch.vehicle_id, batch.trip_id)


def local_trips(batches: Sequence[TripBatch], frame: LocalFrame) -> tuple[LocalTrip, ...]:
    """The batches in tile-local metres (element ids, scores and support kept), in one pass.

    Every vertex of every batch is converted at once (``converted``) into one read-only
    buffer; each element's points and each coverage ring are views of it, and every element
    is made in one ``new_elements`` call.
    """
    return _local_trips(batches, converted(batches, frame))


def converted(batches: Sequence[TripBatch], frame: LocalFrame) -> FloatArray:
    """``(N, 2)`` read-only: every element's points of every batch in tile-local metres, one
    after another, then every coverage ring (element-wise, so the same numbers as one by one)."""
    return _to_local(_lonlat(batches), frame)


def _lonlat(batches: Sequence[TripBatch]) -> FloatArray:
    """``(N, 2)`` read-only: the points ``converted`` converts, as received (WGS84)."""
    pieces = [e.points for batch in batches for e in batch.elements]
    pieces += [batch.coverage for batch in batches if batch.coverage is not None]
    lonlat = np.concatenate(pieces) if pieces else np.zeros((0, 2))
    lonlat.flags.writeable = False
    return lonlat


def _to_local(lonlat: FloatArray, frame: LocalFrame) -> FloatArray:
    points = frame.to_local(lonlat)
    points.flags.writeable = False
    return points


def _local_trips(batches: Sequence[TripBatch], points: FloatArray) -> tuple[LocalTrip, ...]:
    """``local_trips`` with the batches' points already ``converted``."""
    source = [e for batch in batches for e in batch.elements]
    sizes = [len(e.points) for e in source] + [len(b.coverage) for b in batches if b.coverage is not None]
    views = split_rows(points, np.array(sizes, dtype=np.int64))
    elements = new_elements([e.cls for e in source], views[: len(source)], [e.score for e in source],
                            [e.element_id for e in source], [e.support for e in source])
    rings = iter(views[len(source) :])
    out = []
    at = 0
    for batch in batches:
        n = len(batch.elements)
        coverage = None if batch.coverage is None else next(rings)
        out.append(_new_local_trip(batch, tuple(elements[at : at + n]), coverage))
        at += n
    return tuple(out)


_LOCAL_TRIP_SETTERS = tuple(getattr(LocalTrip, name).__set__ for name in (
    "vehicle_id", "trip_id", "captured_at_ns", "elements", "condition", "coverage_m"))


def _new_local_trip(batch: TripBatch, elements: tuple[MapElement, ...], coverage_m: FloatArray | None
                    ) -> LocalTrip:
    """``batch``'s ``LocalTrip`` without ``LocalTrip.__post_init__``'s copy: ``coverage_m`` is a
    read-only view of the buffer ``local_trips`` made (a test checks these are all the fields)."""
    trip = object.__new__(LocalTrip)
    values = (batch.vehicle_id, batch.trip_id, batch.captured_at_ns, elements, batch.condition, coverage_m)
    for setter, value in zip(_LOCAL_TRIP_SETTERS, values, strict=True):
        setter(trip, value)
    return trip


def to_local_trip(batch: TripBatch, frame: TileFrame) -> LocalTrip:
    """A batch in the tile's local metres (``local_trips`` of one batch)."""
    return local_trips((batch,), frame.frame)[0]


class TripWindow:
    """Mutable window of one tile; owned by one ``TileUpdater``."""

    def __init__(self, config: WindowConfig, frame: TileFrame) -> None:
        self._config = config
        self._frame = frame
        self._local = frame.frame  # computed from the quadkey on each access: once per tile
        self._bounds = frame.extent(config.margin_m).context_bounds_m
        self._entries: list[WindowEntry] = []
        self._order: list[OrderKey] = []  # the entries' order keys, for bisecting
        self._keys: set[TripKey] = set()
        self._seen = KeyMemory(frame.quadkey, config.seen_capacity)  # packed: ``remembered``

    @property
    def entries(self) -> tuple[WindowEntry, ...]:
        """Oldest first."""
        return tuple(self._entries)

    @property
    def batches(self) -> WindowBatches:
        """The window's batches as received, oldest first (each made when read)."""
        return WindowBatches(tuple(self._entries))

    @property
    def keys(self) -> tuple[TripKey, ...]:
        """The window's trip keys, oldest first."""
        return tuple(e.key for e in self._entries)

    @property
    def local_trips(self) -> tuple[LocalTrip, ...]:
        """The window in tile-local metres, oldest first."""
        return tuple(e.local for e in self._entries)

    @property
    def seen_keys(self) -> RememberedKeys:
        """Remembered accepted keys, oldest first (at most ``seen_capacity``)."""
        return self._seen.snapshot()

    def restore(self, batches: Iterable[TripBatch], seen: Iterable[TripKey]) -> None:
        self._seen.restore(seen)
        for batch in sorted(batches, key=order_key):
            self._insert(self._entry(batch, order_key(batch), self._key_of(batch), _lonlat((batch,))))

    def offer(self, batch: TripBatch, now_ns: int) -> Admission:
        cfg = self._config
        if batch.tile != self._frame.quadkey:
            return Admission(Reason.OUTSIDE_TILE,
                             f"batch for tile {batch.tile} offered to tile {self._frame.quadkey}")
        key = self._key_of(batch)
        if key in self._keys or key in self._seen:
            return Admission(Reason.DUPLICATE_TRIP,
                             f"trip {batch.vehicle_id}/{batch.trip_id} already received")
        if batch.captured_at_ns > now_ns + cfg.max_future_skew_ns:
            ahead_s = (batch.captured_at_ns - now_ns) / 1e9
            return Admission(Reason.FUTURE_TRIP, f"captured {ahead_s:.3f} s in the future")
        if now_ns >= batch.captured_at_ns + cfg.max_age_ns:
            return Admission(Reason.STALE_TRIP, "older than the window's maximum age")
        order = order_key(batch)
        if len(self._entries) >= cfg.max_trips and order < self._order[0]:
            return Admission(Reason.STALE_TRIP, "older than every trip in the full window")
        # One conversion of the batch: the admission's box test reads it, the window keeps it.
        lonlat = _lonlat((batch,))
        points = _to_local(lonlat, self._local)
        if batch.elements and not self._touches_any(batch.elements, points):
            return Admission(Reason.OUTSIDE_TILE, "no element inside the tile and its margin")
        self._insert(self._entry(batch, order, key, lonlat, points))
        self._seen.remember(key)
        evicted: list[WindowEntry] = []
        while len(self._entries) > cfg.max_trips:
            evicted.append(self._pop_oldest())
        return Admission(None, "", tuple(evicted))

    def expire(self, now_ns: int) -> list[WindowEntry]:
        """Drop the trips expired at ``now_ns``; returns them, oldest first."""
        out: list[WindowEntry] = []
        while self._entries and now_ns >= self._entries[0].captured_at_ns + self._config.max_age_ns:
            out.append(self._pop_oldest())
        return out

    def discard(self, keys: Iterable[TripKey]) -> None:
        """Take trips out of the window; they stay among the remembered keys."""
        gone = set(keys) & self._keys
        self._entries = [e for e in self._entries if e.key not in gone]
        self._order = [e.order_key for e in self._entries]
        self._keys -= gone

    def next_expiry_ns(self) -> int | None:
        """When the oldest trip expires (``captured_at_ns + max_age_ns``); None when empty."""
        if not self._entries:
            return None
        return self._entries[0].captured_at_ns + self._config.max_age_ns

    def _entry(self, batch: TripBatch, order: OrderKey, key: TripKey, lonlat: FloatArray,
               points: FloatArray | None = None) -> WindowEntry:
        """The window's entry of ``batch``: ``lonlat`` its points as received (``_lonlat``),
        ``points`` the same converted (``_to_local``), converted here when not given."""
        points = _to_local(lonlat, self._local) if points is None else points
        return WindowEntry(_local_trips((batch,), points)[0], lonlat, batch.sent_at_ns, order, key)

    def _insert(self, entry: WindowEntry) -> None:
        at = bisect.bisect(self._order, entry.order_key)
        self._entries.insert(at, entry)
        self._order.insert(at, entry.order_key)
        self._keys.add(entry.key)

    def _pop_oldest(self) -> WindowEntry:
        entry = self._entries.pop(0)
        del self._order[0]
        self._keys.discard(entry.key)
        return entry

    def _key_of(self, batch: TripBatch) -> TripKey:
        """``batch.key`` (of this tile's batch) made of strings shared by many keys: the tile's own
        and the vehicle's interned id. A tile remembers up to ``seen_capacity`` keys, each
        mostly its strings, and every key of a tile names the same tile and few vehicles."""
        return TripKey(sys.intern(batch.vehicle_id), batch.trip_id, self._frame.quadkey)

    def _touches_any(self, elements: Sequence[MapElement], points_m: FloatArray) -> bool:
        """Whether any element touches the tile and its margin (``_touches``), every vertex
        boxed in one pass (``points_m``: the elements' points in local metres, one after
        another, and possibly more after them); only a batch with no vertex in the box, or with
        a non-finite one, is looked at element by element."""
        points = points_m[: sum(len(e.points) for e in elements)]
        xmin, ymin, xmax, ymax = self._bounds
        x, y = points[:, 0], points[:, 1]
        if bool(((x >= xmin) & (x <= xmax) & (y >= ymin) & (y <= ymax)).any()) \
                and bool(np.isfinite(points).all()):
            return True
        ends = np.cumsum([len(e.points) for e in elements]).tolist()
        return any(self._touches(e, points[end - len(e.points) : end])
                   for e, end in zip(elements, ends, strict=True))

    def _touches(self, element: MapElement, pts: FloatArray) -> bool:
        """Whether ``element`` (its points ``pts`` in local metres) touches the tile and its margin."""
        if len(pts) == 0 or not np.isfinite(pts).all():
            return False
        xmin, ymin, xmax, ymax = self._bounds
        inside = (pts[:, 0] >= xmin) & (pts[:, 0] <= xmax) & (pts[:, 1] >= ymin) & (pts[:, 1] <= ymax)
        if inside.any():
            return True
        if len(pts) < 2:
            return False
        ring = np.vstack([pts, pts[:1]]) if element.cls.is_closed and len(pts) >= 3 else pts
        area = shapely.box(xmin, ymin, xmax, ymax)
        if shapely.intersects(shapely.linestrings(ring), area):
            return True
        # A ring enclosing the whole square touches it without crossing its edges.
        closed = element.cls.is_closed and len(pts) >= 3
        return bool(closed and shapely.contains_xy(shapely.polygons(ring), 0.0, 0.0))
