"""Classical fusion: cluster the trips' elements, fuse each cluster robustly, score by support.

What a map engineer writes without learning, made as strong as we could on validation
scenes: see :mod:`egcvmap_stream.fusion.clustering` for the clustering and the geometry
fusion. This module decides which clusters become map elements and how they are scored.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from egcvmap_stream.domain import ElementClass, LocalTrip, MapElement, TileExtent
from egcvmap_stream.fusion.clustering import Cluster, ClusterConfig, cluster_elements
from egcvmap_stream.geometry import clip_elements
from egcvmap_stream.geometry.overlap_kernels import lying_along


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


def cluster_score(cluster: Cluster, config: ClassicalConfig) -> float:
    share = cluster.support / (cluster.observed_by + config.score_prior)
    return min(1.0, share * (1.0 - config.few_trips_discount**cluster.support))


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
        clusters = [
            c
            for c in cluster_elements(trips, extent, self.config.cluster)
            if c.support >= min(self.config.min_support, c.observed_by)
        ]
        scores = [cluster_score(c, self.config) for c in clusters]
        keep = lying_on_others(clusters, scores, self.config) if self.config.drop_duplicates else None
        kept = [(c, s) for k, (c, s) in enumerate(zip(clusters, scores, strict=True))
                if keep is None or keep[k]]
        pieces = clip_elements([c.fused_points for c, _ in kept], [_CLOSED[c.cls] for c, _ in kept],
                               extent.bounds_m)
        return [MapElement(cluster.cls, piece, score=score, support=cluster.support)
                for (cluster, score), parts in zip(kept, pieces, strict=True) for piece in parts]


def lying_on_others(
    clusters: Sequence[Cluster], scores: Sequence[float], config: ClassicalConfig
) -> list[bool]:
    """Which clusters to keep: a cluster lying along a better-scored one of its class (at
    least ``duplicate_overlap`` of its points within ``duplicate_radius_m`` of it) is a
    leftover piece of the same element (a fragment the trip-exclusive clustering could not
    place) and is dropped."""
    if len(clusters) < 2:
        return [True] * len(clusters)
    outlines = [
        np.vstack([c.fused_points, c.fused_points[:1]]) if _CLOSED[c.cls] else c.fused_points
        for c in clusters
    ]
    kind = np.array([_KIND[c.cls] for c in clusters], dtype=np.int64)
    order = np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable").astype(np.int64)
    keep = lying_along(outlines, kind, order, config.duplicate_radius_m, config.duplicate_overlap)
    return keep.tolist()


def _flat(d: dict[str, object], prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out
