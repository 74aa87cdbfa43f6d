"""Stable element ids across versions: polyline distances and one-to-one matching.

Distances here are the *polyline* Chamfer distance: like the StreamMapNet Chamfer
(``geometry.chamfer_distance``), the mean of nearest distances in both directions,
averaged, but measured from each resampled point to the other element's polyline (its
segments, the closing one included for rings) instead of to its resampled points. It
does not depend on where the resampled points happen to fall along the line, so two
resamplings of the same line are at distance 0 whatever their endpoints' spacing.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from operator import itemgetter

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from egcvmap_stream.domain import ElementClass, MapElement
from egcvmap_stream.geometry import boxes_near
from egcvmap_stream.geometry.box_kernels import bounding_boxes_compiled
from egcvmap_stream.geometry.row_kernels import resample_rows
from egcvmap_stream.geometry.segments import (
    Segments,
    indexed_distances,
    pairwise_polyline_mean,
    point_to_polyline_mean,
    polyline_segments,
)
from egcvmap_stream.updater.config import require

_INFEASIBLE = 1e9

#: The classes whose elements are rings: ``cls in RINGS`` is ``cls.is_closed`` without a call.
RINGS: tuple[ElementClass, ...] = tuple(cls for cls in ElementClass if cls.is_closed)
_BY_VALUE = sorted(ElementClass, key=lambda cls: cls.value)  # the order classes are matched in
_DIVIDER, _STOP_LINE = ElementClass.LANE_DIVIDER, ElementClass.STOP_LINE


@dataclass(frozen=True, slots=True)
class IdentityConfig:
    """Which fused element is which published one, and how elements are measured.

    ``match_distance_m``: a fused element keeps the id of a previous element of the same
    class when one lies along the other closer than this (``match_one_to_one``).
    ``resample_points``: every element is resampled to this many points before it is
    measured, here and by the evidence and tolerance rules.
    """

    match_distance_m: float = 1.5
    resample_points: int = 20

    def __post_init__(self) -> None:
        require(self, "identity", "match_distance_m", self.match_distance_m > 0, "must be > 0")
        require(self, "identity", "resample_points", self.resample_points >= 2, "must be >= 2")


class ResampleCache:
    """Elements resampled once while the cache lives (one reconciliation), by identity.

    Every element's points are one row of a table per ``n`` (``table``, ``rows``), so a
    stack of elements is one gather, and the table's segments (``segments``) are set up
    once for every measurement against them. The elements are held, so an id is never
    reused for another element meanwhile.
    """

    __slots__ = ("_at", "_held", "_segments", "_tables")

    def __init__(self) -> None:
        self._at: dict[int, dict[int, int]] = {}  # n -> element id -> row
        self._held: list[MapElement] = []
        self._tables: dict[int, NDArray[np.float64]] = {}
        self._segments: dict[tuple[int, bool], tuple[int, Segments]] = {}

    def rows(self, elements: Sequence[MapElement], n: int) -> NDArray[np.intp]:
        """Each element's row of ``table(n)``, resampling those not seen yet (in one pass)."""
        at = self._at.get(n)
        if at is not None:
            try:  # every element seen already: the usual case
                return np.array(list(map(at.__getitem__, map(id, elements))), dtype=np.intp)
            except KeyError:
                pass
        at = self._at.setdefault(n, {})
        ids = list(map(id, elements))
        by_id = dict(zip(ids, elements, strict=True))
        if not by_id.keys() <= at.keys():
            fresh = [e for i, e in by_id.items() if i not in at]
            table = self._tables.get(n)
            start = 0 if table is None else len(table)
            rows = _resample_all(fresh, n)
            self._tables[n] = rows if table is None else np.concatenate([table, rows])
            at.update(zip(map(id, fresh), range(start, start + len(fresh)), strict=True))
            self._held.extend(fresh)
        return np.array(list(map(at.__getitem__, ids)), dtype=np.intp)

    def alias(self, element: MapElement, same: MapElement) -> MapElement:
        """``element``, made on the points and class of ``same``, known by ``same``'s rows."""
        for at in self._at.values():
            row = at.get(id(same))
            if row is not None:
                at[id(element)] = row
        self._held.append(element)
        return element

    def table(self, n: int) -> NDArray[np.float64]:
        """``(R, n, 2)``: every element resampled so far, one row each."""
        return self._tables[n]

    def segments(self, n: int, closed: bool) -> Segments:
        """The segments of every row of ``table(n)`` as lines (``closed``: as rings)."""
        table = self._tables[n]
        known = self._segments.get((n, closed))
        if known is None or known[0] != len(table):
            known = (len(table), polyline_segments(table, closed))
            self._segments[(n, closed)] = known
        return known[1]

    def stack(self, elements: Sequence[MapElement], n: int) -> NDArray[np.float64]:
        """``(E, n, 2)``: the elements' rows of ``table(n)``."""
        rows = self.rows(elements, n)
        return self.table(n)[rows] if len(rows) else np.zeros((0, n, 2), dtype=np.float64)


def resampled_stack(
    elements: Sequence[MapElement], n: int, cache: ResampleCache | None = None
) -> NDArray[np.float64]:
    """``(E, n, 2)``: each element resampled by arc length (rings without the closing point)."""
    if not elements:
        return np.zeros((0, n, 2), dtype=np.float64)
    return _resample_all(elements, n) if cache is None else cache.stack(elements, n)


def _resample_all(elements: Sequence[MapElement], n: int) -> NDArray[np.float64]:
    # one compiled pass, bit for bit geometry.resample_many
    return resample_rows([e.points for e in elements], [e.cls in RINGS for e in elements], n)[0]


def mean_distances(
    cache: ResampleCache, n: int, closed: bool, point_rows: NDArray[np.intp], line_rows: NDArray[np.intp],
) -> NDArray[np.float64]:
    """``(K,)``: the mean distance of row ``point_rows[k]``'s points to row ``line_rows[k]`` of
    ``cache.table(n)`` (as a ring when ``closed``): ``pairwise_polyline_mean`` of those rows, bit
    for bit (the same distances, summed and divided as ``mean`` does), on the table's segments."""
    distances = indexed_distances(cache.table(n)[point_rows], cache.segments(n, closed), line_rows)
    return np.add.reduce(distances, axis=1) / distances.shape[1]


def polyline_chamfer(a: MapElement, b: MapElement, n: int) -> float:
    """Symmetric polyline Chamfer distance of two elements of one class, resampled to ``n`` points."""
    stack_a, stack_b = resampled_stack([a], n), resampled_stack([b], n)
    closed = a.cls.is_closed
    a_to_b = point_to_polyline_mean(stack_a, stack_b, closed)[0, 0]
    b_to_a = point_to_polyline_mean(stack_b, stack_a, closed)[0, 0]
    return float((a_to_b + b_to_a) / 2.0)


def match_one_to_one(
    previous: Sequence[MapElement],
    current: Sequence[MapElement],
    max_distance_m: float,
    n: int,
    cache: ResampleCache | None = None,
) -> list[tuple[int, int, float]]:
    """Pairs ``(i_previous, j_current, chamfer_m)`` of elements that are the same one.

    Two elements of the same class may pair when one lies along the other: the smaller of
    the two one-sided mean distances (point to polyline) is under ``max_distance_m``, so a
    line that grew, shrank or was seen in part keeps its id. Among such pairs the
    assignment is one to one, maximises the number of pairs, then minimises their total
    symmetric polyline Chamfer distance (``scipy.optimize.linear_sum_assignment``,
    deterministic). ``chamfer_m`` is that symmetric distance. Sorted by ``j_current``.
    """
    pairs: list[tuple[int, int, float]] = []
    in_prev, in_cur = [e.cls for e in previous], [e.cls for e in current]
    classes = [cls for cls in _BY_VALUE if cls in in_prev and cls in in_cur]
    if not classes:
        return pairs
    every_prev, every_cur = resampled_stack(previous, n, cache), resampled_stack(current, n, cache)
    # A one-sided mean under the limit needs a point that close, so only pairs of one class whose
    # boxes are that close can pair; the others stay inf (infeasible). Every such pair of lines,
    # then of rings, measured in one pass each way (each pair's distances are its own).
    # classes numbered without a call (an enum's hash is a Python function)
    code_prev = np.array([0 if c is _DIVIDER else 1 if c is _STOP_LINE else 2 for c in in_prev])
    code_cur = np.array([0 if c is _DIVIDER else 1 if c is _STOP_LINE else 2 for c in in_cur])
    near = boxes_near(bounding_boxes_compiled(every_prev), bounding_boxes_compiled(every_cur), max_distance_m)
    ia, ib = (near & (code_prev[:, None] == code_cur[None, :])).nonzero()
    a_to_b = np.full((len(previous), len(current)), np.inf)
    b_to_a = np.full((len(previous), len(current)), np.inf)
    ring_pair = np.array([c in RINGS for c in in_prev], dtype=bool)[ia]
    if cache is not None:  # measured against the table's segments, set up once
        rows_prev, rows_cur = cache.rows(previous, n), cache.rows(current, n)
    for closed in (False, True):
        at = (ring_pair == closed).nonzero()[0]
        if not len(at):
            continue
        pa, pb = ia[at], ib[at]
        if cache is None:
            a_to_b[pa, pb] = pairwise_polyline_mean(every_prev[pa], every_cur[pb], closed)
            b_to_a[pa, pb] = pairwise_polyline_mean(every_cur[pb], every_prev[pa], closed)
        else:
            both = mean_distances(cache, n, closed, np.concatenate([rows_prev[pa], rows_cur[pb]]),
                                  np.concatenate([rows_cur[pb], rows_prev[pa]]))
            a_to_b[pa, pb], b_to_a[pa, pb] = both[:len(at)], both[len(at):]
    chamfer = (a_to_b + b_to_a) / 2.0
    feasible = np.minimum(a_to_b, b_to_a) < max_distance_m
    for cls in classes:
        idx_prev = [i for i, e in enumerate(previous) if e.cls is cls]
        idx_cur = [j for j, e in enumerate(current) if e.cls is cls]
        cost, ok = chamfer[idx_prev][:, idx_cur], feasible[idx_prev][:, idx_cur]
        rows, cols = linear_sum_assignment(np.where(ok, cost, _INFEASIBLE))
        found = zip(rows.tolist(), cols.tolist(), cost[rows, cols].tolist(), ok[rows, cols].tolist(),
                    strict=True)
        pairs += [(idx_prev[r], idx_cur[c], d) for r, c, d, good in found if good]
    pairs.sort(key=itemgetter(1))
    return pairs


def new_element_id(tile: str, version: int, n: int) -> str:
    """The id of the ``n``-th element born in ``version`` of ``tile``: ``<tile>-<version>-<n>``.

    Unique for ever, because versions are never reused.
    """
    return f"{tile}-{version}-{n}"
