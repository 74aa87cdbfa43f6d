"""The evidence rule written out plainly, element by element and trip by trip.

``updater.evidence`` and ``updater.publication`` must match them bit for bit: their vectorised
``evidence_matrices`` and ``trip_offsets``, and ``recent_shift``, only skip work that cannot
change a result.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.domain import MapElement
from egcvmap_stream.geometry.segments import nearest_vectors, nearest_vectors_each, point_to_polylines_min
from egcvmap_stream.updater.evidence import (
    MISSED,
    OBSERVED,
    UNCOVERED,
    EvidenceConfig,
    Observations,
    TripEvidence,
)
from egcvmap_stream.updater.identity import resampled_stack
from egcvmap_stream.updater.publication import PublicationConfig


def trip_offset(
    observations: Observations, reference: Sequence[MapElement], config: EvidenceConfig, n: int
) -> NDArray[np.float64]:
    """``evidence.trip_offset``: every piece point against every published segment."""
    offset = np.zeros(2)
    if not reference:
        return offset
    by_cls = {cls: resampled_stack([e for e in reference if e.cls is cls], n)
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
        unit = v / np.where(norm > 0, norm, 1.0)[:, None]
        normal = unit.T @ unit + 1e-3 * len(v) * np.eye(2)
        offset = offset + np.linalg.solve(normal, v.sum(axis=0))
    return offset


def trip_offsets(
    observations: Sequence[Observations],
    reference: Sequence[MapElement],
    config: EvidenceConfig,
    n: int,
    cache: object = None,
) -> list[NDArray[np.float64]]:
    """``evidence.trip_offsets`` (``cache`` ignored), one trip after another."""
    return [trip_offset(o, reference, config, n) for o in observations]


def evidence_matrix(
    elements: Sequence[MapElement],
    trips: Sequence[TripEvidence],
    offsets: Sequence[NDArray[np.float64]],
    config: EvidenceConfig,
    n: int,
    distance_m: float | None = None,
) -> NDArray[np.int8]:
    """``evidence.evidence_matrix``: each element against each trip, every segment."""
    out = np.full((len(elements), len(trips)), UNCOVERED, dtype=np.int8)
    if not elements or not trips:
        return out
    radius = config.observe_distance_m if distance_m is None else distance_m
    stack = resampled_stack(elements, n)
    for t, trip in enumerate(trips):
        for e, element in enumerate(elements):
            pts = stack[e] - offsets[t]  # the element in the trip's own frame
            inside = trip.covers(pts)
            closed = element.cls.is_closed
            ring = np.vstack([stack[e], stack[e][:1]]) if closed else stack[e]
            length = float(np.hypot(*np.diff(ring, axis=0).T).sum())
            if inside.mean() * length < min(config.sight_length_m, config.cover_share * length) - 1e-9:
                continue  # too little of it looked at to have been seen
            pts = pts[inside]
            pieces = trip.observations.get(element.cls)
            if pieces is None:
                out[e, t] = MISSED
                continue
            near = point_to_polylines_min(pts, pieces, element.cls.is_closed) < radius
            out[e, t] = OBSERVED if near.mean() >= config.observe_share else MISSED
    return out


def evidence_matrices(
    elements: Sequence[MapElement],
    trips: Sequence[TripEvidence],
    offsets: Sequence[NDArray[np.float64]],
    config: EvidenceConfig,
    n: int,
    radii: Sequence[float],
    cache: object = None,
) -> list[NDArray[np.int8]]:
    """``evidence.evidence_matrices`` (``cache`` ignored), one radius after another."""
    return [evidence_matrix(elements, trips, offsets, config, n, r) for r in radii]


def match_one_to_one(
    previous: Sequence[MapElement], current: Sequence[MapElement], max_distance_m: float, n: int
) -> list[tuple[int, int, float]]:
    """``identity.match_one_to_one`` with every pair's distances measured."""
    from scipy.optimize import linear_sum_assignment

    from egcvmap_stream.geometry.segments import point_to_polyline_mean

    pairs: list[tuple[int, int, float]] = []
    classes = sorted({e.cls for e in previous} & {e.cls for e in current}, key=lambda c: c.value)
    for cls in classes:
        idx_prev = [i for i, e in enumerate(previous) if e.cls is cls]
        idx_cur = [j for j, e in enumerate(current) if e.cls is cls]
        a = resampled_stack([previous[i] for i in idx_prev], n)
        b = resampled_stack([current[j] for j in idx_cur], n)
        a_to_b = point_to_polyline_mean(a, b, cls.is_closed)
        b_to_a = point_to_polyline_mean(b, a, cls.is_closed).T
        chamfer = (a_to_b + b_to_a) / 2.0
        feasible = np.minimum(a_to_b, b_to_a) < max_distance_m
        rows, cols = linear_sum_assignment(np.where(feasible, chamfer, 1e9))
        for r, c in zip(rows.tolist(), cols.tolist(), strict=True):
            if feasible[r, c]:
                pairs.append((idx_prev[r], idx_cur[c], float(chamfer[r, c])))
    pairs.sort(key=lambda p: p[1])
    return pairs


def recent_shift(
    element: MapElement,
    row: NDArray[np.int8],
    trips: Sequence[TripEvidence],
    offsets: Sequence[NDArray[np.float64]],
    config: PublicationConfig,
    n: int,
    cache: object = None,
) -> NDArray[np.float64] | None:
    """``publication.recent_shift`` measuring every piece of each trip, near or not (``cache`` ignored)."""
    covering = np.flatnonzero(row != UNCOVERED)[-config.evidence_trips :]
    if len(covering) < config.evidence_trips:
        return None
    pts = resampled_stack([element], n)[0]
    closed = element.cls.is_closed
    tangent = np.roll(pts, -1, axis=0) - np.roll(pts, 1, axis=0) if closed else np.gradient(pts, axis=0)
    tangent = tangent / np.maximum(np.hypot(*tangent.T), 1e-12)[:, None]
    need = max(2, int(np.ceil(config.shift_share * len(pts))))
    rows = np.arange(len(pts))
    shifts = []
    for t in covering.tolist():
        pieces = trips[t].observations.get(element.cls)
        if pieces is None:
            continue
        vec = nearest_vectors_each(pts - offsets[t], pieces, closed)
        dist = np.hypot(vec[..., 0], vec[..., 1])
        across = np.abs((vec * tangent[:, None, :]).sum(axis=2)) < config.move_distance_m
        in_place = (across & (dist < config.move_distance_m)).any(axis=1)
        candidate = across & (dist >= config.move_distance_m) & (dist < config.shift_reach_m)
        nearest = np.where(candidate, dist, np.inf).argmin(axis=1)
        displaced = candidate[rows, nearest]
        if displaced.sum() < need or in_place.sum() > displaced.sum():
            continue
        shifts.append(np.median(vec[rows[displaced], nearest[displaced]], axis=0))
    if len(shifts) < config.shift_trips:
        return None
    stacked = np.stack(shifts)
    middle = np.median(stacked, axis=0)
    agree = np.hypot(*(stacked - middle).T) < config.shift_agree_m
    if agree.sum() < config.shift_trips:
        return None
    return np.median(stacked[agree], axis=0)
