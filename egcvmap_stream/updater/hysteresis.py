"""From a fused map and the previous version to the next version's elements, without churn.

This docstring is the updater's rule specification; each configuration field is named as
``<part>.<field>`` of ``UpdaterConfig``. Steps, for a fused result (tile-local metres)
against the previous version's elements:

1. Quantise (``inputs.quantise_fused``): points to whole millimetres, consecutive duplicates
   dropped (elements left with fewer than their class's ``min_points`` are dropped),
   scores to 1e-4.
2. Measure (``_measure``): every fused element is a candidate (its score plays no part:
   a planner filters by score). Candidates are matched one to one to previous elements
   of the same class when one lies along the other within ``identity.match_distance_m``
   (``identity.match_one_to_one``). Each window trip is laid onto the previous map
   (``evidence.trip_offset``) and says, per element, observed / missed / not covered
   (``evidence``, at ``evidence.observe_distance_m`` and at ``publication.move_distance_m``),
   with a weight (``evidence.pass_weights``); each candidate gets its standard error
   (``tolerance``).
3. Test (``_existence_tests``, ``existence``): a previous element's test (kept with the
   version, across every trip the tile received) advances by the trips new since the
   previous version; a candidate's test runs over the whole window from ``llr = 0``,
   newest trip first, unless it lies where a held element (below) is: then it continues
   that element's test with the new trips, so evidence outlives the window, and old
   trips in the window that saw a removed element do not bring it back.
4. Decide (``Outcome``), reading the most recent ``publication.evidence_trips`` covering
   trips (``publication.Recent``):

   a. A matched previous element that not all of them observe within
      ``publication.move_distance_m`` (nor its candidate), but that at least
      ``publication.shift_trips`` of them see displaced alike by
      ``publication.shift_distance_m`` or more (``publication.recent_shift``: faint old
      paint seen by a few trips does not hold it back), is ``SHIFTED`` by the median
      displacement (its test as before: it was seen displaced, not missing) unless it
      would then lie along another previous element (``publication.explained``).
   b. Otherwise a matched previous element whose test rejects it is ``HELD`` (not
      published), unless its candidate's test would add it and all of those trips observe
      the candidate within ``publication.move_distance_m``: then it is ``MODIFIED`` to it.
   c. Any other matched previous element is ``UNCHANGED`` or ``MODIFIED`` by the geometric
      hysteresis: it keeps its previous geometry (score and support verbatim) unless (i)
      the candidate's line extends beyond it by ``tolerance.extent_tolerance_m`` (a ring:
      its outline beyond the previous ring by ``tolerance.ring_extent_tolerance_m``, so a
      crosswalk published from a partial view takes the whole one), or (ii)
      more of those trips observe the candidate than the previous geometry within
      ``publication.move_distance_m`` and it shrank by that extent tolerance,
      moved its lateral offset on the overlap by at least its positional tolerance, or is
      a refinement (``tolerance``, module docstring), or (iii) the previous geometry was set
      from a single trip (its standard error at ``tolerance.tolerance_cap_m``) and the
      candidate, built from at least ``publication.evidence_trips`` trips (its support),
      refines it without shrinking by that extent tolerance, however many trips
      observe each (the trips were laid onto that very geometry, so they confirm it
      whatever its error), or (iv) the candidate takes over an
      unmatched previous element lying along the previous geometry (``_taking_over``: the fuser
      joined them, and more of that element lies along the candidate than along the
      previous geometry, so the merged element's marking stays published); modified: new
      geometry, score and support, same id.
   d. An unmatched previous element whose test still accepts it is ``UNCHANGED``, unless
      the elements kept so far cover it (``MERGED``: ``publication.merge_share`` of its
      points within ``publication.explain_distance_m`` of them; a published marking that
      lies only partly along a kept line stays, so merging never takes a marking off the
      map); one rejected is ``REMOVED``.
   e. An unmatched candidate lying along an element kept so far is a ``FRAGMENT`` of it
      (``publication.explain_share`` of it within ``duplicate_distance_m``: twice
      ``evidence.observe_distance_m``, since the evidence cannot tell two lines that close
      apart, or ``publication.explain_distance_m`` if wider); otherwise it is ``ADDED``
      when its test accepts it or, undecided, leans to *exists* (``Existence.addable``),
      and ``HELD`` with its test while the fuser keeps proposing it. A new element gets
      the id ``<tile>-<version>-<n>``, ``n`` counting new elements in fused order.

An empty window supports nothing: every element is removed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.domain import ElementClass, MapElement
from egcvmap_stream.geometry import boxes_near
from egcvmap_stream.geometry.box_kernels import bounding_boxes_compiled
from egcvmap_stream.geometry.row_kernels import (
    ADDED,
    HELD,
    MERGED,
    REMOVED,
    UNCHANGED,
    explained_in_order_compiled,
)
from egcvmap_stream.geometry.segments import indexed_distances
from egcvmap_stream.updater.evidence import (
    OBSERVED,
    EvidenceConfig,
    TripEvidence,
    evidence_and_weights,
    remembered_trip_offsets,
)
from egcvmap_stream.updater.existence import REJECTED, Existence, ExistenceConfig, advance_rows
from egcvmap_stream.updater.hashing import quantise_points_m
from egcvmap_stream.updater.identity import (
    RINGS,
    IdentityConfig,
    ResampleCache,
    match_one_to_one,
    new_element_id,
)
from egcvmap_stream.updater.publication import (
    PublicationConfig,
    Recent,
    explained,
    recent_shifts,
    recent_verdicts,
)
from egcvmap_stream.updater.tolerance import ToleranceConfig, displacements, moved, standard_errors


class Rules(Protocol):
    """The parts of the updater's configuration reconciliation reads (``UpdaterConfig`` has them)."""

    @property
    def identity(self) -> IdentityConfig: ...

    @property
    def tolerance(self) -> ToleranceConfig: ...

    @property
    def evidence(self) -> EvidenceConfig: ...

    @property
    def existence(self) -> ExistenceConfig: ...

    @property
    def publication(self) -> PublicationConfig: ...


class Outcome(Enum):
    """What step 4 (module docstring) decided for one previous or fused element."""

    UNCHANGED = "unchanged"  # a previous element published as it was
    MODIFIED = "modified"  # a previous element's id on its candidate's geometry
    SHIFTED = "shifted"  # a previous element moved by what the recent trips see
    ADDED = "added"  # a candidate published under a new id
    HELD = "held"  # under test, not published: its test goes on with the next trips
    REMOVED = "removed"  # a previous element rejected, nothing fused there
    MERGED = "merged"  # a previous element lying along a kept one
    FRAGMENT = "fragment"  # a candidate lying along a kept element


PUBLISHED = frozenset({Outcome.UNCHANGED, Outcome.MODIFIED, Outcome.SHIFTED, Outcome.ADDED})
_PUBLISHED = tuple(PUBLISHED)  # membership without hashing each outcome


@dataclass(frozen=True, slots=True)
class Fate:
    """One element's ``outcome`` and, unless it is dropped, what the next version keeps of it."""

    outcome: Outcome
    element: MapElement | None = None
    se_m: float = 0.0
    existence: Existence | None = None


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


def reconcile(
    previous: Sequence[MapElement],
    previous_se_m: Sequence[float],
    previous_existence: Sequence[Existence],
    fused: Sequence[MapElement],
    trips: Sequence[TripEvidence],
    fresh: Sequence[bool],
    tile: str,
    version: int,
    rules: Rules,
    held: Sequence[tuple[MapElement, Existence]] = (),
) -> Reconciled:
    """Steps 2-4 for already quantised ``fused`` elements; ``version`` names new ids.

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
    before = _Previous(previous, previous_se_m, previous_existence)
    m = _measure(previous, fused, held, trips, rules)
    tests = _existence_tests(m, before, held, fresh, rules)
    tested, proposed = tests.tested, tests.proposed
    n = rules.identity.resample_points
    shifts, moves = _measure_matched(before, m, trips, rules)
    joined = _taking_over(before, m, tests, rules)
    fates = [_matched(i, j, before, m, tests, rules, shifts[i], moves[i], i in joined)
             for i, j in sorted(m.matched_prev.items())]  # 4a-4c, in previous order
    # the elements published so far, in the order decided
    kept = [f.element for f in fates if f.outcome in _PUBLISHED and f.element is not None]
    # 4d for the unmatched previous elements in order, then 4e for the unmatched candidates in
    # fused order, each against what was kept before it: one compiled pass over them all
    unmatched_prev = [i for i in range(len(previous)) if i not in m.matched_prev]
    unmatched_cur = [j for j in range(len(m.candidates)) if j not in m.matched_cur]
    items = [*[previous[i] for i in unmatched_prev], *[m.candidates[j] for j in unmatched_cur]]
    gates = [*[tested[i].decision != REJECTED for i in unmatched_prev],  # Existence.published
             *[proposed[j].addable for j in unmatched_cur]]
    codes = _explained_in_order(kept, items, len(unmatched_prev), gates, rules.publication,
                                duplicate_distance_m(rules), n, m.cache)
    added, previous_items = 0, len(unmatched_prev)
    for k, code in enumerate(codes):
        if k < previous_items:
            i = unmatched_prev[k]
            fates.append(Fate(_PREVIOUS_OUTCOMES[code]) if code != UNCHANGED else
                         Fate(Outcome.UNCHANGED, previous[i], previous_se_m[i], tested[i]))
            continue
        j = unmatched_cur[k - previous_items]
        cand = m.candidates[j]
        if code == HELD:
            fates.append(Fate(Outcome.HELD, cand, m.se_m[j], proposed[j]))
        elif code == ADDED:
            born = m.cache.alias(MapElement(cand.cls, cand.points, cand.score,
                                            new_element_id(tile, version, added), cand.support), cand)
            fates.append(Fate(Outcome.ADDED, born, m.se_m[j], proposed[j]))
            added += 1
        else:
            fates.append(Fate(Outcome.FRAGMENT))  # a piece of an element in the map (a longer cut)
    return _assemble(fates, previous)


_PREVIOUS_OUTCOMES = {REMOVED: Outcome.REMOVED, MERGED: Outcome.MERGED}
_DIVIDER, _STOP_LINE = ElementClass.LANE_DIVIDER, ElementClass.STOP_LINE


def duplicate_distance_m(rules: Rules) -> float:
    """How near a kept element an unmatched candidate lies along it as its ``FRAGMENT`` (step
    4e): ``publication.explain_distance_m``, or twice ``evidence.observe_distance_m`` when that
    is wider. Closer than that, a trip's piece may lie within the observation distance of both
    lines, so every trip that observes one may observe the other: their existence tests could
    never tell them apart, and a second line published there would stay for good."""
    return max(rules.publication.explain_distance_m, 2.0 * rules.evidence.observe_distance_m)


def _explained_in_order(
    kept: Sequence[MapElement], items: Sequence[MapElement], previous: int, gates: Sequence[bool],
    config: PublicationConfig, candidate_distance_m: float, n: int, cache: ResampleCache,
) -> list[int]:
    """Steps 4d and 4e: ``row_kernels.explained_in_order_compiled`` of ``items`` (the first
    ``previous`` of them previous elements, then candidates; ``gates[k]``: the test keeps or
    adds item ``k``) after the elements ``kept`` so far; what ``explained`` decides per item,
    for a candidate within ``candidate_distance_m`` (``duplicate_distance_m``)."""
    if not items:
        return []
    kept_rows = cache.rows(kept, n)
    item_rows = cache.rows(items, n)
    table = cache.table(n)
    px, py = np.ascontiguousarray(table[..., 0]), np.ascontiguousarray(table[..., 1])
    # classes numbered without a call (an enum's hash is a Python function)
    kept_class = np.array([0 if e.cls is _DIVIDER else 1 if e.cls is _STOP_LINE else 2 for e in kept],
                          dtype=np.intp)
    item_class = np.array([0 if e.cls is _DIVIDER else 1 if e.cls is _STOP_LINE else 2 for e in items],
                          dtype=np.intp)
    candidate = np.arange(len(items)) >= previous
    rings = np.array([e.cls in RINGS for e in items], dtype=np.bool_)
    codes = explained_in_order_compiled(
        px, py, cache.segments(n, False), cache.segments(n, True), kept_rows, kept_class, item_rows,
        item_class, rings, candidate, np.array(gates, dtype=np.bool_), config.explain_distance_m,
        candidate_distance_m, config.explain_share, config.merge_share)
    result: list[int] = codes.tolist()
    return result


@dataclass(frozen=True, slots=True)
class _Previous:
    """The previous version: its elements, the standard error of each geometry, their tests."""

    elements: Sequence[MapElement]
    se_m: Sequence[float]
    existence: Sequence[Existence]


@dataclass(frozen=True, slots=True)
class _Tests:
    """Step 3: the previous elements' tests advanced by the new trips, the candidates' tests."""

    tested: list[Existence]
    proposed: list[Existence]


@dataclass(frozen=True, slots=True)
class _Measured:
    """Step 2: the matching and what the evidence says, measured once.

    Evidence rows (``classes``) are the previous elements, then the candidates, then the
    held elements.
    """

    candidates: list[MapElement]
    classes: list[ElementClass]
    matched_prev: dict[int, int]  # previous index -> candidate index
    matched_cur: frozenset[int]
    held_at: dict[int, int]  # unmatched candidate index -> held index
    se_m: list[float]  # each candidate's standard error
    offsets: list[NDArray[np.float64]]
    observed: NDArray[np.int8]  # (E, T) at evidence.observe_distance_m
    close: NDArray[np.int8]  # (E, T) at publication.move_distance_m
    weights: NDArray[np.float64]  # (E, T)
    verdicts: list[Recent]  # each row's recent_verdict of ``close``
    seen: list[int]  # each row's observed_recently of ``close``
    cache: ResampleCache  # every element is resampled once
    candidate_row: int  # the first candidate's evidence row: the number of previous elements


def _measure(
    previous: Sequence[MapElement],
    fused: Sequence[MapElement],
    held: Sequence[tuple[MapElement, Existence]],
    trips: Sequence[TripEvidence],
    rules: Rules,
) -> _Measured:
    candidates = list(fused)
    cache = ResampleCache()
    n, match_m = rules.identity.resample_points, rules.identity.match_distance_m
    held_elements = [e for e, _ in held]
    everything = [*previous, *candidates, *held_elements]
    cache.rows(everything, n)  # every element resampled in one pass
    pairs = match_one_to_one(previous, candidates, match_m, n, cache)
    matched_prev = {i: j for i, j, _ in pairs}
    matched_cur = frozenset([j for _, j, _ in pairs])
    observations = [t.observations for t in trips]
    se = standard_errors(candidates, observations, rules.tolerance, n, cache)
    offsets = remembered_trip_offsets(trips, previous, rules.evidence, n, cache)
    radii = (rules.evidence.observe_distance_m, rules.publication.move_distance_m)
    (observed, close), weights = evidence_and_weights(everything, trips, offsets, rules.evidence, n, radii,
                                                      cache)
    # A candidate where a held element lies continues that element's test (step 3).
    unmatched = [j for j in range(len(candidates)) if j not in matched_cur]
    held_at = {unmatched[jj]: r for r, jj, _ in match_one_to_one(
        held_elements, [candidates[j] for j in unmatched], match_m, n, cache)}
    verdicts, seen = recent_verdicts(close, rules.publication)
    return _Measured(candidates, [e.cls for e in everything], matched_prev, matched_cur, held_at, se, offsets,
                     observed, close, weights, verdicts, seen, cache, len(previous))


def _existence_tests(
    m: _Measured,
    before: _Previous,
    held: Sequence[tuple[MapElement, Existence]],
    fresh: Sequence[bool],
    rules: Rules,
) -> _Tests:
    k = len(before.elements)
    r0 = k + len(m.candidates)
    held_rows = list(m.held_at.items())  # (candidate, held element) pairs
    # One row per test: the previous elements' and the held elements' read the new trips,
    # oldest first; a new candidate reads the whole window newest first (what the latest
    # trips see decides first, so a marking painted since the oldest trips is not held back
    # by their misses).
    trips = m.observed.shape[1]
    rows = np.concatenate([np.arange(r0, dtype=np.intp),
                           np.array([r0 + r for _, r in held_rows], dtype=np.intp)])
    newest_first = np.zeros(len(rows), dtype=bool)
    newest_first[k:r0] = True
    columns = np.where(newest_first[:, None], np.arange(trips)[::-1], np.arange(trips))
    read = newest_first[:, None] | np.asarray(fresh, dtype=bool)[columns]
    observed = (m.observed == OBSERVED)[rows[:, None], columns]
    weights = np.where(read, m.weights[rows[:, None], columns], 0.0)  # an unread pass weighs nothing
    start = Existence()
    states = [*before.existence[:k], *([start] * (r0 - k)), *[held[r][1] for _, r in held_rows]]
    classes = [m.classes[r] for r in rows.tolist()]
    tests = advance_rows(states, classes, observed, weights, rules.existence)
    tested, proposed = tests[:k], tests[k:r0]
    # Evidence outlives the window: a rejected element comes back only once its test accepts
    # it again, not because the window still holds trips that saw it.
    for (j, _), test in zip(held_rows, tests[r0:], strict=True):
        proposed[j] = test
    return _Tests(tested, proposed)


def _measure_matched(
    before: _Previous, m: _Measured, trips: Sequence[TripEvidence], rules: Rules,
) -> tuple[dict[int, NDArray[np.float64] | None], dict[int, tuple[float, float, float]]]:
    """For every matched previous element ``i``: its ``recent_shift`` and its candidate's
    ``displacement``, all pairs measured together (step 4 reads them where it needs them)."""
    pub, n = rules.publication, rules.identity.resample_points
    pairs = sorted(m.matched_prev.items())
    matched = [i for i, _ in pairs]
    previous = [before.elements[i] for i in matched]
    shifts = recent_shifts(previous, m.close[matched], trips, m.offsets, pub, n, m.cache)
    moves = displacements(previous, [m.candidates[j] for _, j in pairs], n, m.cache)
    return dict(zip(matched, shifts, strict=True)), dict(zip(matched, moves, strict=True))


def _taking_over(before: _Previous, m: _Measured, tests: _Tests, rules: Rules) -> set[int]:
    """Step 4c (iv): the matched previous elements whose candidate takes over an unmatched one.

    An unmatched previous element its test keeps is a piece of the line the fuser joined it
    into: the candidate it lies along most (``publication.explained_share``). When it also
    lies along the previous geometry matched to that candidate (``publication.explained``:
    a piece of it), but less of it than along the candidate, the previous element takes the
    candidate's geometry; kept at its own, it would leave out part of the joined marking,
    though the fuser proposes it all (and 4d then merges the piece once the joined line
    covers it)."""
    pub, n = rules.publication, rules.identity.resample_points
    pairs = sorted(m.matched_prev.items())
    loose = [k for k in range(len(before.elements))
             if k not in m.matched_prev and tests.tested[k].decision != REJECTED]
    if not loose or not pairs:
        return set()
    cache, table = m.cache, m.cache.table(n)
    at_loose = cache.rows([before.elements[k] for k in loose], n)
    at_cand = cache.rows([m.candidates[j] for _, j in pairs], n)
    at_prev = cache.rows([before.elements[i] for i, _ in pairs], n)
    loose_class = np.array([before.elements[k].cls.value for k in loose])
    pair_class = np.array([m.candidates[j].cls.value for _, j in pairs])
    # A candidate whose box lies further than explain_distance_m holds none of the element's
    # points that close (share 0): only the pairs of one class whose boxes are near are measured.
    near = boxes_near(bounding_boxes_compiled(table[at_loose]), bounding_boxes_compiled(table[at_cand]),
                      pub.explain_distance_m) & (loose_class[:, None] == pair_class[None, :])
    a, b = np.nonzero(near)
    if not len(a):
        return set()
    along_cand, along_prev = np.zeros(len(a)), np.zeros(len(a))
    ring = np.array([before.elements[loose[x]].cls in RINGS for x in a.tolist()], dtype=bool)
    for closed in (False, True):
        sel = ring == closed
        if sel.any():
            points, segments = table[at_loose[a[sel]]], cache.segments(n, closed)
            along_cand[sel] = (indexed_distances(points, segments, at_cand[b[sel]]) < pub.explain_distance_m
                               ).sum(axis=1) / n
            along_prev[sel] = (indexed_distances(points, segments, at_prev[b[sel]]) < pub.explain_distance_m
                               ).sum(axis=1) / n
    joined: set[int] = set()
    for x in np.unique(a).tolist():
        mine = np.flatnonzero(a == x)
        best = mine[int(np.argmax(along_cand[mine]))]  # the candidate it lies along most
        if pub.explain_share <= along_prev[best] < along_cand[best]:
            joined.add(pairs[int(b[best])][0])
    return joined


def _matched(
    i: int, j: int, before: _Previous, m: _Measured, tests: _Tests, rules: Rules,
    shift: NDArray[np.float64] | None, measured: tuple[float, float, float], takes_over: bool,
) -> Fate:
    """Steps 4a-4c: previous element ``i`` matched to candidate ``j``; ``shift`` and ``measured``
    from ``_measure_matched``; ``takes_over``: its candidate takes over an unmatched previous
    element (``_taking_over``)."""
    pub, n = rules.publication, rules.identity.resample_points
    prev, prev_se_m, prev_tested = before.elements[i], before.se_m[i], tests.tested[i]
    cand, cand_se_m, cand_test = m.candidates[j], m.se_m[j], tests.proposed[j]
    at_cur = m.candidate_row + j
    cur_seen_all = m.verdicts[at_cur] is Recent.OBSERVED_ALL
    if m.verdicts[i] is not Recent.OBSERVED_ALL and not cur_seen_all and \
            shift is not None and float(np.hypot(*shift)) >= pub.shift_distance_m:
        points = quantise_points_m(prev.points + shift)
        shifted = MapElement(prev.cls, points, prev.score, prev.element_id, prev.support)
        others = [e for k, e in enumerate(before.elements) if k != i]
        if not explained(shifted, others, pub, n, m.cache):
            # Seen displaced, not missing: its test goes on where it now is.
            return Fate(Outcome.SHIFTED, shifted, prev_se_m, before.existence[i])
    if prev_tested.decision == REJECTED:  # not published
        if cand_test.addable and cur_seen_all:
            # gone from there, seen where fused
            return Fate(Outcome.MODIFIED, _renamed(cand, prev, m.cache), cand_se_m, cand_test)
        return Fate(Outcome.HELD, prev, prev_se_m, prev_tested)  # the fused element is not what trips see now
    better = m.seen[at_cur] > m.seen[i]
    if takes_over or moved(prev, cand, prev_se_m, cand_se_m, not better, rules.tolerance, n, m.cache,
                           measured, pub.evidence_trips):
        return Fate(Outcome.MODIFIED, _renamed(cand, prev, m.cache), cand_se_m, prev_tested)
    return Fate(Outcome.UNCHANGED, prev, prev_se_m, prev_tested)


def _renamed(cand: MapElement, prev: MapElement, cache: ResampleCache) -> MapElement:
    """The candidate's geometry under the previous element's id."""
    return cache.alias(MapElement(cand.cls, cand.points, cand.score, prev.element_id, cand.support), cand)


def _assemble(fates: Sequence[Fate], previous: Sequence[MapElement]) -> Reconciled:
    """The next version from the decisions, in the order they were taken (held ones too)."""
    kept = [f for f in fates if f.outcome in _PUBLISHED]
    ids = [(f.element.element_id if f.element is not None else None) or "" for f in kept]
    published = [kept[k] for _, k in sorted(zip(ids, range(len(ids)), strict=True))]  # by id, stable
    still_held = tuple([(f.element, f.existence) for f in fates
                        if f.outcome is Outcome.HELD and f.element is not None and f.existence is not None])
    previous_ids = {p.element_id for p in previous}
    elements = tuple([f.element for f in published if f.element is not None])
    existence = tuple([f.existence for f in published if f.existence is not None])
    assert len(elements) == len(existence) == len(published), "every published fate keeps its element"
    outcomes = [f.outcome for f in fates]
    removed = len(previous) - len([e for e in elements if e.element_id in previous_ids])
    return Reconciled(elements, tuple([f.se_m for f in published]), existence, still_held,
                      outcomes.count(Outcome.ADDED), removed,
                      outcomes.count(Outcome.MODIFIED) + outcomes.count(Outcome.SHIFTED),
                      outcomes.count(Outcome.UNCHANGED))
