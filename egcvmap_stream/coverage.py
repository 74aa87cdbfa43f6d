"""Where each trip looked: per-trip rasters of observed area, known or estimated (pure)."""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from numpy.typing import NDArray
from scipy.ndimage import binary_dilation

from egcvmap_stream.domain import FloatArray, LocalTrip, TileExtent

#: What a rasterised ring is keyed by: the grid (origin, cell, size) and the ring's dtype,
#: shape and bytes, so equal keys mean the same inputs to shapely, bit for bit.
_RingKey = tuple[float, float, int, str, tuple[int, ...], bytes]


class RingRasters:
    """A bounded memo of rasterised coverage rings (least recently used goes first).

    A trip stays in a tile's window for several fusions and its ring does not change, so
    its raster is computed once. Keyed by the ring's content, not the array's identity: a
    hit returns what rasterising the ring again would (``Coverage.build`` with and without
    the memo agree). Shared by a fuser's threads without a lock: each step is one operation
    on the ordered dict, so at worst two threads rasterise the same ring, and the memo holds
    at most one ring per thread beyond ``capacity`` for a moment.
    """

    def __init__(self, capacity: int = 64) -> None:
        if capacity < 1:
            raise ValueError("capacity: must be >= 1")
        self.capacity = capacity
        self._grids: OrderedDict[_RingKey, NDArray[np.bool_]] = OrderedDict()

    def __len__(self) -> int:
        return len(self._grids)

    def raster(self, ring: FloatArray, origin: float, cell: float, size: int) -> NDArray[np.bool_]:
        """``(size, size)``: the cells whose centres lie inside ``ring`` (read-only)."""
        key = (origin, cell, size, ring.dtype.str, ring.shape, ring.tobytes())
        grid = self._grids.pop(key, None)
        if grid is None:
            grid = _rasterised(ring, origin, cell, size)
            grid.flags.writeable = False
        self._grids[key] = grid  # the most recently used last
        while len(self._grids) > self.capacity:
            try:
                self._grids.popitem(last=False)
            except KeyError:  # another thread emptied it meanwhile
                break
        return grid


def _rasterised(ring: FloatArray, origin: float, cell: float, size: int) -> NDArray[np.bool_]:
    """The cells of a ``size`` x ``size`` grid whose centres lie inside ``ring``."""
    centres = origin + (np.arange(size) + 0.5) * cell
    xs, ys = np.meshgrid(centres, centres)  # grid[row=y, col=x]
    polygon = shapely.make_valid(shapely.Polygon(ring))
    return np.asarray(shapely.contains_xy(polygon, xs, ys))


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
        rasters: RingRasters | None = None,
    ) -> Coverage:
        """Rasterise each trip's ``coverage_m`` ring, or, where a trip has none, estimate it:
        the cells holding its elements' points, dilated by ``dilate_m``. ``samples``: pairs
        of (trip index of each element ``(E,)``, element points ``(E, P, 2)``). ``rasters``:
        rings rasterised before, kept there for the next fusion."""
        cell = cell_m
        half = extent.size_m / 2.0 + extent.margin_m + dilate_m
        size = math.ceil(2.0 * half / cell)
        origin = -half
        grids = np.zeros((len(trips), size, size), dtype=bool)
        estimated = np.zeros(len(trips), dtype=bool)
        for t, trip in enumerate(trips):
            if trip.coverage_m is not None and len(trip.coverage_m) >= 3:
                ring = trip.coverage_m
                grids[t] = (_rasterised(ring, origin, cell, size) if rasters is None
                            else rasters.raster(ring, origin, cell, size))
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
