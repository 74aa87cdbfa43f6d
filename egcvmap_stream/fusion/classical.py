"""Classical fusion: cluster the trips' elements, fuse each cluster robustly, score by support.

What a map engineer writes without learning, made as strong as we could on validation
scenes: see :mod:`egcvmap_stream.fusion.clustering` for the clustering and the geometry
fusion. This module decides which clusters become map elements and how they are scored.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.domain import ElementClass, FloatArray, LocalTrip, MapElement, TileExtent
from egcvmap_stream.fusion.clustering import ClusterConfig, cluster_elements
from egcvmap_stream.geometry import clip_elements
from egcvmap_stream.geometry.overlap_kernels import lying_along
from egcvmap_stream.geometry.points import gather_runs, run_starts, split_rows


@dataclass(frozen=True, slots=True)
class ClassicalConfig:
    """Which clusters are kept and how they are scored.

    A cluster is kept when ``support >= min(min_support, observed_by)``. Its score is
    ``support / (observed_by + score_prior) * (1 - few_trips_discount ** support)``: the
    share of the trips that observed the area and saw the element, shrunk when few trips
    looked, and discounted when few saw it (an element seen once scores at most half).
    ``min_support = 1`` keeps every cluster, leaving the cut to the score: chosen on
    validation scenes, as were the other defaults (docs/RESULTS.md).
    """

    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    min_support: int = 1
    score_prior: float = 1.0
    few_trips_discount: float = 0.5
    drop_duplicates: bool = True
    duplicate_radius_m: float = 1.0
    duplicate_overlap: float = 0.8


#: Per class, whether its elements are rings, and its place in ``ElementClass`` (looked up
#: per cluster).
_CLOSED = {cls: cls.is_closed for cls in ElementClass}
_KIND = {cls: k for k, cls in enumerate(ElementClass)}


def cluster_scores(support: NDArray[np.int64], observed_by: NDArray[np.int64],
                   config: ClassicalConfig) -> FloatArray:
    """The score of each cluster (:class:`ClassicalConfig`) from its ``support`` and
    ``observed_by``; the discount's powers taken as Python takes them, bit for bit."""
    share = support / (observed_by + config.score_prior)
    discount = np.array([config.few_trips_discount**k for k in range(int(support.max(initial=0)) + 1)])
    return np.minimum(1.0, share * (1.0 - discount[support]))


class ClassicalFuser:
    """Cross-trip clustering and robust geometric fusion (no learning)."""

    def __init__(self, config: ClassicalConfig | None = None) -> None:
        self.config = config or ClassicalConfig()

    @property
    def name(self) -> str:
        return "classical"

    @property
    def model_id(self) -> str:
        params = ",".join(f"{k}={v}" for k, v in _flat(asdict(self.config)).items())
        return f"classical/1({params})"

    def fuse(self, trips: Sequence[LocalTrip], extent: TileExtent) -> list[MapElement]:
        config = self.config
        clusters = cluster_elements(trips, extent, config.cluster)
        if not clusters:
            return []
        n = len(clusters)
        classes = [c.cls for c in clusters]
        support = np.array([c.support for c in clusters], dtype=np.int64)
        observed_by = np.array([c.observed_by for c in clusters], dtype=np.int64)
        points = [c.fused_points for c in clusters]
        sizes = np.fromiter(map(len, points), np.int64, n)
        begin = run_starts(sizes)
        flat = np.concatenate(points)
        closed = np.fromiter(map(_CLOSED.__getitem__, classes), bool, n)
        scores = cluster_scores(support, observed_by, config)
        kept = (support >= np.minimum(config.min_support, observed_by)).nonzero()[0]
        if config.drop_duplicates:
            pts, start = gather_runs(flat, begin[kept], sizes[kept])
            kind = np.fromiter(map(_KIND.__getitem__, classes), np.int64, n)
            kept = kept[lying_on_others(pts, start, closed[kept], kind[kept], scores[kept], config)]
        pts, _ = gather_runs(flat, begin[kept], sizes[kept])
        pieces, piece_sizes, owner = clip_elements(pts, sizes[kept], closed[kept], extent.bounds_m)
        score_of, support_of = scores.tolist(), support.tolist()
        return [MapElement(classes[k], piece, score=score_of[k], support=support_of[k])
                for k, piece in zip(kept[owner].tolist(), split_rows(pieces, piece_sizes), strict=True)]


def lying_on_others(
    points: FloatArray, start: NDArray[np.int64], closed: NDArray[np.bool_], kind: NDArray[np.int64],
    scores: FloatArray, config: ClassicalConfig,
) -> NDArray[np.bool_]:
    """Which clusters to keep: a cluster lying along a better-scored one of its class (at
    least ``duplicate_overlap`` of its points within ``duplicate_radius_m`` of it) is a
    leftover piece of the same element (a fragment the trip-exclusive clustering could not
    place) and is dropped. Cluster ``k``'s fused points are ``points[start[k] : start[k + 1]]``
    (a ring where ``closed``), of class ``kind[k]``."""
    if len(kind) < 2:
        return np.ones(len(kind), dtype=bool)
    # the outlines: rings closed by their first point
    sizes = start[1:] - start[:-1]
    outline_sizes = sizes + closed
    outline_start = run_starts(outline_sizes)
    at = np.arange(outline_start[-1]) + (start[:-1] - outline_start[:-1]).repeat(outline_sizes)
    at[outline_start[1:][closed] - 1] = start[:-1][closed]
    order = np.argsort(-scores, kind="stable").astype(np.int64)
    return lying_along(points[at], outline_start, kind, order, config.duplicate_radius_m,
                       config.duplicate_overlap)


def _flat(d: dict[str, object], prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out
