"""Bounding boxes of a stack of polylines in one compiled pass (numba).

``boxes.bounding_boxes`` takes a minimum and a maximum over each stack's middle axis and joins
them: three numpy calls (and their Python wrappers) per stack, and a strided reduction. The
updater boxes a few stacks per class per fusion; :func:`stack_boxes_compiled` gives the same
boxes in one call (a minimum and a maximum are exact, so the values are equal; of a -0.0 and a
0.0 either may be kept, as in numpy, and boxes are only compared). Warmed by :func:`warm_up`.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


@numba.njit(cache=True, nogil=True)
def stack_boxes_compiled(stack: F64) -> F64:
    """``(E, P, 2)`` (``P >= 1``, C-contiguous) -> ``(E, 4)`` boxes ``[xmin, ymin, xmax, ymax]``."""
    out = np.empty((stack.shape[0], 4))
    for e in range(stack.shape[0]):
        x0, y0 = stack[e, 0, 0], stack[e, 0, 1]
        x1, y1 = x0, y0
        for p in range(1, stack.shape[1]):
            x, y = stack[e, p, 0], stack[e, p, 1]
            x0, x1 = min(x0, x), max(x1, x)
            y0, y1 = min(y0, y), max(y1, y)
        out[e, 0], out[e, 1], out[e, 2], out[e, 3] = x0, y0, x1, y1
    return out


def stack_boxes(stack: F64) -> F64:
    """``boxes.bounding_boxes`` of ``(E, P, 2)``, ``P >= 1``, in one compiled pass."""
    return stack_boxes_compiled(np.ascontiguousarray(stack, dtype=np.float64))


def warm_up() -> None:
    """Compile (or load from the cache) this module's kernel."""
    stack_boxes_compiled(np.zeros((1, 1, 2)))
