"""Clipping lines and rings to an axis-aligned box (the tile)."""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon, box

from egcvmap_stream.geometry.boxes import Box
from egcvmap_stream.geometry.points import (
    FloatArray,
    dedupe_consecutive,
    dedupe_consecutive_flat,
    split_rows,
)


def _lines_of(geom: shapely.Geometry) -> list[FloatArray]:
    if geom.is_empty:
        return []
    if isinstance(geom, LineString):
        return [np.asarray(geom.coords, dtype=np.float64)[:, :2]]
    parts: list[FloatArray] = []
    for g in getattr(geom, "geoms", []):
        parts.extend(_lines_of(g))
    return parts


def _rings_of(geom: shapely.Geometry) -> list[FloatArray]:
    if geom.is_empty:
        return []
    if isinstance(geom, Polygon):
        ring = shapely.get_coordinates(shapely.get_exterior_ring(geom))[:-1]
        return [ring] if len(ring) >= 3 else []
    parts: list[FloatArray] = []
    for g in getattr(geom, "geoms", []):
        parts.extend(_rings_of(g))
    return parts


def clip_polyline(points: FloatArray, bounds: Box, min_points: int = 2) -> list[FloatArray]:
    """Clip a polyline to an axis-aligned box; returns the inside pieces (maybe several).

    Segment by segment (Liang-Barsky), so the pieces keep the polyline's order and
    direction, a polyline inside the box comes back unchanged, and self-crossing or
    backtracking polylines lose nothing (an overlay would node and dissolve them).
    """
    return clip_polylines([points], bounds, min_points)[0]


def clip_polylines(lines: Sequence[FloatArray], bounds: Box, min_points: int = 2) -> list[list[FloatArray]]:
    """:func:`clip_polyline` of many polylines, their segments clipped in one pass."""
    out: list[list[FloatArray]] = [[] for _ in lines]
    if not lines:
        return out
    arrays = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in lines]
    flat, counts = dedupe_consecutive_flat(np.concatenate(arrays), np.array([len(p) for p in arrays]))
    usable_line = counts >= 2
    usable = np.flatnonzero(usable_line).tolist()
    if not usable:
        return out
    pts = flat[np.repeat(usable_line, counts)]
    sizes = counts[usable_line]
    first_point = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    # segment i joins pts[i] and pts[i + 1]; the joins between two lines are not segments
    seg_start = np.ones(len(pts) - 1, dtype=bool)
    seg_start[(first_point + sizes - 1)[:-1]] = False
    seg = np.flatnonzero(seg_start)
    line_of = np.repeat(np.arange(len(usable)), sizes - 1)
    start, delta = pts[seg], pts[seg + 1] - pts[seg]
    t_in = np.zeros(len(delta))
    t_out = np.ones(len(delta))
    visible = np.ones(len(delta), dtype=bool)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for axis, lo, hi in ((0, bounds[0], bounds[2]), (1, bounds[1], bounds[3])):
            # Inside means p * t <= q for both half-planes of this axis.
            for p, q in ((-delta[:, axis], start[:, axis] - lo), (delta[:, axis], hi - start[:, axis])):
                parallel = p == 0
                visible &= ~(parallel & (q < 0))
                ratio = q / p
                t_in = np.where(~parallel & (p < 0), np.maximum(t_in, ratio), t_in)
                t_out = np.where(~parallel & (p > 0), np.minimum(t_out, ratio), t_out)
    visible &= t_in <= t_out
    shown = np.flatnonzero(visible)
    if len(shown) == 0:
        return out
    t0, t1 = t_in[shown], t_out[shown]
    enter = np.where((t0 == 0)[:, None], start[shown], start[shown] + t0[:, None] * delta[shown])
    leave = np.where((t1 == 1)[:, None], pts[seg[shown] + 1], start[shown] + t1[:, None] * delta[shown])
    # A visible segment continues the current piece when it starts where the previous
    # segment of the same line left the box unclipped; otherwise it opens a new piece.
    before = shown - 1
    continues = (t0 == 0) & visible[before] & (t_out[before] == 1) & (line_of[before] == line_of[shown])
    continues[0] = False
    firsts = np.flatnonzero(~continues)
    # Piece k is enter[firsts[k]] then leave[firsts[k]:firsts[k + 1]]: all of them in one array.
    rows = np.empty((len(shown) + len(firsts), 2))
    at_enter = firsts + np.arange(len(firsts))
    is_enter = np.zeros(len(rows), dtype=bool)
    is_enter[at_enter] = True
    rows[is_enter] = enter[firsts]
    rows[~is_enter] = leave
    sizes = np.diff(np.append(at_enter, len(rows)))
    flat, kept = dedupe_consecutive_flat(rows, sizes)
    pieces = split_rows(_clamp(flat, bounds), kept)  # clamped row by row: as clamping each piece
    owners = [usable[k] for k in line_of[shown[firsts]].tolist()]
    for owner, piece in zip(owners, pieces, strict=True):
        if len(piece) >= min_points:
            out[owner].append(piece)
    return out


def clip_polygon(ring: FloatArray, bounds: Box) -> list[FloatArray]:
    """Clip a closed ring to an axis-aligned box; returns the inside rings (no closing point)."""
    pts = dedupe_consecutive(ring, closed=True)
    if len(pts) < 3:
        return []
    poly = shapely.polygons(pts)  # Polygon(pts), without its Python-level checks
    if not shapely.is_valid(poly):
        poly = shapely.make_valid(poly)
    clipped = shapely.intersection(poly, _box(bounds))
    rings = [dedupe_consecutive(r, closed=True) for r in _rings_of(clipped)]
    return [_clamp(r, bounds) for r in rings if len(r) >= 3]


@functools.lru_cache(maxsize=64)
def _box(bounds: Box) -> shapely.Geometry:
    """``box(*bounds)``, made once per box (a geometry is immutable)."""
    return box(*bounds)


def clip_element(points: FloatArray, closed: bool, bounds: Box) -> list[FloatArray]:
    return clip_polygon(points, bounds) if closed else clip_polyline(points, bounds)


def clip_elements(
    elements: Sequence[FloatArray], closed: Sequence[bool], bounds: Box
) -> list[list[FloatArray]]:
    """:func:`clip_element` of many lines and rings: the lines in one :func:`clip_polylines` pass;
    a ring inside the box comes back as it is (not re-noded), the others by :func:`clip_polygon`."""
    lines = [k for k, c in enumerate(closed) if not c]
    out: list[list[FloatArray]] = [[] for _ in elements]
    for k, pieces in zip(lines, clip_polylines([elements[k] for k in lines], bounds), strict=True):
        out[k] = pieces
    for k in (k for k, c in enumerate(closed) if c):
        ring = np.asarray(elements[k], dtype=np.float64)
        inside = ((ring[:, 0] >= bounds[0]) & (ring[:, 0] <= bounds[2])
                  & (ring[:, 1] >= bounds[1]) & (ring[:, 1] <= bounds[3]))
        out[k] = [ring] if inside.all() else clip_polygon(ring, bounds)
    return out


def _clamp(points: FloatArray, bounds: Box) -> FloatArray:
    # shapely's intersection can land a hair outside the box through rounding.
    out = np.asarray(points, dtype=np.float64).copy()
    np.clip(out[:, 0], bounds[0], bounds[2], out=out[:, 0])
    np.clip(out[:, 1], bounds[1], bounds[3], out=out[:, 1])
    return out
