"""From model predictions back to scored map elements in tile-local metres."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from egcvmap_stream.domain import ELEMENT_CLASSES, MapElement, TileExtent
from egcvmap_stream.geometry import (
    bounding_boxes,
    boxes_within,
    chamfer_matrix,
    clip_polygons,
    clip_polylines,
    denormalise,
)
from egcvmap_stream.geometry.nearest_kernels import mean_nearest_pairs
from egcvmap_stream.geometry.row_kernels import resample_rows
from egcvmap_stream.model.decoder import Predictions
from egcvmap_stream.model.features import CROSSWALK_INDEX, TileFeatures

#: A trip supports a predicted element if it has an element of that class this close (Chamfer, m).
SUPPORT_RADIUS_M = 1.5
#: A predicted line lying along a better scored one of its class (the mean distance of its
#: points to the other's within this, metres) is a duplicate: anchored queries come from
#: every cluster, and two clusters of one marking can refine onto it alike.
DUPLICATE_RADIUS_M = 1.5
#: A duplicate's score is multiplied by this: it stays, ranked below the elements it copies.
DUPLICATE_FACTOR = 0.3
_DUPLICATE_POINTS = 20


def decode_tile(
    preds: Predictions,
    index: int,
    features: TileFeatures,
    extent: TileExtent,
    score_threshold: float,
    top_k: int | None,
    duplicate_factor: float = DUPLICATE_FACTOR,
) -> list[MapElement]:
    """Elements of sample ``index``: scored, highest first, clipped to ``extent.bounds_m``.

    Crosswalks come out as closed rings: the refined four corners where the model predicts
    corners, else the predicted ring. ``support`` is the cluster's where the model is
    anchored, else the number of trips with a same-class element within
    ``SUPPORT_RADIUS_M`` of the prediction. Duplicate lines are down-scored by
    ``duplicate_factor`` (``suppress_duplicates``; 1 leaves them) before ``score_threshold``
    and ``top_k`` (elements) apply.
    """
    final = preds.final
    with torch.no_grad():
        probs = final.logits[index].sigmoid()
        score_t, cls_t = probs.max(dim=-1)
    mask = preds.query_mask[index].numpy()
    scores = score_t.numpy().astype(np.float64)
    classes = cls_t.numpy()
    points = denormalise(final.points[index].detach().numpy().astype(np.float64), extent.size_m)
    corners = None
    if preds.corners is not None:
        corners = denormalise(preds.corners[index].detach().numpy().astype(np.float64), extent.size_m)
    order = [q for q in np.lexsort((np.arange(len(scores)), -scores)) if mask[q]]
    support = None if preds.support is None else preds.support[index].numpy()
    trip_support = (
        None if support is not None else _trip_support(points[order], classes[order], features, extent)
    )
    element_classes = [ELEMENT_CLASSES[int(classes[q])] for q in order]
    lines = [points[q] for q, cls in zip(order, element_classes, strict=True) if not cls.is_closed]
    rings = [
        corners[q] if corners is not None and classes[q] == CROSSWALK_INDEX else points[q]
        for q, cls in zip(order, element_classes, strict=True)
        if cls.is_closed
    ]
    # the lines in one batch and the rings in another, the same pieces as one by one
    clipped_lines = iter(clip_polylines(lines, extent.bounds_m))
    clipped_rings = iter(clip_polygons(rings, extent.bounds_m))
    out: list[MapElement] = []
    for rank, (q, cls) in enumerate(zip(order, element_classes, strict=True)):
        sup = int(support[q]) if support is not None else int(trip_support[rank])  # type: ignore[index]
        pieces = next(clipped_rings) if cls.is_closed else next(clipped_lines)
        for piece in pieces:
            out.append(MapElement(cls, piece, score=float(scores[q]), support=sup))
    if duplicate_factor != 1.0:
        out = suppress_duplicates(out, factor=duplicate_factor)
    kept = [e for e in out if (e.score or 0.0) >= score_threshold]
    kept.sort(key=lambda e: -(e.score or 0.0))  # stable: equal scores keep the query order
    return kept if top_k is None else kept[:top_k]


def suppress_duplicates(
    elements: Sequence[MapElement], radius_m: float = DUPLICATE_RADIUS_M, factor: float = DUPLICATE_FACTOR
) -> list[MapElement]:
    """``elements`` with each duplicate line's score multiplied by ``factor`` (soft NMS).

    Per open-line class, from the best score down (ties in the given order): a line whose
    points (resampled to 20) lie on average within ``radius_m`` of the points of a kept
    line is a duplicate; the others are kept. A piece lying along a longer line is a
    duplicate of it; the longer line is not one of the piece. Crosswalks are left alone.
    """
    out = list(elements)
    groups: list[list[int]] = []
    for cls in ELEMENT_CLASSES:
        rows = [i for i, e in enumerate(out) if e.cls is cls]
        if not cls.is_closed and len(rows) >= 2:
            rows.sort(key=lambda i: -_score(out[i]))
            groups.append(rows)
    if not groups:
        return out
    # every class's lines resampled in one batch (row by row the same points) and boxed once
    order = [i for rows in groups for i in rows]
    all_pts = resample_rows([out[i].points for i in order], [False] * len(order), _DUPLICATE_POINTS)[0]
    all_boxes = bounding_boxes(all_pts)
    start = 0
    for rows in groups:
        span = slice(start, start + len(rows))
        start += len(rows)
        pts, boxes = all_pts[span], all_boxes[span]
        # A mean distance within the radius needs a point within it: only nearby boxes qualify.
        near = boxes_within(boxes, boxes, radius_m)
        np.fill_diagonal(near, False)
        aa, bb = np.nonzero(near)
        along = mean_nearest_pairs(pts, pts, aa, bb)
        copies_of: dict[int, set[int]] = {}
        close = along <= radius_m
        for a, b in zip(aa[close].tolist(), bb[close].tolist(), strict=True):
            copies_of.setdefault(a, set()).add(b)
        kept: set[int] = set()
        for a, i in enumerate(rows):
            if a in copies_of and not copies_of[a].isdisjoint(kept):
                e = out[i]
                out[i] = MapElement(e.cls, e.points, _score(e) * factor, e.element_id, e.support)
            else:
                kept.add(a)
    return out


def _score(element: MapElement) -> float:
    return 1.0 if element.score is None else element.score


def _trip_support(
    points: np.ndarray, classes: np.ndarray, features: TileFeatures, extent: TileExtent
) -> np.ndarray:
    counts = np.zeros(len(points), dtype=np.int64)
    if len(points) == 0:
        return counts
    for trip_pts, trip_cls in zip(features.trip_points, features.trip_classes, strict=True):
        if len(trip_pts) == 0:
            continue
        metres = denormalise(trip_pts.astype(np.float64), extent.size_m)
        d = chamfer_matrix(points, metres)
        same = classes[:, None] == trip_cls[None, :]
        counts += (np.where(same, d, np.inf).min(axis=1) <= SUPPORT_RADIUS_M).astype(np.int64)
    return counts


def decode_batch(
    preds: Predictions,
    features: Sequence[TileFeatures],
    extent: TileExtent,
    score_threshold: float = 0.0,
    top_k: int | None = None,
    duplicate_factor: float = DUPLICATE_FACTOR,
) -> list[list[MapElement]]:
    return [
        decode_tile(preds, i, f, extent, score_threshold, top_k, duplicate_factor)
        for i, f in enumerate(features)
    ]
