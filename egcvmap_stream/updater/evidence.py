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
from egcvmap_stream.updater.identity import resampled_stack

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
    offset = np.zeros(2)
    if not reference:
        return offset
    by_cls = {cls: resampled_stack([e for e in reference if e.cls is cls], config.resample_points)
              for cls in {e.cls for e in reference}}
    for radius in (config.align_radius_m, config.align_radius_m / 2, config.align_radius_m / 4):
        vectors = []
        for cls, pieces in observations.items():
            lines = by_cls.get(cls)
            if lines is None:
                continue
            vec = nearest_vectors(pieces.reshape(-1, 2) + offset, lines, cls.is_closed)
            vectors.append(vec[np.hypot(*vec.T) < radius])
        v = np.concatenate(vectors) if vectors else np.zeros((0, 2))
        if len(v) < config.align_min_points:
            return np.zeros(2)
        norm = np.hypot(*v.T)
        n = v / np.where(norm > 0, norm, 1.0)[:, None]
        normal = n.T @ n + 1e-3 * len(v) * np.eye(2)
        offset = offset + np.linalg.solve(normal, v.sum(axis=0))
    return offset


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
    out = np.full((len(elements), len(trips)), UNCOVERED, dtype=np.int8)
    if not elements or not trips:
        return out
    radius = config.observe_distance_m if distance_m is None else distance_m
    stack = resampled_stack(elements, config.resample_points)
    for t, trip in enumerate(trips):
        for e, element in enumerate(elements):
            pts = stack[e] - offsets[t]  # the element in the trip's own frame
            if trip.coverage is not None:
                inside = shapely.contains_xy(trip.coverage, pts[:, 0], pts[:, 1])
                if inside.mean() < config.cover_share:
                    continue
                pts = pts[inside]
            pieces = trip.observations.get(element.cls)
            if pieces is None:
                out[e, t] = MISSED
                continue
            near = point_to_polylines_min(pts, pieces, element.cls.is_closed) < radius
            out[e, t] = OBSERVED if near.mean() >= config.observe_share else MISSED
    return out


def recent_evidence(row: NDArray[np.int8], config: DiffConfig) -> NDArray[np.int8]:
    """The flags of the most recent ``evidence_trips`` trips that covered the element."""
    covered = row[row != UNCOVERED]
    return covered[-config.evidence_trips :]


def explained_share(
    element: MapElement, others: Sequence[MapElement], config: DiffConfig
) -> float:
    """Share of ``element``'s points within ``explain_distance_m`` of a same-class one of ``others``."""
    same = [o for o in others if o.cls is element.cls]
    if not same:
        return 0.0
    pts = resampled_stack([element], config.resample_points)[0]
    lines = resampled_stack(same, config.resample_points)
    near = point_to_polylines_min(pts, lines, element.cls.is_closed) < config.explain_distance_m
    return float(near.mean())


def recent_shift(
    element: MapElement,
    row: NDArray[np.int8],
    trips: Sequence[TripEvidence],
    offsets: Sequence[NDArray[np.float64]],
    config: DiffConfig,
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
    pts = resampled_stack([element], config.resample_points)[0]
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
