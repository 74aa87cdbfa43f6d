"""Where each trip looked: per-trip rasters of observed area, known or estimated (pure).

A trip's ring is the area GEOS makes of it (``ring_polygon``), tested by the compiled
point-in-ring kernels (:mod:`egcvmap_stream.geometry.ring_inside_kernels`): each fusion
rasterises its window's rings afresh, in a row-by-row scan, without a polygon or a memo;
GEOS decides only the rings the kernels cannot prove simple and the points within rounding
of a ring's boundary.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from numpy.typing import NDArray
from scipy.ndimage import binary_dilation

from egcvmap_stream.domain import FloatArray, LocalTrip, TileExtent
from egcvmap_stream.geometry.ring_inside_kernels import (
    AMBIGUOUS,
    INSIDE,
    ring_grid_compiled,
    ring_points_compiled,
)


def ring_polygon(ring: FloatArray) -> shapely.Geometry:
    """The polygon GEOS makes of ``ring``, repaired where it crosses or touches itself."""
    return shapely.make_valid(shapely.Polygon(ring))


def ring_contains(ring: FloatArray, points: FloatArray) -> NDArray[np.bool_]:
    """Whether each of ``points`` ``(..., 2)`` lies strictly inside ``ring``: exactly
    ``shapely.contains_xy(ring_polygon(ring), x, y)``, without making the polygon where the
    compiled test decides (a simple ring, points off its boundary's rounding)."""
    flat = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
    flags = ring_points_compiled(np.ascontiguousarray(ring, dtype=np.float64), flat)
    inside = flags == INSIDE
    ask = flags == AMBIGUOUS
    if ask.any():
        inside[ask] = shapely.contains_xy(ring_polygon(ring), flat[ask, 0], flat[ask, 1])
    return inside.reshape(points.shape[:-1])


def _rasterised(ring: FloatArray, centres: FloatArray) -> NDArray[np.bool_]:
    """The cells of the square grid of cell ``centres`` (per row and column) whose centres lie
    inside ``ring`` (``ring_contains``)."""
    flags = ring_grid_compiled(np.ascontiguousarray(ring, dtype=np.float64), centres)
    grid = flags == INSIDE
    rows, cols = np.nonzero(flags == AMBIGUOUS)
    if len(rows):  # grid[row=y, col=x]
        grid[rows, cols] = shapely.contains_xy(ring_polygon(ring), centres[cols], centres[rows])
    return grid


@dataclass(frozen=True, slots=True)
class Coverage:
    """Per trip, a boolean raster of the area it observed, in tile-local metres."""

    grids: NDArray[np.bool_]  # (T, H, W)
    origin: float
    cell: float

    @staticmethod
    def build(
        trips: Sequence[LocalTrip],
        samples: Sequence[tuple[NDArray[np.intp], FloatArray]],
        extent: TileExtent,
        cell_m: float,
        dilate_m: float,
    ) -> Coverage:
        """Rasterise each trip's ``coverage_m`` ring, or, where a trip has none, estimate it:
        the cells holding its elements' points, dilated by ``dilate_m``. ``samples``: pairs
        of (trip index of each element ``(E,)``, element points ``(E, P, 2)``)."""
        cell = cell_m
        half = extent.size_m / 2.0 + extent.margin_m + dilate_m
        size = math.ceil(2.0 * half / cell)
        origin = -half
        grids = np.zeros((len(trips), size, size), dtype=bool)
        estimated = np.zeros(len(trips), dtype=bool)
        centres = (origin + (np.arange(size) + 0.5) * cell).astype(np.float64)
        for t, trip in enumerate(trips):
            if trip.coverage_m is not None and len(trip.coverage_m) >= 3:
                grids[t] = _rasterised(trip.coverage_m, centres)
            else:
                estimated[t] = True
        for trip_of, stack in samples if estimated.any() else ():  # every trip sent its ring
            for t in np.unique(trip_of):
                if not estimated[t]:
                    continue
                pts = stack[trip_of == t].reshape(-1, 2)
                col = np.clip(((pts[:, 0] - origin) / cell).astype(int), 0, size - 1)
                row = np.clip(((pts[:, 1] - origin) / cell).astype(int), 0, size - 1)
                grids[t, row, col] = True
        if estimated.any():
            r = round(dilate_m / cell)
            yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
            disk = (xx**2 + yy**2) <= r * r
            grids[estimated] = binary_dilation(grids[estimated], structure=disk[None])
        return Coverage(grids, origin, cell)

    def covered(self, points: FloatArray) -> NDArray[np.bool_]:
        """``(T, N)``: which trips cover each of ``points`` (``(N, 2)``)."""
        size = self.grids.shape[1]
        col = ((points[:, 0] - self.origin) / self.cell).astype(int)
        row = ((points[:, 1] - self.origin) / self.cell).astype(int)
        inside = (col >= 0) & (col < size) & (row >= 0) & (row < size)
        out = np.zeros((len(self.grids), len(points)), dtype=bool)
        out[:, inside] = self.grids[:, row[inside], col[inside]]
        return out

    def observers(self, points: FloatArray, min_fraction: float) -> NDArray[np.bool_]:
        """``(T,)``: which trips cover at least ``min_fraction`` of ``points``."""
        return self.covered(points).sum(axis=1) >= min_fraction * len(points)
