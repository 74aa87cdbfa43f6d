"""Web-Mercator z19 tiles addressed by quadkey, regions (z12), shards, tile-local metres, trip splitting.

A *shard* is what one worker may serve: a quadkey prefix of 12 to 19 digits, i.e. a z12
region or any smaller square inside one (down to a single z19 tile).

Pure. A tile's local frame is east/north metres with the origin at the tile centre,
computed on the WGS84 ellipsoid with the radii of curvature at the centre latitude: a
linear map, so the lon/lat round trip is exact to rounding, and across a ~60 m tile its
scale error against geodesic distance is far below 0.1 %.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from numpy.typing import NDArray
from shapely.geometry import LineString, Point, Polygon

from egcvmap_stream.domain import FloatArray, MapElement, TileExtent, Trip, TripBatch
from egcvmap_stream.errors import InvalidTile
from egcvmap_stream.geometry import Box, clip_element, clip_polygon, dedupe_consecutive

TILE_ZOOM = 19
REGION_ZOOM = 12
MAX_MERCATOR_LAT = 85.05112878

_WGS84_A = 6378137.0
_WGS84_F = 1 / 298.257223563
_WGS84_E2 = _WGS84_F * (2 - _WGS84_F)

_TILE_RE = re.compile(r"[0-3]{19}")
_REGION_RE = re.compile(r"[0-3]{12}")
_SHARD_RE = re.compile(r"[0-3]{12,19}")


def is_tile_key(value: object) -> bool:
    return isinstance(value, str) and _TILE_RE.fullmatch(value) is not None


def is_region_key(value: object) -> bool:
    return isinstance(value, str) and _REGION_RE.fullmatch(value) is not None


def validate_tile(value: object, field: str = "tile") -> str:
    """Return ``value`` if it is a z19 quadkey (19 digits 0-3), else raise ``InvalidTile``."""
    if not is_tile_key(value):
        raise InvalidTile(field, f"not a z{TILE_ZOOM} quadkey (19 digits 0-3): {value!r:.40}")
    assert isinstance(value, str)
    return value


def is_shard_key(value: object) -> bool:
    return isinstance(value, str) and _SHARD_RE.fullmatch(value) is not None


def validate_shard(value: object, field: str = "shard") -> str:
    """Return ``value`` if it is a quadkey prefix of 12 to 19 digits 0-3 (a shard), else raise."""
    if not is_shard_key(value):
        raise InvalidTile(field, f"not a z{REGION_ZOOM}-z{TILE_ZOOM} quadkey prefix (12 to 19 digits 0-3): "
                                 f"{value!r:.40}")
    assert isinstance(value, str)
    return value


def in_shard(tile: str, shard: str) -> bool:
    """Whether ``tile`` (a z19 tile, or a shard) lies in ``shard``: its quadkey starts with the shard's."""
    return tile.startswith(shard)


def outermost_shards(shards: Sequence[str]) -> tuple[str, ...]:
    """``shards`` without repeats and without those inside another one, in their given order."""
    unique = tuple(dict.fromkeys(shards))
    return tuple(s for s in unique if not any(o != s and in_shard(s, o) for o in unique))


def region_of(tile: str) -> str:
    """The z12 ancestor (sharding unit) of a z19 tile."""
    return validate_tile(tile)[:REGION_ZOOM]


def tile_xy_to_quadkey(x: int, y: int, zoom: int = TILE_ZOOM) -> str:
    digits = []
    for i in range(zoom, 0, -1):
        mask = 1 << (i - 1)
        digits.append(str((1 if x & mask else 0) + (2 if y & mask else 0)))
    return "".join(digits)


def quadkey_to_tile_xy(quadkey: str) -> tuple[int, int, int]:
    """``quadkey`` -> ``(x, y, zoom)``."""
    x = y = 0
    zoom = len(quadkey)
    for i, ch in enumerate(quadkey):
        mask = 1 << (zoom - i - 1)
        d = ord(ch) - 48
        if d & 1:
            x |= mask
        if d & 2:
            y |= mask
    return x, y, zoom


def lonlat_to_tile_xy(lon: float, lat: float, zoom: int = TILE_ZOOM) -> tuple[int, int]:
    lat = min(max(lat, -MAX_MERCATOR_LAT), MAX_MERCATOR_LAT)
    n = 1 << zoom
    fx = (lon + 180.0) / 360.0 * n
    s = math.sin(math.radians(lat))
    fy = (0.5 - math.log((1 + s) / (1 - s)) / (4 * math.pi)) * n
    return min(max(math.floor(fx), 0), n - 1), min(max(math.floor(fy), 0), n - 1)


def tile_of(lon: float, lat: float) -> str:
    """The z19 tile containing ``(lon, lat)``."""
    return tile_xy_to_quadkey(*lonlat_to_tile_xy(lon, lat))


def _pixel_to_lonlat(fx: float, fy: float, zoom: int) -> tuple[float, float]:
    n = 1 << zoom
    lon = fx / n * 360.0 - 180.0
    lat = math.degrees(math.atan(math.sinh(math.pi * (1 - 2 * fy / n))))
    return lon, lat


def tile_bounds_lonlat(quadkey: str) -> tuple[float, float, float, float]:
    """``(west, south, east, north)`` in degrees."""
    x, y, zoom = quadkey_to_tile_xy(quadkey)
    west, north = _pixel_to_lonlat(x, y, zoom)
    east, south = _pixel_to_lonlat(x + 1, y + 1, zoom)
    return west, south, east, north


def neighbours(quadkey: str) -> list[str]:
    """The up to 8 tiles around ``quadkey`` at the same zoom."""
    x, y, zoom = quadkey_to_tile_xy(quadkey)
    n = 1 << zoom
    out = []
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if (dx or dy) and 0 <= y + dy < n:
                out.append(tile_xy_to_quadkey((x + dx) % n, y + dy, zoom))
    return out


@dataclass(frozen=True, slots=True)
class LocalFrame:
    """East/north metres around an origin ``(lon0, lat0)`` (a local tangent plane)."""

    lon0: float
    lat0: float

    @property
    def _scale(self) -> tuple[float, float]:
        phi = math.radians(self.lat0)
        w = math.sqrt(1 - _WGS84_E2 * math.sin(phi) ** 2)
        prime_vertical = _WGS84_A / w
        meridian = _WGS84_A * (1 - _WGS84_E2) / w**3
        return prime_vertical * math.cos(phi) * math.pi / 180.0, meridian * math.pi / 180.0

    def to_local(self, lonlat: NDArray[np.float64]) -> NDArray[np.float64]:
        """``(..., 2)`` lon/lat degrees -> east/north metres."""
        sx, sy = self._scale
        ll = np.asarray(lonlat, dtype=np.float64)
        out = np.empty_like(ll)
        out[..., 0] = (ll[..., 0] - self.lon0) * sx
        out[..., 1] = (ll[..., 1] - self.lat0) * sy
        return out

    def to_lonlat(self, points_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """``(..., 2)`` east/north metres -> lon/lat degrees."""
        sx, sy = self._scale
        pm = np.asarray(points_m, dtype=np.float64)
        out = np.empty_like(pm)
        out[..., 0] = pm[..., 0] / sx + self.lon0
        out[..., 1] = pm[..., 1] / sy + self.lat0
        return out


@dataclass(frozen=True, slots=True)
class TileFrame:
    """A z19 tile with its local metric frame (origin at the tile's centre)."""

    quadkey: str

    def __post_init__(self) -> None:
        validate_tile(self.quadkey)

    @property
    def bounds_lonlat(self) -> tuple[float, float, float, float]:
        return tile_bounds_lonlat(self.quadkey)

    @property
    def frame(self) -> LocalFrame:
        x, y, zoom = quadkey_to_tile_xy(self.quadkey)
        # Centre in Mercator (the tile's own centre), not the lon/lat midpoint.
        lon_c, lat_c = _pixel_to_lonlat(x + 0.5, y + 0.5, zoom)
        return LocalFrame(lon_c, lat_c)

    @property
    def bounds_m(self) -> tuple[float, float, float, float]:
        """The tile's corners in its local frame ``(xmin, ymin, xmax, ymax)``."""
        west, south, east, north = self.bounds_lonlat
        corners = self.frame.to_local(np.array([[west, south], [east, north]]))
        return float(corners[0, 0]), float(corners[0, 1]), float(corners[1, 0]), float(corners[1, 1])

    def context_bounds_m(self, margin_m: float = 5.0) -> Box:
        """The tile's box in its local frame, grown by ``margin_m`` on every side."""
        xmin, ymin, xmax, ymax = self.bounds_m
        return xmin - margin_m, ymin - margin_m, xmax + margin_m, ymax + margin_m

    def extent(self, margin_m: float = 5.0) -> TileExtent:
        """The square fusion extent: the tile's larger side, plus a context margin."""
        xmin, ymin, xmax, ymax = self.bounds_m
        return TileExtent(size_m=max(xmax - xmin, ymax - ymin), margin_m=margin_m)

    def to_local(self, lonlat: NDArray[np.float64]) -> NDArray[np.float64]:
        return self.frame.to_local(lonlat)

    def to_lonlat(self, points_m: NDArray[np.float64]) -> NDArray[np.float64]:
        return self.frame.to_lonlat(points_m)

    @property
    def region(self) -> str:
        return self.quadkey[:REGION_ZOOM]


def tiles_in_box(west: float, south: float, east: float, north: float) -> list[str]:
    """Every z19 tile meeting the lon/lat box, sorted by quadkey (no antimeridian wrap)."""
    x0, y0 = lonlat_to_tile_xy(west, north)
    x1, y1 = lonlat_to_tile_xy(east, south)
    return sorted(
        tile_xy_to_quadkey(x, y) for y in range(min(y0, y1), max(y0, y1) + 1) for x in range(x0, x1 + 1)
    )


def context_box_lonlat(quadkey: str, margin_m: float = 5.0) -> Box:
    """The tile grown by ``margin_m`` (in its local frame) as a lon/lat box ``(w, s, e, n)``."""
    frame = TileFrame(quadkey)
    xmin, ymin, xmax, ymax = frame.context_bounds_m(margin_m)
    corners = frame.to_lonlat(np.array([[xmin, ymin], [xmax, ymax]]))
    return float(corners[0, 0]), float(corners[0, 1]), float(corners[1, 0]), float(corners[1, 1])


def _lonlat_geometry(points_lonlat: FloatArray, closed: bool) -> shapely.Geometry:
    pts = dedupe_consecutive(points_lonlat, closed)
    if len(pts) == 1:
        return Point(pts[0])
    if closed and len(pts) >= 3:
        poly = Polygon(pts)
        return poly if poly.is_valid else shapely.make_valid(poly)
    return LineString(pts)


def _candidate_tiles(points_lonlat: FloatArray, closed: bool, margin_m: float) -> list[str]:
    """Tiles whose context box (the tile grown by ``margin_m``) meets the element, sorted."""
    west, south = points_lonlat.min(axis=0)
    east, north = points_lonlat.max(axis=0)
    # Degrees per metre are largest at the box's most poleward latitude; 1.1 x for safety.
    far_lat = min(max(abs(south), abs(north)), MAX_MERCATOR_LAT)
    sx, sy = LocalFrame(0.0, far_lat)._scale
    dlon, dlat = 1.1 * margin_m / sx, 1.1 * margin_m / sy
    tiles = tiles_in_box(
        max(west - dlon, -180.0),
        max(south - dlat, -MAX_MERCATOR_LAT),
        min(east + dlon, 180.0),
        min(north + dlat, MAX_MERCATOR_LAT),
    )
    if len(tiles) <= 4:
        return tiles
    boxes = np.array([context_box_lonlat(t, margin_m) for t in tiles]) + _BOX_SLACK_DEG
    hits = shapely.intersects(_lonlat_geometry(points_lonlat, closed), shapely.box(*boxes.T))
    return [t for t, hit in zip(tiles, hits, strict=True) if hit]


#: Grows prefilter boxes by about 0.1 mm so rounding never drops a tile the clip would keep.
_BOX_SLACK_DEG = np.array([-1e-9, -1e-9, 1e-9, 1e-9])


def _largest_ring(rings: list[FloatArray]) -> FloatArray | None:
    def area(ring: FloatArray) -> float:
        x, y = ring[:, 0], ring[:, 1]
        return abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))) / 2.0

    return max(rings, key=area) if rings else None


def split_trip(trip: Trip, margin_m: float = 5.0) -> list[TripBatch]:
    """Split a WGS84 trip into per-tile batches, sorted by tile quadkey.

    Every element is clipped to every z19 tile it crosses, each tile grown by the context
    margin ``margin_m`` (clipped in that tile's local metric frame, then converted back to
    lon/lat); a polyline leaving and re-entering a tile gives several pieces. The trip's
    coverage ring is clipped the same way (where the clip falls apart into several rings,
    the largest is kept, so coverage is never over-claimed). A tile with coverage but no
    elements still gets a batch: it is evidence that elements there are gone.
    """
    if margin_m < 0 or not math.isfinite(margin_m):
        raise ValueError(f"margin_m must be finite and >= 0, got {margin_m}")
    by_tile: dict[str, list[MapElement]] = {}
    for element in trip.elements:
        if len(element.points):
            for tile in _candidate_tiles(element.points, element.cls.is_closed, margin_m):
                by_tile.setdefault(tile, []).append(element)
    coverage = trip.coverage if trip.coverage is not None and len(trip.coverage) >= 3 else None
    candidates = set(by_tile)
    if coverage is not None:
        candidates.update(_candidate_tiles(coverage, True, margin_m))
    batches = []
    for tile in sorted(candidates):
        frame = TileFrame(tile)
        bounds = frame.context_bounds_m(margin_m)
        pieces: list[MapElement] = []
        for element in by_tile.get(tile, ()):
            for piece in clip_element(frame.to_local(element.points), element.cls.is_closed, bounds):
                pieces.append(element.with_points(frame.to_lonlat(piece)))
        tile_coverage = None
        if coverage is not None:
            ring = _largest_ring(clip_polygon(frame.to_local(coverage), bounds))
            tile_coverage = None if ring is None else frame.to_lonlat(ring)
        if pieces or tile_coverage is not None:
            batches.append(
                TripBatch(
                    vehicle_id=trip.vehicle_id,
                    trip_id=trip.trip_id,
                    tile=tile,
                    captured_at_ns=trip.captured_at_ns,
                    elements=tuple(pieces),
                    condition=trip.condition,
                    coverage=tile_coverage,
                )
            )
    return batches
