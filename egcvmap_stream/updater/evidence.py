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

* Before either is read, each trip is laid onto the published map (``trip_offset``).

``evidence_matrix`` gives, per element and trip (oldest first), ``OBSERVED``, ``MISSED``
or ``UNCOVERED``. The rules built on them are in ``hysteresis`` (module docstring), the
reading of the most recent covering trips in ``publication``. Elements are resampled to
``n`` points (``IdentityConfig.resample_points``).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from operator import attrgetter

import numpy as np
import shapely
from numpy.typing import NDArray

from egcvmap_stream.coverage import Coverage, ring_contains, ring_polygon
from egcvmap_stream.domain import ElementClass, LocalTrip, MapElement, TileExtent
from egcvmap_stream.geometry.alignment_kernels import (
    alignment_round_compiled,
    run_sums_compiled,
    segment_index,
)
from egcvmap_stream.geometry.box_kernels import bounding_boxes_compiled
from egcvmap_stream.geometry.boxes import radius_gap
from egcvmap_stream.geometry.count_kernels import grouped_near_shares_compiled
from egcvmap_stream.geometry.ring_inside_kernels import AMBIGUOUS, INSIDE, rings_points_compiled
from egcvmap_stream.updater.config import require
from egcvmap_stream.updater.identity import RINGS, ResampleCache, resampled_stack

Observations = dict[ElementClass, NDArray[np.float64]]  # class -> (M, n, 2) resampled pieces

OBSERVED = 1
MISSED = 0
UNCOVERED = -1


@dataclass(frozen=True, slots=True)
class EvidenceConfig:
    """What counts as a trip covering and observing an element (module docstring).

    ``cover_share``, ``sight_length_m``: a trip covers an element when it looked at
    ``min(sight_length_m, cover_share * length)`` of it. ``coverage_cell_m``,
    ``coverage_dilate_m``: the raster of a trip's estimated coverage when it sent no ring.
    ``observe_share``, ``observe_distance_m``: a covering trip observes an element when
    that share of its covered points lies that close to the trip's same-class pieces (twice
    ``observe_distance_m`` is also how close a fused line may lie along a kept one before it
    is a piece of it: ``hysteresis.duplicate_distance_m``; keep it under half the spacing of
    parallel markings).
    ``align_radius_m``, ``align_min_points``: how a trip is laid onto the published map
    (``trip_offset``). Chosen on simulator validation seeds (900,000+), classical fuser.
    """

    cover_share: float = 0.5
    sight_length_m: float = 5.0
    coverage_cell_m: float = 2.0
    coverage_dilate_m: float = 6.0
    observe_share: float = 0.3
    observe_distance_m: float = 1.0
    align_radius_m: float = 1.5
    align_min_points: int = 20

    def __post_init__(self) -> None:
        section = "evidence"
        require(self, section, "cover_share", 0 < self.cover_share <= 1, "must be in (0, 1]")
        require(self, section, "sight_length_m", self.sight_length_m > 0, "must be > 0")
        require(self, section, "coverage_cell_m", self.coverage_cell_m > 0, "must be > 0")
        require(self, section, "coverage_dilate_m", self.coverage_dilate_m >= 0, "must be >= 0")
        require(self, section, "observe_share", 0 < self.observe_share <= 1, "must be in (0, 1]")
        require(self, section, "observe_distance_m", self.observe_distance_m > 0, "must be > 0")
        require(self, section, "align_radius_m", self.align_radius_m > 0, "must be > 0")
        require(self, section, "align_min_points", self.align_min_points >= 1, "must be >= 1")


@dataclass(frozen=True, slots=True)
class TripEvidence:
    """One window trip as evidence: its resampled pieces by class, where it looked.

    ``coverage``: the trip's coverage ring (``(N, 2)``, at least three points: the area GEOS
    makes of it, ``coverage.ring_contains``), its estimated coverage raster, or None for
    evidence built by hand that looked everywhere. ``aligned``: the trip's latest
    ``trip_offset`` and the reference it was measured against (``remembered_trip_offsets``),
    32 bytes, empty before the first.
    """

    observations: Observations
    coverage: NDArray[np.float64] | Coverage | None
    aligned: bytes = field(default=b"", compare=False, repr=False)

    @classmethod
    def of(cls, observations: Observations, coverage_m: NDArray[np.float64] | None) -> TripEvidence:
        """``coverage_m``: the trip's coverage ring in tile-local metres (None: everywhere)."""
        ringed = coverage_m is not None and len(coverage_m) >= 3
        return cls(observations, coverage_m if ringed else None)

    @classmethod
    def of_trip(
        cls, observations: Observations, coverage_m: NDArray[np.float64] | None, extent: TileExtent,
        config: EvidenceConfig,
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
        return ring_contains(self.coverage, points)


def trip_offset(
    observations: Observations, reference: Sequence[MapElement], config: EvidenceConfig, n: int
) -> NDArray[np.float64]:
    """The translation that best lays a trip's pieces onto the published map, metres.

    A trip's position error is mostly one offset shared by everything it saw (its GNSS
    bias), as large as the spacing of parallel lines, so evidence is read after undoing
    it. Three rounds of closest points, within ``align_radius_m``, half and a quarter of it:
    each piece point that close to a
    published same-class element pulls along its nearest-point vector ``v``; the step
    ``t`` solves ``(sum u u^T + eps I) t = sum v`` (``u = v / |v|``: only the offset across
    lines is measured, along a line it stays 0). Zero with fewer than ``align_min_points``
    such points, or without a published map.
    """
    return trip_offsets([observations], reference, config, n)[0]


def trip_offsets(
    observations: Sequence[Observations],
    reference: Sequence[MapElement],
    config: EvidenceConfig,
    n: int,
    cache: ResampleCache | None = None,
) -> list[NDArray[np.float64]]:
    """``trip_offset`` of each trip, all trips' points measured together in each round."""
    if not reference:
        return [np.zeros(2) for _ in observations]
    index = _AlignmentIndex.of(reference, n, cache)
    # Each trip's pull vectors are read class by class in the order of its observations, points
    # in order: the pieces are gathered in that order, each stack of them with its trip, the
    # class's place in the index, its pieces and their points.
    stacks, meta = [], []
    for i, obs in enumerate(observations):
        for cls, stack in obs.items():
            for c, known in enumerate(index.classes):
                if known is cls and stack.shape[0]:
                    stacks.append(stack)
                    meta.append((i, c, stack.shape[0], stack.shape[1]))
    table = np.array(meta, dtype=np.intp).reshape(-1, 4)
    points = np.concatenate(stacks, axis=None).reshape(-1, 2) if stacks else np.zeros((0, 2))
    x, y = np.ascontiguousarray(points[:, 0]), np.ascontiguousarray(points[:, 1])
    piece_trip, piece_class = np.repeat(table[:, 0], table[:, 2]), np.repeat(table[:, 1], table[:, 2])
    piece_points = np.repeat(table[:, 3], table[:, 2])
    offsets = np.zeros((len(observations), 2))
    active = np.ones(len(observations), dtype=bool)
    for radius in (config.align_radius_m, config.align_radius_m / 2, config.align_radius_m / 4):
        # A point's nearest segment closer than the radius lies on a line of its class (and in a
        # unit) whose box is that close: only those are measured; points without pull nothing.
        v_all, counts = alignment_round_compiled(
            x, y, piece_points, piece_trip, piece_class, active, offsets, index.first_line, index.boxes,
            index.first_unit, index.units, index.unit_boxes, radius_gap(radius), radius, index.sx,
            index.sy, index.vx, index.vy, index.den)  # by trip, then class, points in order
        norm = np.hypot(v_all[:, 0], v_all[:, 1])
        unit_all = v_all / np.where(norm > 0, norm, 1.0)[:, None]
        ends = counts.cumsum()
        enough = active & (counts >= config.align_min_points)
        offsets[active & ~enough] = 0.0  # too few pulls: no offset, and no more rounds
        active = enough
        still = active.nonzero()[0]
        if len(still):  # every trip's step in one solve (each system solved as on its own)
            lo, hi, pulls = ends[still] - counts[still], ends[still], counts[still].tolist()
            # each trip's own array, as BLAS saw it when measured alone (sliced and copied in C)
            units = map(np.ndarray.copy, map(unit_all.__getitem__, map(slice, lo.tolist(), hi.tolist())))
            normals = np.array([u.T @ u + 1e-3 * k * _EYE for u, k in zip(units, pulls, strict=True)])
            sums = run_sums_compiled(v_all, lo, hi)  # as np.add.reduce
            offsets[still] = offsets[still] + _solve(normals, sums[..., None])[..., 0]
    return list(offsets)


_EYE = np.eye(2)
# ``np.linalg.solve``'s own gufunc (LAPACK gesv per system), without its two dozen Python checks: the
# systems are float64 and positive definite (``u^T u + eps I``), so never singular.
_gesv = getattr(getattr(np.linalg, "_umath_linalg", None), "solve", None)


def _solve(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """``np.linalg.solve(a, b)`` for stacks of 2x2 systems and 2x1 right-hand sides; its gufunc
    directly where this numpy has it under that private name (the same LAPACK call)."""
    if _gesv is None:
        return np.asarray(np.linalg.solve(a, b), dtype=np.float64)
    solved: NDArray[np.float64] = _gesv(a, b, signature="dd->d")
    return solved


@dataclass(frozen=True, slots=True)
class _AlignmentIndex:
    """The reference's lines of every class as one ``SegmentIndex``-like table of units: class
    ``c``'s lines are ``first_line[c] .. first_line[c + 1] - 1``, line ``b``'s units
    ``first_unit[b] ..`` (``units[b]`` of them), each class's index as ``SegmentIndex.of`` makes it."""

    classes: list[ElementClass]
    first_line: NDArray[np.intp]
    boxes: NDArray[np.float64]
    first_unit: NDArray[np.intp]
    units: NDArray[np.intp]
    unit_boxes: NDArray[np.float64]
    sx: NDArray[np.float64]
    sy: NDArray[np.float64]
    vx: NDArray[np.float64]
    vy: NDArray[np.float64]
    den: NDArray[np.float64]

    @classmethod
    def of(cls, reference: Sequence[MapElement], n: int, cache: ResampleCache | None) -> _AlignmentIndex:
        every = resampled_stack(reference, n, cache)
        present = [e.cls for e in reference]
        classes = [c for c in _CLASSES if c in present]
        indexes = [segment_index(every[[k for k, e in enumerate(reference) if e.cls is c]], c in RINGS)
                   for c in classes]
        lines = np.array(list(map(len, map(attrgetter("boxes"), indexes))), dtype=np.intp)
        per_line = np.array([seg.units for seg in indexes], dtype=np.intp).repeat(lines)
        first_unit = per_line.cumsum() - per_line
        first_line = np.concatenate([[0], lines.cumsum()]).astype(np.intp)
        # each array of every class's index, one after another (read in C, no call per class)
        boxes, unit_boxes, sx, sy, vx, vy, den = [np.concatenate(list(map(attrgetter(name), indexes)))
                                                  for name in _JOINED]
        return cls(classes, first_line, boxes, first_unit.astype(np.intp), per_line, unit_boxes, sx, sy, vx,
                   vy, den)


_JOINED = ("boxes", "unit_boxes", "sx", "sy", "vx", "vy", "den")  # the SegmentIndex arrays joined


_CLASSES = tuple(ElementClass)


def remembered_trip_offsets(
    trips: Sequence[TripEvidence],
    reference: Sequence[MapElement],
    config: EvidenceConfig,
    n: int,
    cache: ResampleCache | None = None,
) -> list[NDArray[np.float64]]:
    """``trip_offsets`` of the trips' observations, each remembered with its trip while the
    reference is the same.

    A trip's offset depends only on its own observations and the reference (each trip's
    rounds and solve are its own), so a trip measured against the same reference before (the
    published map unchanged, in a sliding window every trip but the newest) is not measured
    again. The reference is known by a digest of its resampled points, classes and the
    alignment's parameters; each trip keeps its latest offset and that digest (32 bytes).
    """
    offsets = np.zeros((len(trips), 2))
    if not reference:
        return list(offsets)
    key = _reference_key(reference, config, n, cache)
    missing = [k for k, trip in enumerate(trips) if trip.aligned[:_KEY_BYTES] != key]
    if missing:
        measured = trip_offsets([trips[k].observations for k in missing], reference, config, n, cache)
        for k, offset in zip(missing, measured, strict=True):
            object.__setattr__(trips[k], "aligned", key + offset.tobytes())  # the trip's own memo
    offsets[:] = np.frombuffer(b"".join([trip.aligned[_KEY_BYTES:] for trip in trips]),
                               dtype=np.float64).reshape(-1, 2)
    return list(offsets)


_KEY_BYTES = 16


def _reference_key(
    reference: Sequence[MapElement], config: EvidenceConfig, n: int, cache: ResampleCache | None,
) -> bytes:
    """A digest of everything ``trip_offsets`` reads of the reference and the configuration."""
    digest = hashlib.blake2b(resampled_stack(reference, n, cache).tobytes(), digest_size=_KEY_BYTES)
    digest.update("|".join([e.cls for e in reference]).encode())  # the wire names
    digest.update(np.array([n, config.align_min_points], dtype=np.int64).tobytes())
    digest.update(np.array([config.align_radius_m], dtype=np.float64).tobytes())
    return digest.digest()


def evidence_matrix(
    elements: Sequence[MapElement],
    trips: Sequence[TripEvidence],
    offsets: Sequence[NDArray[np.float64]],
    config: EvidenceConfig,
    n: int,
    distance_m: float | None = None,
) -> NDArray[np.int8]:
    """``(E, T)``: ``OBSERVED``, ``MISSED`` or ``UNCOVERED`` for each element and trip.

    ``distance_m``: the observation radius, ``observe_distance_m`` unless given.

    ``offsets[t]``: trip ``t``'s translation onto the published map (``trip_offset``),
    added to its pieces and coverage before reading them.
    """
    radius = config.observe_distance_m if distance_m is None else distance_m
    return evidence_matrices(elements, trips, offsets, config, n, (radius,))[0]


def evidence_matrices(
    elements: Sequence[MapElement],
    trips: Sequence[TripEvidence],
    offsets: Sequence[NDArray[np.float64]],
    config: EvidenceConfig,
    n: int,
    radii: Sequence[float],
    cache: ResampleCache | None = None,
) -> list[NDArray[np.int8]]:
    """``evidence_matrix`` for each radius of ``radii``: all elements and trips measured at once."""
    if not elements or not trips or not radii:
        return [np.full((len(elements), len(trips)), UNCOVERED, dtype=np.int8) for _ in radii]
    return _observed(elements, trips, config, radii, _Frames.of(elements, trips, offsets, config, n, cache))


def evidence_and_weights(
    elements: Sequence[MapElement],
    trips: Sequence[TripEvidence],
    offsets: Sequence[NDArray[np.float64]],
    config: EvidenceConfig,
    n: int,
    radii: Sequence[float],
    cache: ResampleCache | None = None,
) -> tuple[list[NDArray[np.int8]], NDArray[np.float64]]:
    """``evidence_matrices`` and ``pass_weights`` together, each trip's coverage read once."""
    if not elements or not trips:
        none = np.zeros((len(elements), len(trips)))
        return evidence_matrices(elements, trips, offsets, config, n, radii), none
    frames = _Frames.of(elements, trips, offsets, config, n, cache)
    return _observed(elements, trips, config, radii, frames), frames.weights()


@dataclass(frozen=True, slots=True)
class _Frames:
    """Every element's resampled points in every trip's frame, which the trip looked at, and
    which passes cover the element (``_covering``)."""

    pts: NDArray[np.float64]  # (T, E, n, 2)
    inside: NDArray[np.bool_]  # (T, E, n)
    share: NDArray[np.float64]  # (T, E): the covered share of each element
    covered: NDArray[np.bool_]  # (T, E)

    @classmethod
    def of(
        cls, elements: Sequence[MapElement], trips: Sequence[TripEvidence],
        offsets: Sequence[NDArray[np.float64]], config: EvidenceConfig, n: int, cache: ResampleCache | None,
    ) -> _Frames:
        stack = resampled_stack(elements, n, cache)
        pts = stack[None] - np.asarray(offsets, dtype=np.float64)[:, None, None, :]  # trip frames
        inside = _inside(pts, trips)
        share = np.add.reduce(inside, axis=2) / inside.shape[2]  # the mean: whole counts, exact
        return cls(pts, inside, share, _covering(share, stack, elements, config))

    def weights(self) -> NDArray[np.float64]:
        """``pass_weights``."""
        return np.where(self.covered, self.share, 0.0).T


def _observed(
    elements: Sequence[MapElement], trips: Sequence[TripEvidence], config: EvidenceConfig,
    radii: Sequence[float], frames: _Frames,
) -> list[NDArray[np.int8]]:
    out = [np.full((len(elements), len(trips)), UNCOVERED, dtype=np.int8) for _ in radii]
    if not radii:
        return out
    reach = max(radii)
    pts, inside, covered = frames.pts, frames.inside, frames.covered
    classes = [e.cls for e in elements]
    for cls in set(classes):
        of_cls = np.array([c is cls for c in classes])
        tt, ee = (covered & of_cls[None, :]).nonzero()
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
        sizes = np.zeros(len(trips), dtype=np.intp)
        sizes[have] = [p.shape[0] for p in pieces]
        starts = sizes.cumsum() - sizes  # trip t's pieces, in the order of the trips
        seg = segment_index(np.concatenate(pieces), cls in RINGS)
        sub = pts[tt, ee]  # (G, n, 2)
        # each element's looked-at points against its own trip's pieces only, those whose box is
        # near: whether at least observe_share of them lie within each radius
        seen = grouped_near_shares_compiled(
            np.ascontiguousarray(sub[..., 0]), np.ascontiguousarray(sub[..., 1]), inside[tt, ee],
            np.array(radii, dtype=np.float64), config.observe_share, bounding_boxes_compiled(sub), starts[tt],
            starts[tt] + sizes[tt], seg.boxes, seg.units, seg.unit_boxes, radius_gap(reach), seg.sx, seg.sy,
            seg.vx, seg.vy, seg.den)
        for o, observed in zip(out, seen, strict=True):
            o[ee, tt] = np.where(observed, OBSERVED, MISSED)
    return out


def pass_weights(
    elements: Sequence[MapElement],
    trips: Sequence[TripEvidence],
    offsets: Sequence[NDArray[np.float64]],
    config: EvidenceConfig,
    n: int,
    cache: ResampleCache | None = None,
) -> NDArray[np.float64]:
    """``(E, T)``: each covering pass's weight, the covered share of the element; 0 if not covering."""
    if not elements or not trips:
        return np.zeros((len(elements), len(trips)))
    return _Frames.of(elements, trips, offsets, config, n, cache).weights()


def _inside(pts: NDArray[np.float64], trips: Sequence[TripEvidence]) -> NDArray[np.bool_]:
    """``(T, E, n)``: which of each element's points (in each trip's frame) the trip looked at
    (``TripEvidence.covers``); when every trip sent its ring, all of them tested in one call."""
    rings = [trip.coverage for trip in trips if trip.coverage.__class__ is np.ndarray]
    if len(rings) < len(trips):
        return np.stack([trip.covers(pts[t]) for t, trip in enumerate(trips)])
    flat = pts.reshape(len(trips), -1, 2)
    flags = rings_points_compiled(np.concatenate(rings), np.cumsum(list(map(len, rings))), flat)
    inside = flags == INSIDE
    for t in np.logical_or.reduce(flags == AMBIGUOUS, axis=1).nonzero()[0].tolist():  # rounding: GEOS decides
        ask = flags[t] == AMBIGUOUS
        inside[t, ask] = shapely.contains_xy(ring_polygon(rings[t]), flat[t, ask, 0], flat[t, ask, 1])
    return inside.reshape(pts.shape[:-1])


def _covering(
    share: NDArray[np.float64], stack: NDArray[np.float64], elements: Sequence[MapElement],
    config: EvidenceConfig,
) -> NDArray[np.bool_]:
    """``(T, E)``: passes whose covered part is at least ``min(sight_length_m, cover_share * length)``."""
    closed = np.array([e.cls in RINGS for e in elements])
    step = stack[:, 1:] - stack[:, :-1]  # np.diff, without its Python calls
    seg = np.add.reduce(np.hypot(step[..., 0], step[..., 1]), axis=1)
    wrap = np.hypot(stack[:, 0, 0] - stack[:, -1, 0], stack[:, 0, 1] - stack[:, -1, 1])
    length = seg + np.where(closed, wrap, 0.0)  # (E,)
    need = np.minimum(config.sight_length_m, config.cover_share * length)
    return share * length >= need[None, :] - 1e-9
