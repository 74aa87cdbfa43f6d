"""Fuse a window; when the fusion fails, find the trips it cannot fuse and fuse the rest.

A fusion that raises would otherwise be retried on the same window for as long as the
guilty trip stays in it (up to the window's maximum age): the tile would freeze. So a
fusion that fails again (the owner retries a first failure as it is: it may be transient)
is tried again without one trip at a time, newest first (the newest trip is
the likeliest cause: the window fused before it came); failing that, each trip alone, and
the rest without every trip that fails alone. The trips left out are *quarantined*: the
owner drops them from the window and reports them. At most ``2 W + 1`` further fusions for
a window of ``W`` trips, and none at all while fusions succeed.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

from egcvmap_stream.domain import LocalTrip, MapElement, TileExtent
from egcvmap_stream.fusion.base import Fuser

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class Fused:
    """A window's fusion: ``elements_m`` of the trips not in ``quarantined`` (indices into the
    window), None when no subset could be found that fuses; ``error``: the first failure."""

    elements_m: list[MapElement] | None
    error: str | None
    quarantined: tuple[int, ...] = ()


def _attempt(fuser: Fuser, trips: Sequence[LocalTrip], extent: TileExtent) -> list[MapElement] | str:
    try:
        return list(fuser.fuse(trips, extent))
    except Exception as exc:  # MemoryError included: the failure is what is being looked for
        return f"{type(exc).__name__}: {exc!s:.300}"


def fuse_or_quarantine(fuser: Fuser, trips: Sequence[LocalTrip], extent: TileExtent,
                       isolate: bool = True) -> Fused:
    """Fuse ``trips``; on failure and with ``isolate``, the fusion of the most of them that
    fuses (see module doc)."""
    first = _attempt(fuser, trips, extent)
    if not isinstance(first, str):
        return Fused(first, None)
    if not isolate:
        return Fused(None, first)
    if len(trips) < 2:
        return Fused(None, first) if not trips else _without(fuser, trips, extent, (0,), first)
    for i in reversed(range(len(trips))):
        rest = _attempt(fuser, [t for k, t in enumerate(trips) if k != i], extent)
        if not isinstance(rest, str):
            return Fused(rest, first, (i,))
    failing = tuple(i for i, t in enumerate(trips) if isinstance(_attempt(fuser, [t], extent), str))
    if not failing:
        return Fused(None, first)
    return _without(fuser, trips, extent, failing, first)


def _without(fuser: Fuser, trips: Sequence[LocalTrip], extent: TileExtent, left_out: tuple[int, ...],
             error: str) -> Fused:
    rest = _attempt(fuser, [t for k, t in enumerate(trips) if k not in left_out], extent)
    if isinstance(rest, str):
        return Fused(None, error)
    return Fused(rest, error, left_out)
