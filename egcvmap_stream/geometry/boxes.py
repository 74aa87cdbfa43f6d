"""Axis-aligned boxes and the box pre-filters that prune pairs before exact distances."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.geometry.row_kernels import box_pairs_compiled

Box = tuple[float, float, float, float]  # (xmin, ymin, xmax, ymax)


def bounding_boxes(stack: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(E, P, 2)`` -> ``(E, 4)`` boxes ``[xmin, ymin, xmax, ymax]``."""
    return np.concatenate([stack.min(axis=1), stack.max(axis=1)], axis=1)


def boxes_within(boxes_a: NDArray[np.float64], boxes_b: NDArray[np.float64], gap: float) -> NDArray[np.bool_]:
    """``(A, B)`` mask of box pairs whose separation is at most ``gap`` on both axes.

    A Chamfer distance under ``d`` implies boxes within ``2 d`` of each other, so this
    prefilters candidate pairs before the exact computation.
    """
    sep_x = np.maximum(boxes_a[:, None, 0] - boxes_b[None, :, 2], boxes_b[None, :, 0] - boxes_a[:, None, 2])
    sep_y = np.maximum(boxes_a[:, None, 1] - boxes_b[None, :, 3], boxes_b[None, :, 1] - boxes_a[:, None, 3])
    return (sep_x <= gap) & (sep_y <= gap)


def radius_gap(radius: float) -> float:
    """A box separation no point closer than ``radius`` exceeds, with slack for rounding."""
    return radius * (1.0 + 1e-9) + 1e-9


def boxes_near(
    boxes_a: NDArray[np.float64], boxes_b: NDArray[np.float64], radius: float
) -> NDArray[np.bool_]:
    """``(A, B)``: box pairs that may hold points closer than ``radius`` (a superset)."""
    return boxes_within(boxes_a, boxes_b, radius_gap(radius))


def points_near_boxes(
    x: NDArray[np.float64], y: NDArray[np.float64], boxes: NDArray[np.float64], radius: float
) -> NDArray[np.bool_]:
    """Whether each point ``(x, y)`` lies within ``radius`` of its box (a superset, as ``boxes_near``)."""
    gap = radius_gap(radius)
    return ((x >= boxes[..., 0] - gap) & (x <= boxes[..., 2] + gap)
            & (y >= boxes[..., 1] - gap) & (y <= boxes[..., 3] + gap))


def box_pairs(
    boxes: NDArray[np.float64], others: NDArray[np.float64], gap: float,
    first: NDArray[np.intp] | None = None, last: NDArray[np.intp] | None = None,
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """``np.nonzero(boxes_within(boxes, others, gap))``, of box ``a`` only the ``others`` from
    ``first[a]`` to ``last[a] - 1`` (all of them when not given): compiled, without the ``(A, B)``
    temporaries (``row_kernels.box_pairs_compiled``, beside its numpy reference)."""
    if first is None or last is None:
        first = np.zeros(len(boxes), dtype=np.intp)
        last = np.full(len(boxes), len(others), dtype=np.intp)
    c = np.ascontiguousarray
    return box_pairs_compiled(c(boxes), c(first, dtype=np.intp), c(last, dtype=np.intp), c(others), gap)
