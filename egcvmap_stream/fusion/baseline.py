"""The simple baseline: greedy Chamfer grouping of the trips' elements, averaged.

A fuser a practitioner writes in an afternoon and every other fuser must beat. Per class,
every trip element is resampled to ``num_points`` by arc length (crosswalks around their
closed ring); two elements are neighbours when their Chamfer distance is within
``radius_m``. An element's support is its number of neighbours (itself included).
Elements are visited by decreasing support; each one not yet used seeds a group of
itself and every unused neighbour. A line group outputs the mean of its members' points,
each member turned to run the seed's way; a crosswalk group outputs the seed ring.
Score: members / trips, at most 1.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.domain import ELEMENT_CLASSES, FloatArray, LocalTrip, MapElement, TileExtent
from egcvmap_stream.geometry import (
    bounding_boxes,
    boxes_within,
    chamfer_pairs,
    clip_element,
    orient_like,
    resample_stack,
)


@dataclass(frozen=True, slots=True)
class BaselineConfig:
    """Points per resampled element and the Chamfer radius of a group, metres."""

    num_points: int = 50
    radius_m: float = 1.0


class BaselineFuser:
    """Greedy grouping by Chamfer distance, one pass, no learning and no tuning."""

    def __init__(self, config: BaselineConfig | None = None) -> None:
        self.config = config or BaselineConfig()

    @property
    def name(self) -> str:
        return "baseline"

    @property
    def model_id(self) -> str:
        return f"baseline/1(num_points={self.config.num_points},radius_m={self.config.radius_m:g})"

    def fuse(self, trips: Sequence[LocalTrip], extent: TileExtent) -> list[MapElement]:
        out: list[MapElement] = []
        if not trips:
            return out
        for cls in ELEMENT_CLASSES:
            elements = [
                (k, e) for k, t in enumerate(trips) for e in t.elements if e.cls is cls and len(e.points)
            ]
            if not elements:
                continue
            stack = resample_stack([e.points for _, e in elements], self.config.num_points, cls.is_closed)
            trip_of = np.array([k for k, _ in elements])
            for seed, members in group_by_chamfer(stack, self.config.radius_m):
                points = elements[seed][1].points if cls.is_closed else mean_aligned(stack, seed, members)
                score = min(1.0, len(members) / len(trips))
                support = len(np.unique(trip_of[members]))
                for piece in clip_element(points, cls.is_closed, extent.bounds_m):
                    out.append(MapElement(cls, piece, score=score, support=support))
        return out


def neighbours_within(stack: FloatArray, radius_m: float) -> NDArray[np.bool_]:
    """``(E, E)`` mask of element pairs whose Chamfer distance is at most ``radius_m``.

    Pairs whose boxes lie further apart than ``2 * radius_m`` cannot be that close and are
    not measured (a Chamfer distance under ``d`` implies boxes within ``2 d``)."""
    n = len(stack)
    near = np.zeros((n, n), dtype=bool)
    boxes = bounding_boxes(stack)
    ii, jj = np.nonzero(np.triu(boxes_within(boxes, boxes, 2.0 * radius_m)))
    close = chamfer_pairs(stack, stack, ii, jj) <= radius_m
    near[ii[close], jj[close]] = True
    near[jj[close], ii[close]] = True
    return near


def group_by_chamfer(stack: FloatArray, radius_m: float) -> list[tuple[int, NDArray[np.intp]]]:
    """Greedy groups ``(seed, members)`` by decreasing support, ties in input order."""
    near = neighbours_within(stack, radius_m)
    support = near.sum(axis=1)
    used = np.zeros(len(stack), dtype=bool)
    groups: list[tuple[int, NDArray[np.intp]]] = []
    for seed in np.argsort(-support, kind="stable"):
        if used[seed]:
            continue
        members = np.nonzero(near[seed] & ~used)[0]
        used[members] = True
        groups.append((int(seed), members))
    return groups


def mean_aligned(stack: FloatArray, seed: int, members: NDArray[np.intp]) -> FloatArray:
    """Mean of the members' resampled points, each turned to run the seed's way: ``(P, 2)``."""
    aligned = [orient_like(stack[m], stack[seed]) for m in members]
    return np.mean(aligned, axis=0)
