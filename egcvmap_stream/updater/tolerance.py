"""Geometric hysteresis: how far a matched element must move before its geometry is replaced.

Standard error of a fused element ``f`` (``standard_errors``): each window trip's
elements of ``f``'s class are clipped to the tile (``extent.bounds_m``) and resampled; the
trip's offset ``d_i`` is the smallest, over its pieces, mean distance from the piece's
resampled points to ``f``'s polyline; a trip measures ``f`` when ``d_i <
measure_distance_m``. With ``m`` measuring trips, ``sigma = sqrt(sum d_i^2 / max(m - 1, 1))``
(each ``d_i`` is one trip's deviation from the fused estimate) and ``se = sigma /
sqrt(s)``, ``s = clip(f.support, 1, m)`` (``m`` when the fuser gives no support);
``se = tolerance_cap_m`` when ``m < 2`` (one trip says nothing about the spread). The
``se`` of each published geometry is remembered with it.

Tolerance of a matched pair (``tolerance``): ``clip(tolerance_k * sqrt(se_prev^2 + se^2),
tolerance_floor_m, tolerance_cap_m)``, ``se_prev`` the one remembered for the previous
geometry: ``tolerance_k`` standard deviations of the difference of two independent
estimates. The cap bounds how far the published map may lag the fused one.

Refinement: a matched element is also modified when its ``se <= refine_ratio * se_prev``
and it moved at least ``tolerance_floor_m``: a geometry set from few or scattered trips is
replaced once the evidence is markedly better (at most a few times while a window fills),
instead of lingering anywhere within the tolerance. A geometry set from a single trip
(``se_prev`` at ``tolerance_cap_m``) is refined even when the recent trips confirm it, since
they were laid onto it, by a fused element built from ``publication.evidence_trips`` trips
or more (``hysteresis``, step 4c).

The distance of a matched pair (``displacement``) is the *lateral offset on the overlap*:
the smaller of the two one-sided mean point-to-polyline distances, so a line whose ends
grew or shrank has not moved. For open lines the *extent change* is the largest distance
of an end of either line to the other; one under ``extent_tolerance_m`` alone is no
modification. For rings (crosswalks) it is the largest distance of a point of either
outline lying outside the other ring to that ring, so a crosswalk first published from a
partial view grows to the whole one the fuser later proposes; one under
``ring_extent_tolerance_m`` alone is no modification. Which of these replace a geometry,
and when the recent trips must confirm it, is step 4c of ``hysteresis``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from numpy.typing import NDArray

from egcvmap_stream.domain import ElementClass, MapElement
from egcvmap_stream.geometry.box_kernels import stack_boxes
from egcvmap_stream.geometry.boxes import box_pairs
from egcvmap_stream.geometry.segments import (
    indexed_distances,
    indexed_distances_within,
    indexed_nearest_vectors,
    indexed_polyline_mean,
)
from egcvmap_stream.geometry.sum_kernels import masked_square_sums_compiled
from egcvmap_stream.updater.config import require
from egcvmap_stream.updater.evidence import Observations
from egcvmap_stream.updater.identity import RINGS, ResampleCache, resampled_stack


@dataclass(frozen=True, slots=True)
class ToleranceConfig:
    """How far a matched element may move and still keep its published geometry (module docstring).

    ``measure_distance_m``: a trip's piece closer than this (mean distance) measures a fused
    element's position (its standard error). ``tolerance_k``, ``tolerance_floor_m``,
    ``tolerance_cap_m``: the positional tolerance ``clip(k * sqrt(se_prev^2 + se^2), floor,
    cap)``. ``refine_ratio``: a standard error fallen to this share of the remembered one
    replaces a geometry that moved ``tolerance_floor_m``. ``extent_tolerance_m``: a line
    that grew or shrank by less is no modification; ``ring_extent_tolerance_m`` the same
    for a ring (chosen on simulator validation seeds, 900,000+).
    """

    measure_distance_m: float = 1.5
    tolerance_floor_m: float = 0.15
    tolerance_k: float = 3.0
    tolerance_cap_m: float = 0.7
    refine_ratio: float = 0.5
    extent_tolerance_m: float = 10.0
    ring_extent_tolerance_m: float = 2.0

    def __post_init__(self) -> None:
        section = "tolerance"
        require(self, section, "measure_distance_m", self.measure_distance_m > 0, "must be > 0")
        require(self, section, "tolerance_floor_m", self.tolerance_floor_m > 0, "must be > 0")
        require(self, section, "tolerance_k", self.tolerance_k >= 0, "must be >= 0")
        require(self, section, "tolerance_cap_m", self.tolerance_cap_m >= self.tolerance_floor_m,
                "must be >= tolerance_floor_m")
        require(self, section, "refine_ratio", 0 <= self.refine_ratio < 1, "must be in [0, 1)")
        require(self, section, "extent_tolerance_m", self.extent_tolerance_m >= 0, "must be >= 0")
        require(self, section, "ring_extent_tolerance_m", self.ring_extent_tolerance_m >= 0, "must be >= 0")

    def extent_tolerance_of(self, cls: ElementClass) -> float:
        """How far an element of ``cls`` must grow or shrink to be modified by it alone."""
        return self.ring_extent_tolerance_m if cls in RINGS else self.extent_tolerance_m


def standard_errors(
    fused: Sequence[MapElement],
    observations: Sequence[Observations],
    config: ToleranceConfig,
    n: int,
    cache: ResampleCache | None = None,
) -> list[float]:
    """Each fused element's positional standard error ``se`` (module docstring), by class."""
    out = [config.tolerance_cap_m] * len(fused)
    every = resampled_stack(fused, n, cache)
    at = np.zeros(len(fused), dtype=np.intp) if cache is None else cache.rows(fused, n)  # rows of the table
    boxes = stack_boxes(every) if len(fused) else np.zeros((0, 4))  # every element's at once
    for cls in ElementClass:
        idx = [i for i, e in enumerate(fused) if e.cls is cls]
        per_trip = [obs[cls] for obs in observations if cls in obs]
        if not idx or not per_trip:
            continue
        stack = every[idx]
        pieces = np.concatenate(per_trip)
        owner = np.repeat(np.arange(len(per_trip)), [p.shape[0] for p in per_trip])
        # A mean distance under r needs a point within r: only nearby boxes can observe.
        # every (element, piece) pair measured in one pass
        cols, rows = box_pairs(boxes[idx], stack_boxes(pieces), config.measure_distance_m)
        if cache is None:
            dist = indexed_polyline_mean(pieces, stack, cls in RINGS, rows, cols)
        else:  # the same distances, measured on the table's segments (set up once), and means; a
            # pair found beyond the measuring distance (inf) measures nothing either way
            measured = indexed_distances_within(pieces[rows], cache.segments(n, cls in RINGS), at[idx][cols],
                                                config.measure_distance_m)
            dist = np.add.reduce(measured, axis=1) / measured.shape[1]
        nearest = np.full((len(idx), len(per_trip)), np.inf)
        np.minimum.at(nearest, (cols, owner[rows]), dist)  # each trip's nearest piece
        within = nearest < config.measure_distance_m
        count = np.add.reduce(within, axis=1)
        spread = (count >= 2).nonzero()[0].tolist()  # one observation tells nothing about the spread
        if not spread:
            continue
        # each element's sum of squares as numpy sums it alone; the rest element-wise at once
        squares = masked_square_sums_compiled(nearest, within, np.array(spread, dtype=np.intp))
        m = count[spread]
        sigma = np.sqrt(squares / (m - 1))
        support = [fused[idx[col]].support for col in spread]
        unknown = np.array([s is None for s in support])
        given = np.array([1 if s is None else s for s in support], dtype=np.int64)
        supporting = np.where(unknown, m, np.minimum(np.maximum(given, 1), m))
        for col, se in zip(spread, (sigma / np.sqrt(supporting)).tolist(), strict=True):
            out[idx[col]] = se
    return out


def tolerance(previous_se_m: float, se_m: float, config: ToleranceConfig) -> float:
    """``clip(k * sqrt(se_prev^2 + se^2), floor, cap)``: k deviations of the estimates' difference."""
    spread = config.tolerance_k * math.hypot(previous_se_m, se_m)
    return min(max(spread, config.tolerance_floor_m), config.tolerance_cap_m)


def positional_tolerance(
    fused: MapElement, observations: Sequence[Observations], config: ToleranceConfig, n: int,
    previous_se_m: float,
) -> float:
    """The hysteresis tolerance of one fused element against a previous one of ``previous_se_m``."""
    return tolerance(previous_se_m, standard_errors([fused], observations, config, n)[0], config)


def moved(
    prev: MapElement,
    cand: MapElement,
    previous_se_m: float,
    se_m: float,
    confirmed: bool,
    config: ToleranceConfig,
    n: int,
    cache: ResampleCache | None = None,
    measured: tuple[float, float, float] | None = None,
    confirmed_refine_support: int | None = None,
) -> bool:
    """Whether a matched element's new geometry replaces the published one (``hysteresis``, step 4c).

    ``confirmed``: the recent covering trips observed the fused geometry no more often than
    the published one, so neither a lateral jitter nor a shorter fused line (a fragment)
    replaces it; only a refinement of a geometry set from a single trip (``previous_se_m``
    at ``tolerance_cap_m``) that does not shrink it, by a candidate the fuser built from at
    least ``confirmed_refine_support`` trips (its ``support``; never when None or unknown),
    does. ``measured``: ``displacement(prev, cand)`` when already measured.
    """
    offset, grown, shrunk = displacement(prev, cand, n, cache) if measured is None else measured
    extent_tolerance = config.extent_tolerance_of(prev.cls)
    if grown >= extent_tolerance:
        return True
    refined = se_m <= config.refine_ratio * previous_se_m and offset >= config.tolerance_floor_m
    if confirmed:
        # The recent trips all see the published geometry where it is; but they were laid onto
        # it (``evidence.trip_offset``), so for a geometry one trip set they confirm it whatever
        # its error: a refinement that does not shrink it replaces it still, once enough trips
        # built it (a standard error from two or three trips is itself too loose to lock in).
        well_built = (confirmed_refine_support is not None and cand.support is not None
                      and cand.support >= confirmed_refine_support)
        return (refined and well_built and shrunk < extent_tolerance
                and previous_se_m >= config.tolerance_cap_m)
    if shrunk >= extent_tolerance:
        return True
    return refined or offset >= tolerance(previous_se_m, se_m, config)


def displacement(
    a: MapElement, b: MapElement, n: int, cache: ResampleCache | None = None
) -> tuple[float, float, float]:
    """``(offset, grown, shrunk)`` from element ``a`` to ``b`` of the same class, metres.

    ``offset``: the lateral offset on the overlap, the smaller one-sided mean
    point-to-polyline distance of the two resampled elements (for rings the symmetric
    mean: their outline is all overlap). For open lines, ``grown`` is the largest distance
    of an end of ``b`` to ``a`` (how far ``b`` extends beyond ``a``), ``shrunk`` the same
    from ``a``'s ends to ``b``. For rings, ``grown`` is the largest distance to ``a``'s
    outline of a point of ``b``'s outline outside ``a`` (0 when ``b`` lies within ``a``),
    ``shrunk`` the same from ``a`` to ``b``.
    """
    return displacements([a], [b], n, cache)[0]


def displacements(
    a: Sequence[MapElement], b: Sequence[MapElement], n: int, cache: ResampleCache | None = None
) -> list[tuple[float, float, float]]:
    """``displacement(a[k], b[k])`` of each pair, all pairs of lines (and of rings) measured at once."""
    cache = ResampleCache() if cache is None else cache
    out = [(0.0, 0.0, 0.0)] * len(a)
    for closed in (False, True):
        pairs = [k for k, e in enumerate(a) if (e.cls in RINGS) is closed]
        if not pairs:
            continue
        rows_a = cache.rows([a[k] for k in pairs], n)
        rows_b = cache.rows([b[k] for k in pairs], n)
        table, segments = cache.table(n), cache.segments(n, closed)
        a_points_to_b = indexed_distances(table[rows_a], segments, rows_b)
        b_points_to_a = indexed_distances(table[rows_b], segments, rows_a)
        a_to_b = np.add.reduce(a_points_to_b, axis=1) / n  # the mean
        b_to_a = np.add.reduce(b_points_to_a, axis=1) / n
        if closed:
            b_beyond_a = _farthest_outside(table[rows_b], table[rows_a], b_points_to_a)  # grown
            a_beyond_b = _farthest_outside(table[rows_a], table[rows_b], a_points_to_b)  # shrunk
            offsets = ((a_to_b + b_to_a) / 2.0).tolist()
            for k, offset, g, s in zip(pairs, offsets, b_beyond_a, a_beyond_b, strict=True):
                out[k] = (offset, g, s)
            continue
        ends = [0, n - 1]
        to_a = indexed_nearest_vectors(table[rows_b][:, ends], segments, rows_a)  # b's ends to a
        to_b = indexed_nearest_vectors(table[rows_a][:, ends], segments, rows_b)
        grown, shrunk = np.hypot(to_a[..., 0], to_a[..., 1]), np.hypot(to_b[..., 0], to_b[..., 1])
        for k, offset, g, s in zip(pairs, np.minimum(a_to_b, b_to_a).tolist(), grown.max(axis=1).tolist(),
                                   shrunk.max(axis=1).tolist(), strict=True):
            out[k] = (offset, g, s)
    return out


def _farthest_outside(points: NDArray[np.float64], rings: NDArray[np.float64],
                      distances: NDArray[np.float64]) -> list[float]:
    """Per pair ``k``: the largest of ``distances[k]`` (each point of ``points[k]`` to the
    outline of ring ``rings[k]``) over the points outside that ring; 0 when none is."""
    inside = shapely.contains_xy(shapely.polygons(rings)[:, None], points[..., 0], points[..., 1])
    result: list[float] = np.where(inside, 0.0, distances).max(axis=1).tolist()  # distances are >= 0
    return result
