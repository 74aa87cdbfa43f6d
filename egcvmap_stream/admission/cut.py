"""A decoded trip batch made fit for its tile's window before the updater sees it.

An element is valid on the wire anywhere on Earth; a batch is about one tile. So each
element reaching beyond the tile plus its context margin (``WindowConfig.margin_m``) is
cut to that box, as vehicles cut their trips (``tiles.split_trip``): what a tile keeps,
and what every later fusion of it works on, is bounded by the tile's size, not by what a
sender chose to send. Elements inside the box (every honest one) are kept as they are, so
cutting changes nothing for them. A batch whose elements all lie outside, or whose cut
would give more pieces than a batch may hold, is refused as ``outside_tile``.
"""

from __future__ import annotations

import functools

import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.domain import FloatArray, MapElement, TripBatch
from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.geometry import Box, clip_element
from egcvmap_stream.limits import MAX_ELEMENTS
from egcvmap_stream.protocol import Reason
from egcvmap_stream.tiles import TileFrame

#: Slack beyond the margin before an element is cut, metres: a vehicle's own cut, converted
#: to lon/lat and back, lands a hair outside the box, and must not be cut again.
CUT_SLACK_M = 0.01
#: How far inside the box, metres, the lon/lat pre-check's box lies: far more than the
#: rounding of the conversion to metres, so a point it passes is inside the box in metres.
_SURELY_INSIDE_M = 1e-6


@functools.lru_cache(maxsize=1024)
def _frame(tile: str) -> TileFrame:
    return TileFrame(tile)


@functools.lru_cache(maxsize=4096)
def _surely_inside_lonlat(tile: str, margin_m: float) -> tuple[FloatArray, FloatArray]:
    """``(lower, upper)`` lon/lat corners of a box just inside the cut's box (the conversion
    to metres is linear in each coordinate, so its corners are the box's)."""
    frame = _frame(tile)
    xmin, ymin, xmax, ymax = frame.context_bounds_m(margin_m + CUT_SLACK_M)
    corners = frame.to_lonlat(np.array([[xmin + _SURELY_INSIDE_M, ymin + _SURELY_INSIDE_M],
                                        [xmax - _SURELY_INSIDE_M, ymax - _SURELY_INSIDE_M]]))
    return corners[0], corners[1]


def cut_to_tile(batch: TripBatch, margin_m: float) -> TripBatch:
    """``batch`` with every element cut to its tile grown by ``margin_m``; raises
    ``InvalidMessage`` (``outside_tile``) when nothing is left or too many pieces are."""
    if not batch.elements:
        return batch
    lonlat = np.concatenate([e.points for e in batch.elements])
    lower, upper = _surely_inside_lonlat(batch.tile, margin_m)
    if bool(((lonlat >= lower) & (lonlat <= upper)).all()):  # the common case: one pass, in degrees
        return batch
    frame = _frame(batch.tile)
    bounds = frame.context_bounds_m(margin_m + CUT_SLACK_M)
    local = frame.to_local(lonlat)
    inside = _inside(local, bounds)
    if bool(inside.all()):
        return batch
    out: list[MapElement] = []
    start = 0
    for element in batch.elements:
        end = start + len(element.points)
        if bool(inside[start:end].all()):
            out.append(element)
        else:
            pieces = clip_element(local[start:end], element.cls.is_closed, bounds)
            out.extend(element.with_points(frame.to_lonlat(piece)) for piece in pieces)
            if len(out) > MAX_ELEMENTS:
                raise InvalidMessage("elements", f"cut to tile {batch.tile} and its {margin_m:g} m margin "
                                     f"they give more than {MAX_ELEMENTS} pieces", reason=Reason.OUTSIDE_TILE)
        start = end
    if not out:
        raise InvalidMessage("elements", f"no element inside tile {batch.tile} and its {margin_m:g} m margin",
                             reason=Reason.OUTSIDE_TILE)
    return TripBatch(batch.vehicle_id, batch.trip_id, batch.tile, batch.captured_at_ns, tuple(out),
                     batch.condition, batch.coverage, batch.sent_at_ns)


def _inside(points_m: FloatArray, bounds: Box) -> NDArray[np.bool_]:
    xmin, ymin, xmax, ymax = bounds
    x, y = points_m[:, 0], points_m[:, 1]
    return (x >= xmin) & (x <= xmax) & (y >= ymin) & (y <= ymax)
