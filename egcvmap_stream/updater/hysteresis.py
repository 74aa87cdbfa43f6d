"""From a fused map and the previous version to the next version's elements, without churn.

Steps, for a fused result (tile-local metres) against the previous version's elements:

1. Quantise: points to whole millimetres, consecutive duplicates dropped (elements left
   with fewer than their class's ``min_points`` are dropped), scores to 1e-4.
2. Candidates: every fused element (its score plays no part: a planner filters by score).
3. Ids: candidates are matched one to one to previous elements of the same class when
   one lies along the other within ``match_distance_m`` (``identity.match_one_to_one``).
4. Existence by a sequential test (``existence``): each window trip is laid onto the
   previous map (``trip_offset``) and says, per element, observed / missed / not covered,
   with a weight (``evidence.pass_weights``). A previous element's test (kept with the
   version, across every trip the tile received) advances by the trips new since the
   previous version; a candidate's test runs over the whole window from ``llr = 0``,
   newest trip first. A matched previous element that not all of the most recent
   ``evidence_trips`` covering trips observe within ``move_distance_m`` (nor its
   candidate), but that at least ``shift_trips`` of them see displaced alike by
   ``shift_distance_m`` or more (``recent_shift``: faint old paint seen by a few trips does
   not hold it back), moves by the median displacement (modified, its test as before: it
   was seen displaced, not missing) unless it would then lie along another previous
   element (``explained_share``). Otherwise a previous element whose test rejects it is
   removed, unless its matched candidate's test would add it and the most recent
   ``evidence_trips`` covering trips all observe the candidate within ``move_distance_m``
   (then modified to it); any other is kept, matched or not (an unmatched one lying along
   another kept element, a merged fragment, is removed). An unmatched candidate is added
   when its test accepts it or, undecided, leans to *exists* (``Existence.addable``), and
   it does not lie along a kept element (``explained_share``). A candidate not added is
   *held* with its test while the fuser keeps proposing it; a candidate matched to a held
   element (or to one removed because its test rejected it) continues that test with the
   new trips instead of starting one, so evidence outlives the window, and old trips in
   the window that saw a removed element do not bring it back. A new element gets the id
   ``<tile>-<version>-<n>``, ``n`` counting new elements in fused order.
5. Geometric hysteresis: a kept matched element keeps its previous geometry (score and
   support verbatim) unless (a) the candidate's line extends beyond it by
   ``extent_tolerance_m``, or (b) more of the recent covering trips observe the
   candidate than the previous geometry within ``move_distance_m`` and it shrank by
   ``extent_tolerance_m``, moved its lateral offset on the overlap (``displacement``) by
   at least its positional tolerance, or is a refinement (below); then it is *modified*
   (new geometry, score and support, same id). An empty window supports nothing: every
   element is removed.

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
from egcvmap_stream.geometry import (
    bounding_boxes,
    boxes_within,
    clip_polygon,
    clip_polylines,
    dedupe_consecutive,
    resample_stack,
)
from egcvmap_stream.geometry.segments import (
    indexed_polyline_mean,
    point_to_polyline_mean,
    point_to_polylines_min,
)
from egcvmap_stream.updater.config import DiffConfig
from egcvmap_stream.updater.evidence import (
    MISSED,
    OBSERVED,
    Observations,
    TripEvidence,
    evidence_matrices,
    explained_share,
    pass_weights,
    recent_evidence,
    recent_shift,
    trip_offsets,
)
from egcvmap_stream.updater.existence import Existence, advance
from egcvmap_stream.updater.hashing import quantise_points_m, quantise_score
from egcvmap_stream.updater.identity import (
    ResampleCache,
    match_one_to_one,
    new_element_id,
    resampled_stack,
)


@dataclass(frozen=True, slots=True)
class Reconciled:
    """The next version's elements (sorted by id) and what happened to them."""

    elements: tuple[MapElement, ...]
    standard_errors_m: tuple[float, ...]
    existence: tuple[Existence, ...]
    held: tuple[tuple[MapElement, Existence], ...]
    added: int
    removed: int
    modified: int
    unchanged: int

    @property
    def changed(self) -> bool:
        return bool(self.added or self.removed or self.modified)


def trip_observations(trip: LocalTrip, extent: TileExtent, n: int) -> Observations:
    """A trip's elements clipped to the tile and resampled, by class."""
    usable = [e for e in trip.elements if len(e.points) >= e.cls.min_points and np.isfinite(e.points).all()]
    lines = [e for e in usable if not e.cls.is_closed]
    # all of the trip's lines clipped in one pass (each as clip_polyline clips it alone)
    clips = clip_polylines([e.points for e in lines], extent.bounds_m)
    clipped = dict(zip(map(id, lines), clips, strict=True))
    pieces: dict[ElementClass, list[NDArray[np.float64]]] = {}
    for e in usable:
        parts = clip_polygon(e.points, extent.bounds_m) if e.cls.is_closed else clipped[id(e)]
        if parts:  # a class enters when first seen in the tile: the order evidence reads them in
            pieces.setdefault(e.cls, []).extend(parts)
    # resample_stack is resample bit for bit, one pass per class
    return {cls: resample_stack(parts, n, cls.is_closed) for cls, parts in pieces.items()}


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
    fused: Sequence[MapElement],
    observations: Sequence[Observations],
    config: DiffConfig,
    cache: ResampleCache | None = None,
) -> list[float]:
    """Each fused element's positional standard error ``se`` (module docstring), by class."""
    out = [config.tolerance_cap_m] * len(fused)
    for cls in ElementClass:
        idx = [i for i, e in enumerate(fused) if e.cls is cls]
        per_trip = [obs[cls] for obs in observations if cls in obs]
        if not idx or not per_trip:
            continue
        stack = resampled_stack([fused[i] for i in idx], config.resample_points, cache)
        pieces = np.concatenate(per_trip)
        owner = np.repeat(np.arange(len(per_trip)), [len(p) for p in per_trip])
        # A mean distance under r needs a point within r: only nearby boxes can observe.
        near = boxes_within(bounding_boxes(pieces), bounding_boxes(stack), config.match_distance_m)
        cols, rows = np.nonzero(near.T)  # every (element, piece) pair measured in one pass
        dist = indexed_polyline_mean(pieces, stack, cls.is_closed, rows, cols)
        nearest = np.full((len(idx), len(per_trip)), np.inf)
        np.minimum.at(nearest, (cols, owner[rows]), dist)  # each trip's nearest piece
        for col, i in enumerate(idx):
            d = nearest[col]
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
    previous_existence: Sequence[Existence],
    fused: Sequence[MapElement],
    trips: Sequence[TripEvidence],
    fresh: Sequence[bool],
    tile: str,
    version: int,
    config: DiffConfig,
    held: Sequence[tuple[MapElement, Existence]] = (),
) -> Reconciled:
    """Steps 2-5 for already quantised ``fused`` elements; ``version`` names new ids.

    ``trips``: the fused window's trips as evidence, oldest first; ``fresh[t]``: whether
    trip ``t`` is new since the previous version (only new trips advance a published
    element's test). ``previous_se_m[i]`` and ``previous_existence[i]`` are the standard
    error recorded when ``previous[i]``'s geometry was set and its existence test; the
    result records the same for its elements. ``held``: fused elements under test but not
    published (not yet accepted, or rejected), with their tests, from the previous version;
    the result holds those the fuser still proposes.
    """
    if not trips:
        return Reconciled((), (), (), (), 0, len(previous), 0, 0)  # an empty window supports nothing
    candidates = list(fused)
    cache = ResampleCache()  # every element is resampled once
    pairs = match_one_to_one(previous, candidates, config.match_distance_m, config.resample_points, cache)
    matched_prev = {i: j for i, j, _ in pairs}
    matched_cur = {j for _, j, _ in pairs}
    se = standard_errors(candidates, [t.observations for t in trips], config, cache)
    offsets = trip_offsets([t.observations for t in trips], previous, config, cache)
    radii = (config.observe_distance_m, config.move_distance_m)
    everything = [*previous, *candidates, *(e for e, _ in held)]
    evidence, close = evidence_matrices(everything, trips, offsets, config, radii, cache)
    weights = pass_weights(everything, trips, offsets, config, cache)
    new = np.asarray(fresh, dtype=bool)
    k, r0 = len(previous), len(previous) + len(candidates)

    def test(row: int, state: Existence, taken: NDArray[np.bool_], newest_first: bool = False) -> Existence:
        seen = (evidence[row, taken] == OBSERVED).tolist()
        weight = weights[row, taken].tolist()
        if newest_first:
            seen, weight = seen[::-1], weight[::-1]
        return advance(state, everything[row].cls, seen, weight, config)

    every = np.ones(len(trips), dtype=bool)
    tested = [test(i, previous_existence[i], new) for i in range(k)]
    # A new candidate reads the window newest first: what the latest trips see decides first,
    # so a marking painted since the oldest trips is not held back by their misses.
    proposed = [test(k + j, Existence(), every, newest_first=True) for j in range(len(candidates))]
    held_tests = [test(r0 + r, x, new) for r, (_, x) in enumerate(held)]
    unmatched = [j for j in range(len(candidates)) if j not in matched_cur]
    # A fused element where one under test lies continues that test with the new trips:
    # evidence outlives the window, and a rejected element comes back only once the test
    # accepts it again, not because the window still holds trips that saw it.
    held_at = {unmatched[jj]: r for r, jj, _ in match_one_to_one(
        [e for e, _ in held], [candidates[j] for j in unmatched], config.match_distance_m,
        config.resample_points, cache)}
    for at, r in held_at.items():
        proposed[at] = held_tests[r]
    still_held: list[tuple[MapElement, Existence]] = []
    close_prev, close_cur = close[:k], close[k:]
    result: list[tuple[MapElement, float, Existence]] = []
    lost: list[int] = []  # unmatched, but its test still says it exists
    added = modified = unchanged = 0
    for i, prev in enumerate(previous):
        exists = tested[i].published
        j = matched_prev.get(i)
        if j is None:
            if exists:
                lost.append(i)
            continue  # rejected, and nothing fused there: nothing to remember it against
        cand = candidates[j]
        if _verdict(close_prev[i], config) != OBSERVED_ALL and _verdict(close_cur[j], config) != OBSERVED_ALL:
            shift = recent_shift(prev, close_prev[i], trips, offsets, config, cache)
            if shift is not None and float(np.hypot(*shift)) >= config.shift_distance_m:
                points = quantise_points_m(prev.points + shift)
                shifted = MapElement(prev.cls, points, prev.score, prev.element_id, prev.support)
                others = [e for n, e in enumerate(previous) if n != i]
                if explained_share(shifted, others, config, cache) < config.observe_share:
                    # Seen displaced, not missing: its test goes on where it now is.
                    result.append((shifted, previous_se_m[i], previous_existence[i]))
                    modified += 1
                    continue  # the recent trips see it moved alike, not onto another element
        if not exists:
            if not proposed[j].addable or _verdict(close_cur[j], config) != OBSERVED_ALL:
                still_held.append((prev, tested[i]))
                continue  # gone, and the fused element near it is not what trips see now
            moved = MapElement(cand.cls, cand.points, cand.score, prev.element_id, cand.support)
            result.append((moved, se[j], proposed[j]))  # gone from there, but seen where fused
            modified += 1
            continue
        better = _observed_recently(close_cur[j], config) > _observed_recently(close_prev[i], config)
        if not _moved(prev, cand, previous_se_m[i], se[j], not better, config, cache):
            result.append((prev, previous_se_m[i], tested[i]))
            unchanged += 1
        else:
            moved = MapElement(cand.cls, cand.points, cand.score, prev.element_id, cand.support)
            result.append((moved, se[j], tested[i]))
            modified += 1
    for i in lost:  # kept unless it lies along an element kept or moved there (a merged fragment)
        if explained_share(previous[i], [e for e, _, _ in result], config, cache) < config.observe_share:
            result.append((previous[i], previous_se_m[i], tested[i]))
            unchanged += 1
    for j, cand in enumerate(candidates):
        if j in matched_cur:
            continue
        if explained_share(cand, [e for e, _, _ in result], config, cache) >= config.observe_share:
            continue  # a piece of an element already in the map (a fragment, a longer cut)
        if not proposed[j].addable:
            still_held.append((cand, proposed[j]))  # its test goes on with the next trips
            continue
        element_id = new_element_id(tile, version, added)
        result.append((MapElement(cand.cls, cand.points, cand.score, element_id, cand.support), se[j],
                       proposed[j]))
        added += 1
    previous_ids = {p.element_id for p in previous}
    removed = len(previous) - sum(1 for e, _, _ in result if e.element_id in previous_ids)
    result.sort(key=lambda r: r[0].element_id or "")
    return Reconciled(
        tuple(e for e, _, _ in result), tuple(s for _, s, _ in result), tuple(x for _, _, x in result),
        tuple(still_held), added, removed, modified, unchanged,
    )


OBSERVED_ALL = "observed"
MISSED_ALL = "missed"
MIXED = "mixed"
UNKNOWN = "unknown"


def _verdict(row: NDArray[np.int8], config: DiffConfig) -> str:
    """What the most recent ``evidence_trips`` covering trips say about an element.

    ``observed`` (all observed it), ``missed`` (all missed it), ``mixed``, or ``unknown``
    while fewer than ``evidence_trips`` trips covered it.
    """
    recent = recent_evidence(row, config)
    if len(recent) < config.evidence_trips:
        return UNKNOWN
    if (recent == OBSERVED).all():
        return OBSERVED_ALL
    if (recent == MISSED).all():
        return MISSED_ALL
    return MIXED


def _observed_recently(row: NDArray[np.int8], config: DiffConfig) -> int:
    """How many of the most recent ``evidence_trips`` covering trips observed the element."""
    return int((recent_evidence(row, config) == OBSERVED).sum())


def _moved(
    prev: MapElement,
    cand: MapElement,
    previous_se_m: float,
    se_m: float,
    confirmed: bool,
    config: DiffConfig,
    cache: ResampleCache | None = None,
) -> bool:
    """Whether a matched element's new geometry replaces the published one (module docstring).

    ``confirmed``: the recent covering trips observed the fused geometry no more often than
    the published one, so neither a lateral jitter nor a shorter fused line (a fragment)
    replaces it.
    """
    offset, grown, shrunk = displacement(prev, cand, config.resample_points, cache)
    if grown >= config.extent_tolerance_m:
        return True
    if confirmed:
        return False  # the recent trips all see the published geometry where it is
    if shrunk >= config.extent_tolerance_m:
        return True
    refined = se_m <= config.refine_ratio * previous_se_m and offset >= config.tolerance_floor_m
    return refined or offset >= tolerance(previous_se_m, se_m, config)


def displacement(
    a: MapElement, b: MapElement, n: int, cache: ResampleCache | None = None
) -> tuple[float, float, float]:
    """``(offset, grown, shrunk)`` from element ``a`` to ``b`` of the same class, metres.

    ``offset``: the lateral offset on the overlap, the smaller one-sided mean
    point-to-polyline distance of the two resampled elements (for rings the symmetric
    mean: their outline is all overlap). For open lines, ``grown`` is the largest distance
    of an end of ``b`` to ``a`` (how far ``b`` extends beyond ``a``), ``shrunk`` the same
    from ``a``'s ends to ``b``; both 0 for rings.
    """
    stack_a, stack_b = resampled_stack([a], n, cache), resampled_stack([b], n, cache)
    closed = a.cls.is_closed
    a_to_b = float(point_to_polyline_mean(stack_a, stack_b, closed)[0, 0])
    b_to_a = float(point_to_polyline_mean(stack_b, stack_a, closed)[0, 0])
    if closed:
        return (a_to_b + b_to_a) / 2.0, 0.0, 0.0
    grown = float(point_to_polylines_min(stack_b[0, [0, -1]], stack_a, False).max())
    shrunk = float(point_to_polylines_min(stack_a[0, [0, -1]], stack_b, False).max())
    return min(a_to_b, b_to_a), grown, shrunk
