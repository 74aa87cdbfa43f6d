"""From model predictions back to scored map elements in tile-local metres."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from egcvmap_stream.domain import ELEMENT_CLASSES, MapElement, TileExtent
from egcvmap_stream.geometry import chamfer_matrix, clip_polygon, clip_polylines, denormalise
from egcvmap_stream.model.decoder import Predictions
from egcvmap_stream.model.features import CROSSWALK_INDEX, TileFeatures

#: A trip supports a predicted element if it has an element of that class this close (Chamfer, m).
SUPPORT_RADIUS_M = 1.5


def decode_tile(
    preds: Predictions,
    index: int,
    features: TileFeatures,
    extent: TileExtent,
    score_threshold: float,
    top_k: int | None,
) -> list[MapElement]:
    """Elements of sample ``index``: scored, highest first, clipped to ``extent.bounds_m``.

    Crosswalks come out as closed rings: the refined four corners where the model predicts
    corners, else the predicted ring. ``support`` is the cluster's where the model is
    anchored, else the number of trips with a same-class element within
    ``SUPPORT_RADIUS_M`` of the prediction.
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
    order = [
        q for q in np.lexsort((np.arange(len(scores)), -scores)) if mask[q] and scores[q] >= score_threshold
    ]
    if top_k is not None:
        order = order[:top_k]
    support = None if preds.support is None else preds.support[index].numpy()
    trip_support = (
        None if support is not None else _trip_support(points[order], classes[order], features, extent)
    )
    element_classes = [ELEMENT_CLASSES[int(classes[q])] for q in order]
    lines = [points[q] for q, cls in zip(order, element_classes, strict=True) if not cls.is_closed]
    clipped_lines = iter(clip_polylines(lines, extent.bounds_m))  # one batch, same pieces
    out: list[MapElement] = []
    for rank, (q, cls) in enumerate(zip(order, element_classes, strict=True)):
        sup = int(support[q]) if support is not None else int(trip_support[rank])  # type: ignore[index]
        if cls.is_closed:
            ring = corners[q] if corners is not None and classes[q] == CROSSWALK_INDEX else points[q]
            pieces = clip_polygon(ring, extent.bounds_m)
        else:
            pieces = next(clipped_lines)
        for piece in pieces:
            out.append(MapElement(cls, piece, score=float(scores[q]), support=sup))
    return out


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
) -> list[list[MapElement]]:
    return [decode_tile(preds, i, f, extent, score_threshold, top_k) for i, f in enumerate(features)]
