"""Plain, frozen values a tile updater exposes: counters, its latest version, its snapshot.

``UpdaterState`` is everything a restarted updater needs to continue exactly where the
snapshot was taken: the same window, duplicates still recognised, the next version
number, the same element ids and pending work. It holds domain values only (trip batches
as received, local-metre elements), so a store encodes it with the wire codec.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from egcvmap_stream.domain import MapElement, TripBatch, TripKey
from egcvmap_stream.updater.existence import Existence
from egcvmap_stream.updater.triggers import Pending
from egcvmap_stream.updater.window import WindowBatches


@dataclass(frozen=True, slots=True)
class UpdaterCounters:
    """Per-tile event counts since the tile was first created (kept across restores)."""

    accepted: int = 0
    duplicate_trip: int = 0
    stale_trip: int = 0
    outside_tile: int = 0
    future_trip: int = 0
    expired: int = 0
    evicted: int = 0
    fusions_requested: int = 0
    fusions_completed: int = 0
    fusions_failed: int = 0
    published: int = 0
    unchanged_fusions: int = 0
    elements_added: int = 0
    elements_removed: int = 0
    elements_modified: int = 0


@dataclass(frozen=True, slots=True)
class PublishedState:
    """The latest published version of a tile in tile-local metres.

    ``elements_m``: sorted by ``element_id``, points whole millimetres (as metres), scores
    multiples of 1e-4: the exact values the content hash covers. ``standard_errors_m``:
    aligned with ``elements_m``, each geometry's positional standard error when it was set
    (the hysteresis compares later fusions against it). ``existence``: aligned with
    ``elements_m``, each element's existence test after every trip the tile received
    (empty in states stored before the test was kept: each element then counts as
    accepted). ``tested_trips``: the trips of the fused window behind this version, which
    the tests have taken in (a later fusion advances them by the others only).
    ``held_m``, ``held_existence``: fused elements under test but not published (not yet
    accepted, or removed because their test rejected them), with their tests, kept while
    the fuser still proposes them. They are not published; the content hash omits them.
    """

    version: int
    parent_version: int | None
    created_at_ns: int
    trip_ids: tuple[str, ...]
    fuser: str
    model_id: str
    content_hash: str
    elements_m: tuple[MapElement, ...]
    standard_errors_m: tuple[float, ...]
    existence: tuple[Existence, ...] = ()
    tested_trips: tuple[TripKey, ...] = ()
    held_m: tuple[MapElement, ...] = ()
    held_existence: tuple[Existence, ...] = ()

    def __post_init__(self) -> None:
        if len(self.standard_errors_m) != len(self.elements_m):
            raise ValueError("standard_errors_m must align with elements_m")
        if self.existence and len(self.existence) != len(self.elements_m):
            raise ValueError("existence must align with elements_m")
        if len(self.held_existence) != len(self.held_m):
            raise ValueError("held_existence must align with held_m")


@dataclass(frozen=True, slots=True)
class UpdaterState:
    """A snapshot of one tile's updater (``TileUpdater.snapshot``).

    ``window``: the admitted batches, oldest first, exactly as received (WGS84); from
    ``TileUpdater.snapshot`` a ``WindowBatches`` (each made when read), from a store a tuple.
    ``seen``: the remembered accepted trip keys, oldest first (from ``TileUpdater.snapshot``
    a ``RememberedKeys``, packed; from a store a tuple). ``latest``: the latest
    published version, None before the first. ``pending``: unfused changes (a fusion in
    flight when the snapshot was taken counts as unfused, so the restored updater asks for
    it again). ``next_request_id``: the id the next fusion request gets.
    """

    tile: str
    window: Sequence[TripBatch] = ()
    seen: Sequence[TripKey] = ()
    latest: PublishedState | None = None
    pending: Pending = field(default_factory=Pending)
    next_request_id: int = 1
    counters: UpdaterCounters = field(default_factory=UpdaterCounters)

    @property
    def version(self) -> int:
        """The latest published version, 0 before the first."""
        return 0 if self.latest is None else self.latest.version

    @property
    def window_keys(self) -> tuple[TripKey, ...]:
        """The window's trip keys, oldest first (without making its batches)."""
        if isinstance(self.window, WindowBatches):
            return self.window.keys
        return tuple(b.key for b in self.window)
