"""Per-trip evidence that an element exists: observed, missed, or not looked at.

The fuser's score says how much of the *window* supports an element; a map change needs
the *recent* trips to be heard. Evidence is taken from the window's trips themselves, so
it is the same whatever fuser produced the geometry:

* A trip *covers* an element when at least ``cover_share`` of the element's resampled
  points lie inside the trip's coverage ring (``LocalTrip.coverage_m``). A trip without a
  coverage ring covers every element (it claims to have looked everywhere). An element
  missing inside a trip's coverage is evidence that it is gone; outside it is no evidence
  at all.
* A covering trip *observes* an element when at least ``observe_share`` of the element's
  covered points lie within ``observe_distance_m`` of a piece of the same class reported
  by the trip (clipped to the tile, resampled like the element). Measuring point by point
  on the covered part makes a trip that saw the element in fragments, or shorter, still an
  observation, while a line 1.2 m away is not.

``evidence_matrix`` gives, per element and trip (oldest first), ``OBSERVED``, ``MISSED``
or ``UNCOVERED``; ``recent_evidence`` the flags of the most recent ``evidence_trips``
covering trips, newest last. The existence rules built on them are in ``hysteresis``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from numpy.typing import NDArray

from egcvmap_stream.domain import ElementClass, MapElement
from egcvmap_stream.updater.config import DiffConfig
from egcvmap_stream.updater.identity import ResampleCache, resampled_stack

Observations = dict[ElementClass, NDArray[np.float64]]  # class -> (M, n, 2) resampled pieces

OBSERVED = 1
MISSED = 0
UNCOVERED = -1


@dataclass(frozen=True, slots=True)
class TripEvidence:
    """One window trip as evidence: its resampled pieces by class, its coverage polygon."""

    observations: Observations
    coverage: shapely.Polygon | None

    @classmethod
    def of(cls, observations: Observations, coverage_m: NDArray[np.float64] | None) -> TripEvidence:
        """``coverage_m``: the trip's coverage ring in tile-local metres (None: unknown)."""
        area = None
        if coverage_m is not None and len(coverage_m) >= 3:
            polygon = shapely.make_valid(shapely.polygons(np.vstack([coverage_m, coverage_m[:1]])))
            shapely.prepare(polygon)
            area = polygon
        return cls(observations, area)


def nearest_vectors(
    points: NDArray[np.float64], polylines: NDArray[np.float64], closed: bool
) -> NDArray[np.float64]:
    """``(P, 2)``: from each point to its nearest point on any of ``polylines`` ``(B, Q, 2)``.

    Rows are inf when there is no polyline.
    """
    if len(polylines) == 0:
        return np.full((len(points), 2), np.inf)
    ends = np.roll(polylines, -1, axis=1) if closed else polylines[:, 1:]
    starts = polylines if closed else polylines[:, :-1]
    s = starts.reshape(-1, 2)
    v = ends.reshape(-1, 2) - s
    len2 = (v * v).sum(axis=1)
    r = points[:, None, :] - s[None]  # (P, S, 2)
    t = np.clip((r * v[None]).sum(axis=2) / np.where(len2 > 0, len2, 1.0)[None], 0.0, 1.0)
    off = t[..., None] * v[None] - r
    best = (off * off).sum(axis=2).argmin(axis=1)
    return off[np.arange(len(points)), best]


def point_to_polylines_min(
    points: NDArray[np.float64], polylines: NDArray[np.float64], closed: bool
) -> NDArray[np.float64]:
    """``(P,)``: each point's distance to the nearest of ``polylines`` ``(B, Q, 2)`` (inf if none)."""
    if len(polylines) == 0:
        return np.full(len(points), np.inf)
    return np.hypot(*nearest_vectors(points, polylines, closed).T)


@dataclass(frozen=True, slots=True)
class _Segments:
    """Polylines ``(B, Q, 2)`` as segments ``(B, S)``: starts, directions, ``|v|^2`` (1 if 0), boxes.

    The arrays hold the very values ``nearest_vectors`` computes, so distances measured
    on a subset of them are bit for bit the ones it measures.
    """

    sx: NDArray[np.float64]
    sy: NDArray[np.float64]
    vx: NDArray[np.float64]
    vy: NDArray[np.float64]
    den: NDArray[np.float64]
    boxes: NDArray[np.float64]  # (B, 4) [xmin, ymin, xmax, ymax] of each polyline's vertices

    @classmethod
    def of(cls, polylines: NDArray[np.float64], closed: bool) -> _Segments:
        ends = np.roll(polylines, -1, axis=1) if closed else polylines[:, 1:]
        starts = polylines if closed else polylines[:, :-1]
        v = ends - starts
        len2 = (v * v).sum(axis=2)
        boxes = np.concatenate([polylines.min(axis=1), polylines.max(axis=1)], axis=1)
        return cls(starts[..., 0], starts[..., 1], v[..., 0], v[..., 1],
                   np.where(len2 > 0, len2, 1.0), boxes)


def _within(boxes_a: NDArray[np.float64], boxes_b: NDArray[np.float64], radius: float) -> NDArray[np.bool_]:
    """``(A, B)``: box pairs that may hold points closer than ``radius`` (a superset: rounding slack)."""
    gap = radius * (1.0 + 1e-9) + 1e-9
    sep_x = np.maximum(boxes_a[:, None, 0] - boxes_b[None, :, 2], boxes_b[None, :, 0] - boxes_a[:, None, 2])
    sep_y = np.maximum(boxes_a[:, None, 1] - boxes_b[None, :, 3], boxes_b[None, :, 1] - boxes_a[:, None, 3])
    return (sep_x <= gap) & (sep_y <= gap)


def _nearest_among(
    points: NDArray[np.float64], near: NDArray[np.bool_], seg: _Segments
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """``nearest_vectors`` restricted to candidate polylines: ``(ox, oy)`` ``(G, m)``, ``(G,)`` any.

    ``points``: ``(G, m, 2)``, groups of points sharing the candidates ``near[g]`` (a
    ``(G, B)`` mask over ``seg``'s polylines). Among equally near segments the first in
    ``seg``'s order wins, as in ``nearest_vectors``: where the nearest of all segments is
    a candidate, the vector is the same, bit for bit. Groups without a candidate get
    zeros (and ``False``).
    """
    g, m = points.shape[:2]
    ox, oy, some = np.zeros((g, m)), np.zeros((g, m)), np.zeros(g, dtype=bool)
    gi, bi = np.nonzero(near)  # by group, then polyline: the segments' order within a group
    if len(gi) == 0:
        return ox, oy, some
    pts = points[gi]
    vx, vy = seg.vx[bi][:, None, :], seg.vy[bi][:, None, :]
    rx = pts[..., 0][..., None] - seg.sx[bi][:, None, :]  # (pairs, m, S)
    ry = pts[..., 1][..., None] - seg.sy[bi][:, None, :]
    t = np.clip((rx * vx + ry * vy) / seg.den[bi][:, None, :], 0.0, 1.0)
    px = t * vx - rx
    py = t * vy - ry
    d2 = px * px + py * py
    arg = d2.argmin(axis=2)[..., None]  # each pair's first nearest segment
    best = np.take_along_axis(d2, arg, axis=2)[..., 0]
    starts = np.flatnonzero(np.r_[True, gi[1:] != gi[:-1]])
    counts = np.diff(np.r_[starts, len(gi)])
    low = np.minimum.reduceat(best, starts, axis=0)
    pair = np.arange(len(gi))[:, None]
    # The group's first pair holding its nearest segment, per point.
    holds = best == np.repeat(low, counts, axis=0)
    first = np.minimum.reduceat(np.where(holds, pair, len(gi)), starts, axis=0)
    cols = np.arange(m)[None, :]
    groups = gi[starts]
    ox[groups] = np.take_along_axis(px, arg, axis=2)[..., 0][first, cols]
    oy[groups] = np.take_along_axis(py, arg, axis=2)[..., 0][first, cols]
    some[groups] = True
    return ox, oy, some


def trip_offset(
    observations: Observations, reference: Sequence[MapElement], config: DiffConfig
) -> NDArray[np.float64]:
    """The translation that best lays a trip's pieces onto the published map, metres.

    A trip's position error is mostly one offset shared by everything it saw (its GNSS
    bias), as large as the spacing of parallel lines, so evidence is read after undoing
    it. Three rounds of closest points, within ``align_radius_m``, half and a quarter of it:
    each piece point that close to a
    published same-class element pulls along its nearest-point vector ``v``; the step
    ``t`` solves ``(sum n n^T + eps I) t = sum v`` (``n = v / |v|``: only the offset across
    lines is measured, along a line it stays 0). Zero with fewer than ``align_min_points``
    such points, or without a published map.
    """
    return trip_offsets([observations], reference, config)[0]


def trip_offsets(
    observations: Sequence[Observations],
    reference: Sequence[MapElement],
    config: DiffConfig,
    cache: ResampleCache | None = None,
) -> list[NDArray[np.float64]]:
    """``trip_offset`` of each trip, all trips' points measured together in each round."""
    offsets = [np.zeros(2) for _ in observations]
    if not reference:
        return offsets
    lines = {cls: _Segments.of(resampled_stack([e for e in reference if e.cls is cls], config.resample_points,
                                               cache), cls.is_closed)
             for cls in {e.cls for e in reference}}
    active = list(range(len(observations)))
    for radius in (config.align_radius_m, config.align_radius_m / 2, config.align_radius_m / 4):
        pulls: list[dict[ElementClass, NDArray[np.float64]]] = [{} for _ in observations]
        for cls, seg in lines.items():
            members = [i for i in active if cls in observations[i]]
            if not members:
                continue
            parts = [observations[i][cls].reshape(-1, 2) + offsets[i] for i in members]
            pts = np.concatenate(parts)
            # A point's nearest segment closer than the radius lies on a line whose box is
            # that close; points without such a line pull nothing.
            near = _within(np.concatenate([pts, pts], axis=1), seg.boxes, radius)
            ox, oy, some = _nearest_among(pts[:, None, :], near, seg)
            vec = np.stack([ox[:, 0], oy[:, 0]], axis=1)
            keep = some & (np.hypot(*vec.T) < radius)
            bounds = np.cumsum([0] + [len(p) for p in parts])
            for i, a, b in zip(members, bounds[:-1], bounds[1:], strict=True):
                pulls[i][cls] = vec[a:b][keep[a:b]]
        still = []
        for i in active:
            vectors = [pulls[i][cls] for cls in observations[i] if cls in lines]
            v = np.concatenate(vectors) if vectors else np.zeros((0, 2))
            if len(v) < config.align_min_points:
                offsets[i] = np.zeros(2)
                continue
            norm = np.hypot(*v.T)
            n = v / np.where(norm > 0, norm, 1.0)[:, None]
            normal = n.T @ n + 1e-3 * len(v) * np.eye(2)
            offsets[i] = offsets[i] + np.linalg.solve(normal, v.sum(axis=0))
            still.append(i)
        active = still
    return offsets


def evidence_matrix(
    elements: Sequence[MapElement],
    trips: Sequence[TripEvidence],
    offsets: Sequence[NDArray[np.float64]],
    config: DiffConfig,
    distance_m: float | None = None,
) -> NDArray[np.int8]:
    """``(E, T)``: ``OBSERVED``, ``MISSED`` or ``UNCOVERED`` for each element and trip.

    ``distance_m``: the observation radius, ``observe_distance_m`` unless given.

    ``offsets[t]``: trip ``t``'s translation onto the published map (``trip_offset``),
    added to its pieces and coverage before reading them.
    """
    radius = config.observe_distance_m if distance_m is None else distance_m
    return evidence_matrices(elements, trips, offsets, config, (radius,))[0]


def evidence_matrices(
    elements: Sequence[MapElement],
    trips: Sequence[TripEvidence],
    offsets: Sequence[NDArray[np.float64]],
    config: DiffConfig,
    radii: Sequence[float],
    cache: ResampleCache | None = None,
) -> list[NDArray[np.int8]]:
    """``evidence_matrix`` for each radius of ``radii``: all elements and trips measured at once."""
    out = [np.full((len(elements), len(trips)), UNCOVERED, dtype=np.int8) for _ in radii]
    if not elements or not trips or not radii:
        return out
    reach = max(radii)
    stack = resampled_stack(elements, config.resample_points, cache)
    pts = stack[None] - np.asarray(offsets, dtype=np.float64)[:, None, None, :]  # (T, E, n, 2): trip frames
    inside = np.ones(pts.shape[:3], dtype=bool)
    for t, trip in enumerate(trips):
        if trip.coverage is not None:
            inside[t] = shapely.contains_xy(trip.coverage, pts[t, ..., 0], pts[t, ..., 1])
    covered = ~(inside.mean(axis=2) < config.cover_share)  # (T, E); all without a ring
    classes = [e.cls for e in elements]
    for cls in set(classes):
        of_cls = np.array([c is cls for c in classes])
        tt, ee = np.nonzero(covered & of_cls[None, :])
        if len(tt) == 0:
            continue
        have = [t for t, trip in enumerate(trips) if cls in trip.observations]
        has = np.zeros(len(trips), dtype=bool)
        has[have] = True
        for o in out:
            o[ee[~has[tt]], tt[~has[tt]]] = MISSED  # the trip reported nothing of the class
        tt, ee = tt[has[tt]], ee[has[tt]]
        if len(tt) == 0:
            continue
        pieces = [trips[t].observations[cls] for t in have]
        owner = np.repeat(np.array(have), [len(p) for p in pieces])
        seg = _Segments.of(np.concatenate(pieces), cls.is_closed)
        sub = pts[tt, ee]
        boxes = np.concatenate([sub.min(axis=1), sub.max(axis=1)], axis=1)
        near = _within(boxes, seg.boxes, reach) & (owner[None, :] == tt[:, None])
        ox, oy, some = _nearest_among(sub, near, seg)
        dist = np.where(some[:, None], np.hypot(ox, oy), np.inf)
        ins = inside[tt, ee]
        for o, radius in zip(out, radii, strict=True):
            share = (ins & (dist < radius)).sum(axis=1) / ins.sum(axis=1)
            o[ee, tt] = np.where(share >= config.observe_share, OBSERVED, MISSED)
    return out


def recent_evidence(row: NDArray[np.int8], config: DiffConfig) -> NDArray[np.int8]:
    """The flags of the most recent ``evidence_trips`` trips that covered the element."""
    covered = row[row != UNCOVERED]
    return covered[-config.evidence_trips :]


def explained_share(
    element: MapElement, others: Sequence[MapElement], config: DiffConfig, cache: ResampleCache | None = None
) -> float:
    """Share of ``element``'s points within ``explain_distance_m`` of a same-class one of ``others``."""
    same = [o for o in others if o.cls is element.cls]
    if not same:
        return 0.0
    pts = resampled_stack([element], config.resample_points, cache)[0]
    lines = resampled_stack(same, config.resample_points, cache)
    near = point_to_polylines_min(pts, lines, element.cls.is_closed) < config.explain_distance_m
    return float(near.mean())


def recent_shift(
    element: MapElement,
    row: NDArray[np.int8],
    trips: Sequence[TripEvidence],
    offsets: Sequence[NDArray[np.float64]],
    config: DiffConfig,
    cache: ResampleCache | None = None,
) -> NDArray[np.float64] | None:
    """Where the recent trips see ``element`` now: a translation, or None if they disagree.

    For each of the most recent ``evidence_trips`` covering trips (``row``), the median
    nearest-point vector from the element's points to the trip's same-class pieces (after
    the trip's offset), over the points with a piece within twice ``match_distance_m``. When
    every such trip has one and they all lie within ``observe_distance_m`` of their
    median, the median is returned: the paint moved by that much.
    """
    covering = np.flatnonzero(row != UNCOVERED)[-config.evidence_trips :]
    if len(covering) < config.evidence_trips:
        return None
    pts = resampled_stack([element], config.resample_points, cache)[0]
    shifts = []
    for t in covering.tolist():
        pieces = trips[t].observations.get(element.cls)
        if pieces is None:
            return None
        vec = nearest_vectors(pts - offsets[t], pieces, element.cls.is_closed)
        vec = vec[np.hypot(*vec.T) < 2 * config.match_distance_m]
        if len(vec) < max(2, int(config.observe_share * len(pts))):
            return None
        shifts.append(np.median(vec, axis=0))
    stacked = np.stack(shifts)
    middle = np.median(stacked, axis=0)
    if np.hypot(*(stacked - middle).T).max() >= config.observe_distance_m:
        return None
    return middle
