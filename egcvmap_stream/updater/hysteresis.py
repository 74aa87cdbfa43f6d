"""From a fused map and the previous version to the next version's elements, without churn.

Steps, for a fused result (tile-local metres) against the previous version's elements:

1. Quantise: points to whole millimetres, consecutive duplicates dropped (elements left
   with fewer than their class's ``min_points`` are dropped), scores to 1e-4.
2. Candidates: fused elements with ``score >= keep_min_score`` (a ``None`` score counts
   as 1).
3. Ids: candidates are matched one to one to previous elements of the same class when
   one lies along the other within ``match_distance_m`` (``identity.match_one_to_one``);
   a pair's *distance* is their symmetric polyline Chamfer distance.
4. Existence hysteresis: a matched candidate stays (its score is at least the keep
   threshold); an unmatched candidate is added only at ``score >= add_min_score`` and gets
   a new id ``<tile>-<version>-<n>``, ``n`` counting new elements in fused order; an
   unmatched previous element is removed.
5. Geometric hysteresis: a matched candidate whose distance to its previous element is
   below its positional tolerance, and that is no refinement (below), is *unchanged* (the
   previous element is carried over verbatim: geometry, score and support); otherwise it
   is *modified* (new geometry, score and support, same id).

Standard error of a fused element ``f`` (``standard_errors``): each window trip's
elements of ``f``'s class are clipped to the tile (``extent.bounds_m``) and resampled; the
trip's offset ``d_i`` is the smallest, over its pieces, mean distance from the piece's
resampled points to ``f``'s polyline; a trip observes ``f`` when ``d_i <
match_distance_m``. With ``m`` observing trips, ``sigma = sqrt(sum d_i^2 / max(m - 1, 1))``
(each ``d_i`` is one trip's deviation from the fused estimate) and ``se = sigma /
sqrt(n)``, ``n = clip(f.support, 1, m)`` (``m`` when the fuser gives no support);
``se = tolerance_cap_m`` when ``m < 2`` (one trip says nothing about the spread). The
``se`` of each published geometry is remembered with it.

Tolerance of a matched pair (``tolerance``): ``clip(tolerance_k * sqrt(se_prev^2 + se^2),
tolerance_floor_m, tolerance_cap_m)``, ``se_prev`` the one remembered for the previous
geometry: ``tolerance_k`` standard deviations of the difference of two independent
estimates. The cap bounds how far the published map may lag the fused one.

Refinement: a matched element is also modified when its ``se <= refine_ratio * se_prev``
and it moved at least ``tolerance_floor_m``: a geometry set from few or scattered trips is
replaced once the evidence is markedly better (at most a few times while a window fills),
instead of lingering anywhere within the tolerance.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.domain import ElementClass, LocalTrip, MapElement, TileExtent
from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.geometry import bounding_boxes, boxes_within, clip_element, dedupe_consecutive, resample
from egcvmap_stream.updater.config import DiffConfig
from egcvmap_stream.updater.hashing import quantise_points_m, quantise_score
from egcvmap_stream.updater.identity import (
    match_one_to_one,
    new_element_id,
    point_to_polyline_mean,
    resampled_stack,
)

Observations = dict[ElementClass, NDArray[np.float64]]  # class -> (M, n, 2) resampled pieces


@dataclass(frozen=True, slots=True)
class Reconciled:
    """The next version's elements (sorted by id) and what happened to them."""

    elements: tuple[MapElement, ...]
    standard_errors_m: tuple[float, ...]
    added: int
    removed: int
    modified: int
    unchanged: int

    @property
    def changed(self) -> bool:
        return bool(self.added or self.removed or self.modified)


def trip_observations(trip: LocalTrip, extent: TileExtent, n: int) -> Observations:
    """A trip's elements clipped to the tile and resampled, by class."""
    pieces: dict[ElementClass, list[NDArray[np.float64]]] = {}
    for e in trip.elements:
        if len(e.points) < e.cls.min_points or not np.isfinite(e.points).all():
            continue
        for part in clip_element(e.points, e.cls.is_closed, extent.bounds_m):
            pieces.setdefault(e.cls, []).append(resample(part, n, e.cls.is_closed))
    return {cls: np.stack(parts) for cls, parts in pieces.items()}


def quantise_fused(elements: Sequence[MapElement]) -> list[MapElement]:
    """Step 1: millimetre points, 1e-4 scores; degenerate elements dropped. Ids cleared.

    Raises ``InvalidMessage`` (reason ``invalid_fusion``) for anything but finite ``(N, 2)``
    points of a known class with a score in [0, 1] or None.
    """
    out: list[MapElement] = []
    for k, e in enumerate(elements):
        pts = np.asarray(e.points, dtype=np.float64)
        if not isinstance(e.cls, ElementClass):
            raise InvalidMessage(f"elements_m[{k}].cls", "not an element class", reason="invalid_fusion")
        if pts.ndim != 2 or pts.shape[1] != 2 or not np.isfinite(pts).all():
            raise InvalidMessage(f"elements_m[{k}].points", f"not finite (N, 2) points: {pts.shape}",
                                 reason="invalid_fusion")
        if e.score is not None and not 0.0 <= e.score <= 1.0:
            raise InvalidMessage(f"elements_m[{k}].score", f"{e.score!r} not in [0, 1]",
                                 reason="invalid_fusion")
        q = dedupe_consecutive(quantise_points_m(pts), e.cls.is_closed)
        if len(q) < e.cls.min_points:
            continue
        out.append(MapElement(e.cls, q, quantise_score(e.score), None, e.support))
    return out


def standard_errors(
    fused: Sequence[MapElement], observations: Sequence[Observations], config: DiffConfig
) -> list[float]:
    """Each fused element's positional standard error ``se`` (module docstring), by class."""
    out = [config.tolerance_cap_m] * len(fused)
    for cls in ElementClass:
        idx = [i for i, e in enumerate(fused) if e.cls is cls]
        per_trip = [obs[cls] for obs in observations if cls in obs]
        if not idx or not per_trip:
            continue
        stack = resampled_stack([fused[i] for i in idx], config.resample_points)
        pieces = np.concatenate(per_trip)
        owner = np.repeat(np.arange(len(per_trip)), [len(p) for p in per_trip])
        # A mean distance under r needs a point within r: only nearby boxes can observe.
        near = boxes_within(bounding_boxes(pieces), bounding_boxes(stack), config.match_distance_m)
        for col, i in enumerate(idx):
            rows = np.flatnonzero(near[:, col])
            if len(rows) < 2:
                continue
            dist = point_to_polyline_mean(pieces[rows], stack[col : col + 1], cls.is_closed)[:, 0]
            d = np.full(len(per_trip), np.inf)
            np.minimum.at(d, owner[rows], dist)  # each trip's nearest piece
            seen = d[d < config.match_distance_m]
            m = len(seen)
            if m < 2:
                continue  # one observation tells nothing about the spread
            sigma = math.sqrt(float(np.sum(seen**2)) / max(m - 1, 1))
            support = fused[i].support
            n = m if support is None else min(max(support, 1), m)
            out[i] = sigma / math.sqrt(n)
    return out


def tolerance(previous_se_m: float, se_m: float, config: DiffConfig) -> float:
    """``clip(k * sqrt(se_prev^2 + se^2), floor, cap)``: k deviations of the estimates' difference."""
    spread = config.tolerance_k * math.hypot(previous_se_m, se_m)
    return min(max(spread, config.tolerance_floor_m), config.tolerance_cap_m)


def positional_tolerance(
    fused: MapElement, observations: Sequence[Observations], config: DiffConfig, previous_se_m: float
) -> float:
    """The hysteresis tolerance of one fused element against a previous one of ``previous_se_m``."""
    return tolerance(previous_se_m, standard_errors([fused], observations, config)[0], config)


def reconcile(
    previous: Sequence[MapElement],
    previous_se_m: Sequence[float],
    fused: Sequence[MapElement],
    observations: Sequence[Observations],
    tile: str,
    version: int,
    config: DiffConfig,
) -> Reconciled:
    """Steps 2-5 for already quantised ``fused`` elements; ``version`` names new ids.

    ``previous_se_m[i]`` is the standard error recorded when ``previous[i]``'s geometry was
    set; the result records the same for its elements (carried over when unchanged).
    """
    candidates = [e for e in fused if _score(e) >= config.keep_min_score]
    pairs = match_one_to_one(previous, candidates, config.match_distance_m, config.resample_points)
    matched_prev = {i for i, _, _ in pairs}
    matched_cur = {j: (i, dist) for i, j, dist in pairs}
    se = standard_errors(candidates, observations, config)
    result: list[tuple[MapElement, float]] = []
    added = modified = unchanged = 0
    for j, cand in enumerate(candidates):
        if j in matched_cur:
            i, dist = matched_cur[j]
            prev = previous[i]
            refined = se[j] <= config.refine_ratio * previous_se_m[i] and dist >= config.tolerance_floor_m
            if dist < tolerance(previous_se_m[i], se[j], config) and not refined:
                result.append((prev, previous_se_m[i]))
                unchanged += 1
            else:
                moved = MapElement(cand.cls, cand.points, cand.score, prev.element_id, cand.support)
                result.append((moved, se[j]))
                modified += 1
        elif _score(cand) >= config.add_min_score:
            element_id = new_element_id(tile, version, added)
            result.append((MapElement(cand.cls, cand.points, cand.score, element_id, cand.support), se[j]))
            added += 1
    removed = len(previous) - len(matched_prev)
    result.sort(key=lambda r: r[0].element_id or "")
    return Reconciled(
        tuple(e for e, _ in result), tuple(s for _, s in result), added, removed, modified, unchanged
    )


def _score(element: MapElement) -> float:
    return 1.0 if element.score is None else element.score
