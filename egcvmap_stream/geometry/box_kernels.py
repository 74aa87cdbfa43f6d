"""Bounding boxes, and the candidate pairs of a class's observations, in one compiled pass (numba).

``boxes.bounding_boxes`` takes a minimum and a maximum over each stack's middle axis: three
numpy calls and a strided reduction per stack. :func:`bounding_boxes_compiled` gives the
same boxes in one call (the updater boxes a few stacks per class per fusion with it).
Clustering prefilters the pairs of lines (and of rings) of different trips by their
boxes before it measures them exactly. In numpy that is four reductions, an ``(E, E)``
separation test, a triangle and a ``nonzero``; :func:`candidate_pairs_compiled` walks the
pairs once. Minima and maxima are exact and the separations are the same subtractions as
:func:`candidate_pairs_reference` (the numpy code), so the pairs are the same, in the same
order (``tests/test_box_kernels.py``). Cached on disk (``cache=True``) and compiled by
:func:`warm_up` (``kernels.warm_up`` calls it).
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.geometry.boxes import bounding_boxes, boxes_within

F64 = NDArray[np.float64]
Pairs = tuple[NDArray[np.intp], NDArray[np.intp]]


@numba.njit(cache=True, nogil=True)
def bounding_boxes_compiled(stack: F64) -> F64:
    """``bounding_boxes``: ``(E, P, 2)`` (``P >= 1``) -> ``(E, 4)`` ``[xmin, ymin, xmax, ymax]``;
    a NaN coordinate makes its box side NaN, as numpy's reductions do."""
    out = np.empty((stack.shape[0], 4))
    for e in range(stack.shape[0]):
        for axis in range(2):
            lo = hi = stack[e, 0, axis]
            for p in range(1, stack.shape[1]):
                v = stack[e, p, axis]
                if v < lo or v != v:  # once NaN, no comparison replaces it
                    lo = v
                if v > hi or v != v:
                    hi = v
            out[e, axis], out[e, 2 + axis] = lo, hi
    return out


@numba.njit(cache=True, nogil=True)
def candidate_pairs_compiled(stack: F64, trip: NDArray[np.intp], gap: float) -> Pairs:
    """The pairs ``i < j`` of ``stack`` ``(E, P, 2)`` of different trips whose boxes are
    within ``gap`` of each other on both axes, by ``i`` then ``j``."""
    boxes = bounding_boxes_compiled(stack)
    n = boxes.shape[0]
    near = np.zeros((n, n), dtype=np.bool_)
    count = 0
    for i in range(n):
        for j in range(i + 1, n):
            if trip[i] == trip[j]:
                continue
            sep_x = max(boxes[i, 0] - boxes[j, 2], boxes[j, 0] - boxes[i, 2])
            sep_y = max(boxes[i, 1] - boxes[j, 3], boxes[j, 1] - boxes[i, 3])
            if sep_x <= gap and sep_y <= gap:
                near[i, j] = True
                count += 1
    ii, jj = np.empty(count, dtype=np.intp), np.empty(count, dtype=np.intp)
    k = 0
    for i in range(n):
        for j in range(i + 1, n):
            if near[i, j]:
                ii[k], jj[k] = i, j
                k += 1
    return ii, jj


def candidate_pairs_reference(stack: F64, trip: NDArray[np.intp], gap: float) -> Pairs:
    """:func:`candidate_pairs_compiled` in numpy."""
    boxes = bounding_boxes(stack)
    ok = boxes_within(boxes, boxes, gap) & (trip[:, None] != trip[None, :])
    ii, jj = np.nonzero(np.triu(ok, 1))
    return ii.astype(np.intp), jj.astype(np.intp)


def candidate_pairs(stack: F64, trip: NDArray[np.intp], gap: float) -> Pairs:
    """:func:`candidate_pairs_compiled` of any float stack and integer trips."""
    return candidate_pairs_compiled(np.ascontiguousarray(stack, dtype=np.float64),
                                    np.ascontiguousarray(trip, dtype=np.intp), float(gap))


def stack_boxes(stack: F64) -> F64:
    """``boxes.bounding_boxes`` of ``(E, P, 2)``, ``P >= 1``, any layout, in one compiled pass."""
    return bounding_boxes_compiled(np.ascontiguousarray(stack, dtype=np.float64))


def warm_up() -> None:
    """Compile (or load from the cache) the kernels with the types clustering and the updater pass."""
    candidate_pairs(np.zeros((2, 3, 2)), np.array([0, 1], dtype=np.intp), 1.0)
    stack_boxes(np.zeros((1, 1, 2)))
