"""Per-trip evidence that an element exists: observed, missed, or not looked at.

The fuser's score says how much of the *window* supports an element; a map change needs
the *recent* trips to be heard. Evidence is taken from the window's trips themselves, so
it is the same whatever fuser produced the geometry:

* A trip *covers* an element when the part of the element inside the trip's coverage
  (``LocalTrip.coverage_m``; without a ring, estimated from where the trip's own pieces
  lie, as the classical fuser estimates it: ``coverage.Coverage``) is at least
  ``min(sight_length_m, cover_share * length)`` long; ``pass_weights`` gives the covered
  share, the weight of the pass in the existence test (``existence``): a trip that looked
  at a part of an element says little about the rest of it. An element missing inside a
  trip's coverage is evidence that it is gone; outside it is no evidence at all.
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

from egcvmap_stream.coverage import Coverage
from egcvmap_stream.domain import ElementClass, LocalTrip, MapElement, TileExtent
from egcvmap_stream.geometry.boxes import boxes_near
from egcvmap_stream.geometry.segments import (
    SegmentIndex,
    displaced_points,
    point_to_polylines_min,
)
from egcvmap_stream.updater.config import DiffConfig
from egcvmap_stream.updater.identity import ResampleCache, resampled_stack

Observations = dict[ElementClass, NDArray[np.float64]]  # class -> (M, n, 2) resampled pieces

OBSERVED = 1
MISSED = 0
UNCOVERED = -1


@dataclass(frozen=True, slots=True)
class TripEvidence:
    """One window trip as evidence: its resampled pieces by class, where it looked.

    ``coverage``: the trip's coverage polygon, its estimated coverage raster, or None for
    evidence built by hand that looked everywhere.
    """

    observations: Observations
    coverage: shapely.Polygon | Coverage | None

    @classmethod
    def of(cls, observations: Observations, coverage_m: NDArray[np.float64] | None) -> TripEvidence:
        """``coverage_m``: the trip's coverage ring in tile-local metres (None: everywhere)."""
        area = None
        if coverage_m is not None and len(coverage_m) >= 3:
            polygon = shapely.make_valid(shapely.polygons(np.vstack([coverage_m, coverage_m[:1]])))
            shapely.prepare(polygon)
            area = polygon
        return cls(observations, area)

    @classmethod
    def of_trip(
        cls, observations: Observations, coverage_m: NDArray[np.float64] | None, extent: TileExtent,
        config: DiffConfig,
    ) -> TripEvidence:
        """The trip's ring when it sent one, else its coverage estimated from its own pieces."""
        if coverage_m is not None and len(coverage_m) >= 3:
            return cls.of(observations, coverage_m)
        stacks = [p for p in observations.values() if len(p)]
        samples = [(np.zeros(len(p), dtype=np.intp), p) for p in stacks]
        trip = LocalTrip("", "", 0, ())  # Coverage.build reads only its coverage_m (none)
        raster = Coverage.build([trip], samples, extent, config.coverage_cell_m, config.coverage_dilate_m)
        return cls(observations, raster)

    def covers(self, points: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Whether each of ``points`` ``(..., 2)`` lies where the trip looked."""
        if self.coverage is None:
            return np.ones(points.shape[:-1], dtype=bool)
        if isinstance(self.coverage, Coverage):
            return self.coverage.covered(points.reshape(-1, 2))[0].reshape(points.shape[:-1])
        return shapely.contains_xy(self.coverage, points[..., 0], points[..., 1])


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
    lines = {cls: SegmentIndex.of(resampled_stack([e for e in reference if e.cls is cls],
                                                  config.resample_points, cache), cls.is_closed)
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
            # A point's nearest segment closer than the radius lies on a line (and in a unit)
            # whose box is that close: the index measures only those; points without pull nothing.
            x, y = pts[:, 0], pts[:, 1]
            point = np.repeat(np.arange(len(x)), len(seg.boxes))
            line = np.tile(np.arange(len(seg.boxes)), len(x))
            ox, oy, found = seg.nearest(x, y, point, line, radius)
            vec = np.stack([ox, oy], axis=1)
            keep = found & (np.hypot(*vec.T) < radius)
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
    inside = _inside(pts, trips)
    covered = _covering(inside, stack, elements, config)  # (T, E)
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
        seg = SegmentIndex.of(np.concatenate(pieces), cls.is_closed)
        sub = pts[tt, ee]  # (G, n, 2)
        boxes = np.concatenate([sub.min(axis=1), sub.max(axis=1)], axis=1)
        group, piece = np.nonzero(boxes_near(boxes, seg.boxes, reach) & (owner[None, :] == tt[:, None]))
        m = sub.shape[1]
        x, y = sub[..., 0].ravel(), sub[..., 1].ravel()
        point = (group[:, None] * m + np.arange(m)[None, :]).ravel()  # each point of each pair
        piece = np.repeat(piece, m)
        ox, oy, found = seg.nearest(x, y, point, piece, reach)
        dist = np.where(found, np.hypot(ox, oy), np.inf).reshape(sub.shape[:2])
        ins = inside[tt, ee]
        for o, radius in zip(out, radii, strict=True):
            share = (ins & (dist < radius)).sum(axis=1) / np.maximum(ins.sum(axis=1), 1)
            o[ee, tt] = np.where(share >= config.observe_share, OBSERVED, MISSED)
    return out


def pass_weights(
    elements: Sequence[MapElement],
    trips: Sequence[TripEvidence],
    offsets: Sequence[NDArray[np.float64]],
    config: DiffConfig,
    cache: ResampleCache | None = None,
) -> NDArray[np.float64]:
    """``(E, T)``: each covering pass's weight, the covered share of the element; 0 if not covering."""
    out = np.zeros((len(elements), len(trips)))
    if not elements or not trips:
        return out
    stack = resampled_stack(elements, config.resample_points, cache)
    pts = stack[None] - np.asarray(offsets, dtype=np.float64)[:, None, None, :]
    inside = _inside(pts, trips)
    return np.where(_covering(inside, stack, elements, config), inside.mean(axis=2), 0.0).T


def _inside(pts: NDArray[np.float64], trips: Sequence[TripEvidence]) -> NDArray[np.bool_]:
    """``(T, E, n)``: which of each element's points (in each trip's frame) the trip looked at."""
    return np.stack([trip.covers(pts[t]) for t, trip in enumerate(trips)])


def _covering(
    inside: NDArray[np.bool_], stack: NDArray[np.float64], elements: Sequence[MapElement], config: DiffConfig
) -> NDArray[np.bool_]:
    """``(T, E)``: passes whose covered part is at least ``min(sight_length_m, cover_share * length)``."""
    closed = np.array([e.cls.is_closed for e in elements])
    seg = np.hypot(*np.moveaxis(np.diff(stack, axis=1), 2, 0)).sum(axis=1)
    wrap = np.hypot(*(stack[:, 0] - stack[:, -1]).T)
    length = seg + np.where(closed, wrap, 0.0)  # (E,)
    share = inside.mean(axis=2)
    need = np.minimum(config.sight_length_m, config.cover_share * length)
    return share * length >= need[None, :] - 1e-9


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
    """Where the recent trips see ``element`` now: a translation, or None if they do not agree.

    Each of the most recent ``evidence_trips`` covering trips (``row``) is read point by
    point on the element's resampled points (after the trip's offset): a point sees the
    element *in place* when a same-class piece lies across from it (nearest vector along
    the element's direction under ``move_distance_m``) closer than ``move_distance_m``,
    *displaced* when the nearest such piece lies between ``move_distance_m`` and
    ``shift_reach_m``. A trip sees the element displaced when at least ``observe_share``
    of the points are displaced and no more are in place; its displacement is the median
    nearest-point vector of the displaced points. Old paint still faintly seen where the
    element was leaves its in-place points to a few trips, which then still count, so a
    repainted line is followed without all trips missing the old one. When at least
    ``shift_trips`` trips see it displaced within ``observe_distance_m`` of their median,
    the median of those is returned.
    """
    covering = np.flatnonzero(row != UNCOVERED)[-config.evidence_trips :]
    if len(covering) < config.evidence_trips:
        return None
    pts = resampled_stack([element], config.resample_points, cache)[0]
    closed = element.cls.is_closed
    tangent = np.roll(pts, -1, axis=0) - np.roll(pts, 1, axis=0) if closed else np.gradient(pts, axis=0)
    tangent = tangent / np.maximum(np.hypot(*tangent.T), 1e-12)[:, None]
    need = max(2, int(np.ceil(config.observe_share * len(pts))))
    shifts = []
    for t in covering.tolist():
        pieces = trips[t].observations.get(element.cls)
        if pieces is None:
            continue
        local = pts - offsets[t]
        # Only pieces within shift_reach_m can be in place or displaced; the others change
        # nothing (each piece is measured on its own, in order), so they are not measured.
        box = np.concatenate([local.min(axis=0), local.max(axis=0)])[None]
        near = boxes_near(box, np.concatenate([pieces.min(axis=1), pieces.max(axis=1)], axis=1),
                       config.shift_reach_m)[0]
        if not near.any():
            continue  # nothing within reach: not seen displaced
        # Across, not along: a dash ending near a point's gap is not a displaced line.
        in_place, displaced, vec = displaced_points(local, tangent, pieces[near], closed,
                                                    config.move_distance_m, config.shift_reach_m)
        if displaced.sum() < need or in_place.sum() > displaced.sum():
            continue
        shifts.append(np.median(vec[displaced], axis=0))
    if len(shifts) < config.shift_trips:
        return None
    stacked = np.stack(shifts)
    middle = np.median(stacked, axis=0)
    agree = np.hypot(*(stacked - middle).T) < config.observe_distance_m
    if agree.sum() < config.shift_trips:
        return None
    return np.median(stacked[agree], axis=0)
