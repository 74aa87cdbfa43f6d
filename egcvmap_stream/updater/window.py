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
from collections import OrderedDict
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import shapely

from egcvmap_stream.domain import LocalTrip, MapElement, TripBatch, TripKey
from egcvmap_stream.protocol import Reason
from egcvmap_stream.tiles import TileFrame
from egcvmap_stream.updater.config import DAY_NS, SECOND_NS, require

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
    """One admitted trip: the batch as received (WGS84) and its tile-local form."""

    batch: TripBatch
    local: LocalTrip

    @property
    def order_key(self) -> OrderKey:
        return order_key(self.batch)


@dataclass(frozen=True, slots=True)
class Admission:
    """What ``TripWindow.offer`` decided: ``reason`` is None when admitted."""

    reason: Reason | None
    detail: str
    evicted: tuple[WindowEntry, ...] = ()


def order_key(batch: TripBatch) -> OrderKey:
    return (batch.captured_at_ns, batch.vehicle_id, batch.trip_id)


def to_local_trip(batch: TripBatch, frame: TileFrame) -> LocalTrip:
    """A batch in the tile's local metres (element ids, scores and support kept)."""
    local = frame.frame  # computed from the quadkey on each access: once per batch
    # One conversion of every vertex at once (element-wise, so the same numbers as one by one).
    points = [e.points for e in batch.elements]
    if batch.coverage is not None:
        points.append(batch.coverage)
    converted = np.split(local.to_local(np.concatenate(points)), np.cumsum([len(p) for p in points[:-1]])) \
        if points else []
    elements = tuple(
        MapElement(e.cls, m, e.score, e.element_id, e.support)
        for e, m in zip(batch.elements, converted, strict=False)  # the coverage, if any, is last
    )
    coverage = None if batch.coverage is None else converted[-1]
    return LocalTrip(
        batch.vehicle_id, batch.trip_id, batch.captured_at_ns, elements, batch.condition, coverage
    )


class TripWindow:
    """Mutable window of one tile; owned by one ``TileUpdater``."""

    def __init__(self, config: WindowConfig, frame: TileFrame) -> None:
        self._config = config
        self._frame = frame
        self._bounds = frame.extent(config.margin_m).context_bounds_m
        self._entries: list[WindowEntry] = []
        self._keys: set[TripKey] = set()
        self._seen: OrderedDict[TripKey, None] = OrderedDict()

    @property
    def entries(self) -> tuple[WindowEntry, ...]:
        """Oldest first."""
        return tuple(self._entries)

    @property
    def seen_keys(self) -> tuple[TripKey, ...]:
        """Remembered accepted keys, oldest first (at most ``seen_capacity``)."""
        return tuple(self._seen)

    def restore(self, batches: Iterable[TripBatch], seen: Iterable[TripKey]) -> None:
        for key in seen:
            self._remember(key)
        for batch in sorted(batches, key=order_key):
            self._insert(WindowEntry(batch, to_local_trip(batch, self._frame)))

    def offer(self, batch: TripBatch, now_ns: int) -> Admission:
        cfg = self._config
        if batch.tile != self._frame.quadkey:
            return Admission(Reason.OUTSIDE_TILE,
                             f"batch for tile {batch.tile} offered to tile {self._frame.quadkey}")
        key = batch.key
        if key in self._keys or key in self._seen:
            return Admission(Reason.DUPLICATE_TRIP,
                             f"trip {batch.vehicle_id}/{batch.trip_id} already received")
        if batch.captured_at_ns > now_ns + cfg.max_future_skew_ns:
            ahead_s = (batch.captured_at_ns - now_ns) / 1e9
            return Admission(Reason.FUTURE_TRIP, f"captured {ahead_s:.3f} s in the future")
        if now_ns >= batch.captured_at_ns + cfg.max_age_ns:
            return Admission(Reason.STALE_TRIP, "older than the window's maximum age")
        if len(self._entries) >= cfg.max_trips and order_key(batch) < self._entries[0].order_key:
            return Admission(Reason.STALE_TRIP, "older than every trip in the full window")
        local = to_local_trip(batch, self._frame)
        if local.elements and not any(self._touches(e) for e in local.elements):
            return Admission(Reason.OUTSIDE_TILE, "no element inside the tile and its margin")
        self._insert(WindowEntry(batch, local))
        self._remember(key)
        evicted: list[WindowEntry] = []
        while len(self._entries) > cfg.max_trips:
            evicted.append(self._pop_oldest())
        return Admission(None, "", tuple(evicted))

    def expire(self, now_ns: int) -> list[WindowEntry]:
        """Drop the trips expired at ``now_ns``; returns them, oldest first."""
        out: list[WindowEntry] = []
        while self._entries and now_ns >= self._entries[0].batch.captured_at_ns + self._config.max_age_ns:
            out.append(self._pop_oldest())
        return out

    def discard(self, keys: Iterable[TripKey]) -> None:
        """Take trips out of the window; they stay among the remembered keys."""
        gone = set(keys) & self._keys
        self._entries = [e for e in self._entries if e.batch.key not in gone]
        self._keys -= gone

    def next_expiry_ns(self) -> int | None:
        """When the oldest trip expires (``captured_at_ns + max_age_ns``); None when empty."""
        if not self._entries:
            return None
        return self._entries[0].batch.captured_at_ns + self._config.max_age_ns

    def _insert(self, entry: WindowEntry) -> None:
        keys = [e.order_key for e in self._entries]
        self._entries.insert(bisect.bisect(keys, entry.order_key), entry)
        self._keys.add(entry.batch.key)

    def _pop_oldest(self) -> WindowEntry:
        entry = self._entries.pop(0)
        self._keys.discard(entry.batch.key)
        return entry

    def _remember(self, key: TripKey) -> None:
        self._seen[key] = None
        self._seen.move_to_end(key)
        while len(self._seen) > self._config.seen_capacity:
            self._seen.popitem(last=False)

    def _touches(self, element: MapElement) -> bool:
        pts = element.points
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
