"""What reconciliation reads, made ready: a trip's pieces in the tile, the fused result quantised.

``trip_observations`` clips a window trip's elements to the tile and resamples them by class
(the evidence and the standard errors read them); ``quantise_fused`` is step 1 of
``hysteresis``: the fuser's output in whole millimetres and 1e-4 scores, refused with
``InvalidMessage`` when it is not valid fuser output.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial

import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.domain import ElementClass, LocalTrip, MapElement, TileExtent
from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.geometry import clip_polygon, clip_polylines
from egcvmap_stream.geometry.points import dedupe_consecutive_mixed_flat, split_rows
from egcvmap_stream.geometry.row_kernels import resample_rows
from egcvmap_stream.limits import new_elements
from egcvmap_stream.updater.evidence import Observations
from egcvmap_stream.updater.hashing import SCORE_SCALE, quantise_points_m, quantise_score
from egcvmap_stream.updater.identity import RINGS


def trip_observations(trip: LocalTrip, extent: TileExtent, n: int) -> Observations:
    """A trip's elements clipped to the tile and resampled, by class."""
    sized = [e for e in trip.elements
             if e.points.shape[0] >= _MOST_MIN_POINTS or e.points.shape[0] >= e.cls.min_points]
    # which of them have finite points only, all checked at once
    sizes = np.array([e.points.shape[0] for e in sized], dtype=np.int64)
    flat = np.concatenate([e.points for e in sized]) if sized else np.zeros((0, 2))
    bad = np.bincount(np.arange(len(sized)).repeat(sizes), ~np.logical_and.reduce(np.isfinite(flat), axis=1),
                      minlength=len(sized))
    usable = [e for e, b in zip(sized, bad.tolist(), strict=True) if not b]
    lines = [e for e in usable if e.cls not in RINGS]
    # all of the trip's lines clipped in one pass (each as clip_polyline clips it alone)
    clips = clip_polylines([e.points for e in lines], extent.bounds_m)
    clipped = dict(zip(map(id, lines), clips, strict=True))
    # A class enters when first seen in the tile: the order evidence reads them in. Classes
    # told apart by identity (an enum's hash is a Python function).
    order: list[ElementClass] = []
    groups: list[list[NDArray[np.float64]]] = []
    for e, key in zip(usable, map(id, usable), strict=True):
        parts = clip_polygon(e.points, extent.bounds_m) if e.cls in RINGS else clipped[key]
        if not parts:
            continue
        for k, cls in enumerate(order):
            if cls is e.cls:
                groups[k] += parts
                break
        else:
            order.append(e.cls)
            groups.append(list(parts))
    pieces = dict(zip(order, groups, strict=True))
    # every piece resampled in one pass, bit for bit as resample_stack per class
    every = [p for parts in pieces.values() for p in parts]
    closed = [cls in RINGS for cls, parts in pieces.items() for _ in parts]
    stack = resample_rows(every, closed, n)[0]
    bounds = np.cumsum([0, *(len(parts) for parts in pieces.values())]).tolist()
    return {cls: stack[a:b] for cls, a, b in zip(pieces, bounds[:-1], bounds[1:], strict=True)}


def quantise_fused(elements: Sequence[MapElement]) -> list[MapElement]:
    """Step 1: millimetre points, 1e-4 scores; degenerate elements dropped. Ids cleared.

    Raises ``InvalidMessage`` (reason ``invalid_fusion``) for anything but finite ``(N, 2)``
    points of a known class with a score in [0, 1] or None.
    """
    arrays = list(map(_AS_FLOAT64, [e.points for e in elements]))
    shaped = [pts.ndim == 2 and pts.shape[1] == 2 for pts in arrays]
    flat = np.concatenate([pts for pts, ok in zip(arrays, shaped, strict=True) if ok] or [np.zeros((0, 2))])
    sizes = np.array([pts.shape[0] for pts, ok in zip(arrays, shaped, strict=True) if ok], dtype=np.int64)
    finite = (np.bincount(np.repeat(np.arange(len(sizes)), sizes), ~np.isfinite(flat).all(axis=1),
                          minlength=len(sizes)) == 0).tolist()  # of the well-shaped, in order
    scores = _quantised_scores([e.score for e in elements])
    if scores is None or not (all(shaped) and all(finite)
                              and set(map(type, [e.cls for e in elements])) <= {ElementClass}):
        _refuse_invalid(elements, arrays, shaped, finite)
        scores = list(map(quantise_score, [e.score for e in elements]))
    # every element's millimetres and consecutive duplicates in one pass (both point by point)
    closed = np.array([e.cls in RINGS for e in elements], dtype=bool)
    lines = split_rows(*dedupe_consecutive_mixed_flat(quantise_points_m(flat), sizes, closed))
    # (min_points is a property: read only where the fewest points every class takes are not there)
    chosen = [k for k, (e, q) in enumerate(zip(elements, lines, strict=True))
              if q.shape[0] >= _MOST_MIN_POINTS or q.shape[0] >= e.cls.min_points]
    # each element's own read-only copy of its points, as MapElement makes it, without a call each
    points = list(map(np.array, [lines[k] for k in chosen]))
    for pts in points:
        pts.flags.writeable = False
    picked = [elements[k] for k in chosen]
    return new_elements([e.cls for e in picked], points, [scores[k] for k in chosen], [None] * len(chosen),
                        [e.support for e in picked])


_PLAIN_SCORES = {float, np.float64, type(None)}
_AS_FLOAT64 = partial(np.asarray, dtype=np.float64)  # mapped in C: no Python-level call per element
_MOST_MIN_POINTS = max(cls.min_points for cls in ElementClass)  # as many points satisfy every class


def _quantised_scores(scores: list[float | None]) -> list[float | None] | None:
    """``quantise_score`` of each, all at once (``rint`` is ``round``: ties to even), when every
    score is a float or None in [0, 1]; None otherwise."""
    if not set(map(type, scores)) <= _PLAIN_SCORES:
        return None
    given = np.array([0.0 if s is None else s for s in scores], dtype=np.float64)
    if not ((given >= 0.0) & (given <= 1.0)).all():
        return None
    quantised = (np.rint(given * SCORE_SCALE) / SCORE_SCALE).tolist()
    return [None if s is None else q for s, q in zip(scores, quantised, strict=True)]


def _refuse_invalid(elements: Sequence[MapElement], arrays: list[NDArray[np.float64]], shaped: list[bool],
                    finite: list[bool]) -> None:
    """Raise ``InvalidMessage`` for the first element that is not valid fuser output."""
    well_shaped = iter(finite)
    for k, (e, pts, ok) in enumerate(zip(elements, arrays, shaped, strict=True)):
        if not isinstance(e.cls, ElementClass):
            raise InvalidMessage(f"elements_m[{k}].cls", "not an element class", reason="invalid_fusion")
        if not ok or not next(well_shaped):
            raise InvalidMessage(f"elements_m[{k}].points", f"not finite (N, 2) points: {pts.shape}",
                                 reason="invalid_fusion")
        if e.score is not None and not 0.0 <= e.score <= 1.0:
            raise InvalidMessage(f"elements_m[{k}].score", f"{e.score!r} not in [0, 1]",
                                 reason="invalid_fusion")
