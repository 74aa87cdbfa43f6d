"""Batched array operations on polylines and rings that only fusion uses (pure numpy).

Lines are ``(N, 2)`` float arrays in metres; stacks are ``(E, P, 2)``. Everything here works
on many lines or pairs at once, so that a tile's worth of elements costs a handful of numpy
calls rather than one per element.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from egcvmap_stream.domain import FloatArray
from egcvmap_stream.geometry.resampling import concat_axis, sample_axis


def end_tangents(lines: Sequence[FloatArray], reach_m: float = 3.0) -> FloatArray:
    """``(E, 2, 2)``: unit directions pointing out of each line at its start and its end,
    averaged over the last ``reach_m``."""
    axis, pts, start, length = concat_axis(lines, False)
    reach = np.minimum(reach_m, length)
    inner = sample_axis(axis, pts, np.stack([start + reach, start + length - reach], axis=1))
    ends = np.stack([np.stack([ln[0], ln[-1]]) for ln in lines])
    v = ends - inner
    norm = np.sqrt((v**2).sum(axis=2, keepdims=True))
    return np.where(norm > 1e-9, v / np.maximum(norm, 1e-9), 0.0)


def column_median(values: FloatArray) -> FloatArray:
    """Median of each column ignoring NaN (NaN where a column has no value)."""
    ordered = np.sort(values, axis=0)  # NaN last
    count = np.isfinite(values).sum(axis=0)
    cols = np.arange(values.shape[1])
    lo = ordered[np.maximum((count - 1) // 2, 0), cols]
    hi = ordered[np.minimum(count // 2, len(values) - 1), cols]
    return np.where(count > 0, (lo + hi) / 2.0, np.nan)


def every_other(line: FloatArray) -> FloatArray:
    """Every other vertex, always keeping the last."""
    if len(line) <= 3:
        return line
    return np.vstack([line[:-1:2], line[-1:]])


def align_ring(ring: FloatArray, reference: FloatArray) -> FloatArray:
    """The start point and direction of ``ring`` (both ``(P, 2)``) closest to ``reference`` (L1)."""
    return align_rings(ring[None], reference)[0]


def align_rings(rings: FloatArray, reference: FloatArray) -> FloatArray:
    """:func:`align_ring` of each of ``rings`` ``(R, P, 2)`` to one ``reference`` ``(P, 2)``."""
    r, p = rings.shape[:2]
    idx = (np.arange(p)[None, :] + np.arange(p)[:, None]) % p
    candidates = np.concatenate([rings[:, idx], rings[:, ::-1][:, idx]], axis=1)  # (R, 2P, P, 2)
    # summed over each candidate's flattened points, the order one ring alone is summed in
    cost = np.abs(candidates - reference[None, None]).reshape(r, 2 * p, p * 2).sum(axis=2)
    return candidates[np.arange(r), np.argmin(cost, axis=1)]
