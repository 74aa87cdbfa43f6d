"""The view's metric frame: Web-Mercator scaled to metres at the origin's latitude. Pure.

Web-Mercator is the frame z19 tiles are square in, so tile outlines are exact
axis-aligned squares and neighbours share edges. Scaling by ``cos(lat0)`` makes one unit
about one metre near the origin; x grows east, y grows north.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from egcvmap_stream.domain import FloatArray
from egcvmap_stream.tiles import MAX_MERCATOR_LAT, TileFrame, tile_bounds_lonlat

EARTH_RADIUS_M = 6378137.0


def _mercator_y(lat_deg: FloatArray | float) -> FloatArray:
    lat = np.radians(np.clip(lat_deg, -MAX_MERCATOR_LAT, MAX_MERCATOR_LAT))
    return np.asarray(np.log(np.tan(np.pi / 4.0 + lat / 2.0)), dtype=np.float64)


@dataclass(frozen=True, slots=True)
class ViewFrame:
    """East/north view metres around ``(lon0, lat0)``."""

    lon0: float
    lat0: float

    @classmethod
    def at_tile(cls, tile: str) -> ViewFrame:
        frame = TileFrame(tile).frame
        return cls(frame.lon0, frame.lat0)

    @property
    def scale(self) -> float:
        """View metres per radian of Web-Mercator."""
        return EARTH_RADIUS_M * math.cos(math.radians(self.lat0))

    def project(self, lonlat: FloatArray) -> FloatArray:
        """``(N, 2)`` lon/lat degrees -> ``(N, 2)`` view metres."""
        ll = np.asarray(lonlat, dtype=np.float64).reshape(-1, 2)
        out = np.empty_like(ll)
        out[:, 0] = np.radians(ll[:, 0] - self.lon0) * self.scale
        out[:, 1] = (_mercator_y(ll[:, 1]) - _mercator_y(self.lat0)) * self.scale
        return out

    def unproject(self, xy: FloatArray) -> FloatArray:
        """``(N, 2)`` view metres -> lon/lat degrees."""
        pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        out = np.empty_like(pts)
        out[:, 0] = self.lon0 + np.degrees(pts[:, 0] / self.scale)
        merc = pts[:, 1] / self.scale + _mercator_y(self.lat0)
        out[:, 1] = np.degrees(2.0 * np.arctan(np.exp(merc)) - np.pi / 2.0)
        return out

    def tile_outline(self, tile: str) -> tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)`` of a z19 tile in view metres."""
        west, south, east, north = tile_bounds_lonlat(tile)
        corners = self.project(np.array([[west, south], [east, north]]))
        return (float(corners[0, 0]), float(corners[0, 1]), float(corners[1, 0]), float(corners[1, 1]))
