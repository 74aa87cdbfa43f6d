"""Clipping lines and rings to an axis-aligned box (the tile)."""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np
import shapely
from numpy.typing import NDArray
from shapely.geometry import LineString, Polygon, box

from egcvmap_stream.geometry.boxes import Box
from egcvmap_stream.geometry.clip_kernels import clip_lines_compiled
from egcvmap_stream.geometry.points import (
    FloatArray,
    dedupe_consecutive,
    dedupe_consecutive_flat,
    gather_runs,
    run_starts,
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
    sizes = np.fromiter(map(len, arrays), np.int64, len(arrays))
    pieces, piece_sizes, owner = clip_polylines_flat(np.concatenate(arrays), sizes, bounds, min_points)
    for line, piece in zip(owner.tolist(), split_rows(pieces, piece_sizes), strict=True):
        out[line].append(piece)
    return out


def clip_polylines_flat(
    pts: FloatArray, sizes: NDArray[np.int64], bounds: Box, min_points: int = 2
) -> tuple[FloatArray, NDArray[np.int64], NDArray[np.int64]]:
    """:func:`clip_polylines` of the polylines ``pts`` ``(N, 2)`` holds one after another
    (``sizes`` points each), kept flat: the pieces one after another, each's count of points
    and the line it comes from (the lines' pieces in the lines' order). One compiled pass
    (``clip_kernels``), bit for bit :func:`clip_polylines_reference`."""
    x_lo, y_lo, x_hi, y_hi = bounds
    return clip_lines_compiled(np.ascontiguousarray(pts, dtype=np.float64), sizes.astype(np.int64),
                               float(x_lo), float(y_lo), float(x_hi), float(y_hi), int(min_points))


def clip_polylines_reference(
    pts: FloatArray, sizes: NDArray[np.int64], bounds: Box, min_points: int = 2
) -> tuple[FloatArray, NDArray[np.int64], NDArray[np.int64]]:
    """:func:`clip_polylines_flat` in numpy, every segment of every line at once (Liang-Barsky)."""
    none = np.zeros((0, 2)), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    flat, counts = dedupe_consecutive_flat(pts, sizes)
    usable_line = counts >= 2
    usable = usable_line.nonzero()[0]
    if len(usable) == 0:
        return none
    pts = flat[usable_line.repeat(counts)]
    sizes = counts[usable_line]
    ends = sizes.cumsum()
    # segment i joins pts[i] and pts[i + 1]; the joins between two lines are not segments
    seg_start = np.ones(len(pts) - 1, dtype=bool)
    seg_start[ends[:-1] - 1] = False
    seg = seg_start.nonzero()[0]
    line_of = np.arange(len(usable)).repeat(sizes - 1)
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
    shown = visible.nonzero()[0]
    if len(shown) == 0:
        return none
    t0, t1 = t_in[shown], t_out[shown]
    enter = np.where((t0 == 0)[:, None], start[shown], start[shown] + t0[:, None] * delta[shown])
    leave = np.where((t1 == 1)[:, None], pts[seg[shown] + 1], start[shown] + t1[:, None] * delta[shown])
    # A visible segment continues the current piece when it starts where the previous
    # segment of the same line left the box unclipped; otherwise it opens a new piece.
    before = shown - 1
    continues = (t0 == 0) & visible[before] & (t_out[before] == 1) & (line_of[before] == line_of[shown])
    continues[0] = False
    firsts = (~continues).nonzero()[0]
    # Piece k is enter[firsts[k]] then leave[firsts[k]:firsts[k + 1]]: all of them in one array.
    rows = np.empty((len(shown) + len(firsts), 2))
    at_enter = firsts + np.arange(len(firsts))
    is_enter = np.zeros(len(rows), dtype=bool)
    is_enter[at_enter] = True
    rows[is_enter] = enter[firsts]
    rows[~is_enter] = leave
    piece_sizes = np.empty(len(at_enter), dtype=np.int64)
    piece_sizes[:-1] = at_enter[1:] - at_enter[:-1]
    piece_sizes[-1] = len(rows) - at_enter[-1]
    flat, kept = dedupe_consecutive_flat(rows, piece_sizes)
    clamped = _clamp(flat, bounds)  # row by row: as clamping each piece
    long_enough = kept >= min_points
    return clamped[long_enough.repeat(kept)], kept[long_enough], usable[line_of[shown[firsts]]][long_enough]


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


def clip_polygons(rings: Sequence[FloatArray], bounds: Box) -> list[list[FloatArray]]:
    """:func:`clip_polygon` of many rings: the polygons built, tested, repaired and intersected
    with the box by one vectorised shapely call each (GEOS runs on every polygon as on it
    alone, so the pieces are the same)."""
    distinct = [dedupe_consecutive(ring, closed=True) for ring in rings]
    usable = [k for k, pts in enumerate(distinct) if len(pts) >= 3]
    out: list[list[FloatArray]] = [[] for _ in rings]
    if not usable:
        return out
    sizes = np.array([len(distinct[k]) for k in usable])
    polygons = shapely.polygons(shapely.linearrings(
        np.concatenate([distinct[k] for k in usable]), indices=np.repeat(np.arange(len(usable)), sizes)
    ))
    invalid = ~shapely.is_valid(polygons)
    if invalid.any():
        polygons[invalid] = shapely.make_valid(polygons[invalid])
    for k, clipped in zip(usable, shapely.intersection(polygons, _box(bounds)).tolist(), strict=True):
        pieces = [dedupe_consecutive(r, closed=True) for r in _rings_of(clipped)]
        out[k] = [_clamp(r, bounds) for r in pieces if len(r) >= 3]
    return out


def clip_element(points: FloatArray, closed: bool, bounds: Box) -> list[FloatArray]:
    return clip_polygon(points, bounds) if closed else clip_polyline(points, bounds)


def clip_elements(
    pts: FloatArray, sizes: NDArray[np.int64], closed: NDArray[np.bool_], bounds: Box
) -> tuple[FloatArray, NDArray[np.int64], NDArray[np.int64]]:
    """:func:`clip_element` of the lines and rings ``pts`` ``(N, 2)`` holds one after another
    (``sizes`` points each, rings where ``closed``): the pieces one after another, each's count
    of points and the element it comes from (the elements' pieces in the elements' order). The
    lines are clipped in one :func:`clip_polylines_flat` pass; a ring inside the box comes back
    as it is (not re-noded), the others by :func:`clip_polygon`."""
    line_rows = (~closed).repeat(sizes)
    pieces, piece_sizes, owner = clip_polylines_flat(pts[line_rows], sizes[~closed], bounds)
    owner = (~closed).nonzero()[0][owner]
    rings = closed.nonzero()[0]
    if len(rings) == 0:
        return pieces, piece_sizes, owner
    outside = ~((pts[:, 0] >= bounds[0]) & (pts[:, 0] <= bounds[2])
                & (pts[:, 1] >= bounds[1]) & (pts[:, 1] <= bounds[3]))
    element_of_row = np.arange(len(sizes)).repeat(sizes)
    across = np.bincount(element_of_row[outside], minlength=len(sizes)) > 0
    begin = run_starts(sizes)
    ring_pieces = [pieces]
    ring_owner = [owner]
    for k in rings.tolist():
        ring = pts[begin[k] : begin[k + 1]]
        clipped = clip_polygon(ring, bounds) if across[k] else [ring]
        ring_pieces.extend(clipped)
        ring_owner.append(np.full(len(clipped), k, dtype=np.int64))
    owner = np.concatenate(ring_owner)
    piece_sizes = np.concatenate([piece_sizes, np.fromiter(map(len, ring_pieces[1:]), np.int64)])
    # the rings' pieces placed among the lines', in the elements' order
    order = np.argsort(owner, kind="stable")
    piece_begin = run_starts(piece_sizes)[:-1]
    rows, _ = gather_runs(np.concatenate(ring_pieces), piece_begin[order], piece_sizes[order])
    return rows, piece_sizes[order], owner[order]


def _clamp(points: FloatArray, bounds: Box) -> FloatArray:
    # shapely's intersection can land a hair outside the box through rounding.
    out = np.asarray(points, dtype=np.float64).copy()
    np.clip(out[:, 0], bounds[0], bounds[2], out=out[:, 0])
    np.clip(out[:, 1], bounds[1], bounds[3], out=out[:, 1])
    return out
