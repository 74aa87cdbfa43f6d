"""Points and polylines as ``(N, 2)`` float64 arrays: duplicates, lengths, normalisation.

Closed rings (crosswalks) are stored without repeating the first point at the end; every
function that takes ``closed=True`` treats the last point as connected to the first.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

#: Points, lines and stacks of them: float64 arrays whose last axis is (x, y). The same alias
#: as ``domain.FloatArray``; geometry sits below the domain and imports nothing of the package.
FloatArray = NDArray[np.float64]

Scalar = TypeVar("Scalar", bound=np.generic)

#: Consecutive points closer than this (metres, or normalised units) count as duplicates.
DUPLICATE_EPS = 1e-9


def dedupe_consecutive(points: FloatArray, closed: bool = False) -> FloatArray:
    """Drop consecutive (and, for rings, wrap-around) duplicate points."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 2:
        return pts.copy()
    step = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    keep = np.concatenate([[True], step > DUPLICATE_EPS])
    out = pts[keep]
    if closed:
        while len(out) > 1 and np.linalg.norm(out[-1] - out[0]) <= DUPLICATE_EPS:
            out = out[:-1]
    return out


def dedupe_consecutive_many(lines: Sequence[FloatArray]) -> list[FloatArray]:
    """:func:`dedupe_consecutive` of many open polylines (bit for bit), in one pass."""
    if not lines:
        return []
    arrays = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in lines]
    sizes = np.array([len(p) for p in arrays], dtype=np.int64)
    pts, kept = dedupe_consecutive_flat(np.concatenate(arrays), sizes)
    return split_rows(pts, kept)


def dedupe_consecutive_flat(
    pts: FloatArray, sizes: NDArray[np.int64], only: NDArray[np.bool_] | None = None
) -> tuple[FloatArray, NDArray[np.int64]]:
    """:func:`dedupe_consecutive_many` of the open polylines ``pts`` ``(N, 2)`` holds one after
    another (``sizes`` points each), kept flat: the kept points and each line's count of them.
    ``only``: which lines are deduplicated (the others keep every point); all when None."""
    keep = np.ones(len(pts), dtype=bool)
    if len(pts) > 1:
        keep[1:] = np.linalg.norm(pts[1:] - pts[:-1], axis=1) > DUPLICATE_EPS
    if only is not None:
        keep |= (~only).repeat(sizes)
    ends = sizes.cumsum()
    keep[(ends - sizes)[sizes > 0]] = True  # every line keeps its first point
    line_of = np.arange(len(sizes)).repeat(sizes)
    return pts[keep], np.bincount(line_of[keep], minlength=len(sizes))


def dedupe_consecutive_mixed_flat(
    pts: FloatArray, sizes: NDArray[np.int64], closed: NDArray[np.bool_]
) -> tuple[FloatArray, NDArray[np.int64]]:
    """:func:`dedupe_consecutive` of the polylines and rings (``closed[k]``) ``pts`` ``(N, 2)``
    holds one after another (``sizes`` points each), bit for bit, kept flat as
    :func:`dedupe_consecutive_flat` keeps them. A ring's wrap-around duplicates are trailing
    points: only a ring whose last point is not clearly apart from its first
    (``_WRAP_CHECK_M``, far beyond the rounding of either distance) is deduplicated alone to
    find how many it drops."""
    flat, kept = dedupe_consecutive_flat(pts, sizes)
    ends = np.cumsum(kept)
    rings = np.flatnonzero(closed & (kept > 1))
    gap = flat[ends[rings] - 1] - flat[ends[rings] - kept[rings]]
    close = rings[np.hypot(gap[:, 0], gap[:, 1]) <= _WRAP_CHECK_M].tolist()
    if not close:
        return flat, kept
    keep = np.ones(len(flat), dtype=bool)
    kept = kept.copy()
    raw_ends = np.cumsum(sizes)
    for r in close:
        trimmed = len(dedupe_consecutive(pts[raw_ends[r] - sizes[r]:raw_ends[r]], closed=True))
        keep[ends[r] - kept[r] + trimmed:ends[r]] = False
        kept[r] = trimmed
    return flat[keep], kept


_WRAP_CHECK_M = 2 * DUPLICATE_EPS


def split_rows(rows: NDArray[Scalar], sizes: NDArray[np.int64]) -> list[NDArray[Scalar]]:
    """``rows`` cut into consecutive runs of ``sizes`` rows (views), as ``np.split`` cuts them."""
    ends = np.cumsum(sizes).tolist()
    return [rows[a:b] for a, b in zip([0, *ends][:-1], ends, strict=True)]


def run_starts(sizes: NDArray[np.int64]) -> NDArray[np.int64]:
    """Where each of consecutive runs of ``sizes`` rows begins, and their end: ``[0, *cumsum]``."""
    starts = np.zeros(len(sizes) + 1, dtype=np.int64)
    sizes.cumsum(out=starts[1:])
    return starts


def gather_runs(
    rows: NDArray[Scalar], begin: NDArray[np.int64], sizes: NDArray[np.int64],
    reverse: NDArray[np.bool_] | None = None,
) -> tuple[NDArray[Scalar], NDArray[np.int64]]:
    """The runs ``rows[begin[k] : begin[k] + sizes[k]]`` one after another (run ``k`` backwards
    where ``reverse[k]``), and where each begins in the result (:func:`run_starts`)."""
    starts = run_starts(sizes)
    offset = (begin - starts[:-1]).repeat(sizes)
    at = np.arange(starts[-1], dtype=np.int64)
    if reverse is not None:
        # backwards, row j of run k is its row sizes[k] - 1 - j: mirrored about the run's middle
        mirror = np.where(reverse, 2 * starts[:-1] + sizes - 1, -1).repeat(sizes)
        at = np.where(mirror >= 0, mirror - at, at)
    return rows[at + offset], starts


def path_length(points: FloatArray, closed: bool = False) -> float:
    """Length of a polyline, or perimeter of a ring when ``closed``."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 2:
        return 0.0
    if closed:
        pts = np.vstack([pts, pts[:1]])
    return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())


def normalise(points_m: NDArray[np.float64], extent_m: float) -> NDArray[np.float64]:
    """Tile-local metres (origin at the tile centre) -> [0, 1] by the tile's fixed extent.

    ``extent_m`` is the tile's side length; points inside the tile map into [0, 1].
    Works on any array whose last axis is (x, y).
    """
    return np.asarray(points_m, dtype=np.float64) / extent_m + 0.5


def denormalise(points_unit: NDArray[np.float64], extent_m: float) -> NDArray[np.float64]:
    """Inverse of :func:`normalise`."""
    return (np.asarray(points_unit, dtype=np.float64) - 0.5) * extent_m


def orient_like(points: FloatArray, reference: FloatArray) -> FloatArray:
    """Return ``points`` or its reverse, whichever runs the same way as ``reference``.

    Both must have the same number of points (resample first).
    """
    forward = np.abs(points - reference).sum()
    backward = np.abs(points[::-1] - reference).sum()
    return points if forward <= backward else points[::-1].copy()
