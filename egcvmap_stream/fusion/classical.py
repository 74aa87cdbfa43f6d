"""Classical fusion: cluster the trips' elements, fuse each cluster robustly, score by support.

What a map engineer writes without learning, made as strong as we could on validation
scenes: see :mod:`egcvmap_stream.fusion.clustering` for the clustering and the geometry
fusion. This module decides which clusters become map elements and how they are scored.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

from egcvmap_stream.domain import LocalTrip, MapElement, TileExtent
from egcvmap_stream.fusion.clustering import Cluster, ClusterConfig, cluster_elements
from egcvmap_stream.geometry import clip_element


@dataclass(frozen=True, slots=True)
class ClassicalConfig:
    """Which clusters are kept and how they are scored.

    A cluster is kept when ``support >= min(min_support, observed_by)``: an element seen by
    every trip that passed there is kept even if only one did. Its score is
    ``support / (observed_by + score_prior)``: the share of the trips that observed the area
    and saw the element, shrunk towards 0 when few trips did.
    """

    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    min_support: int = 2
    score_prior: float = 1.0


def cluster_score(cluster: Cluster, config: ClassicalConfig) -> float:
    return min(1.0, cluster.support / (cluster.observed_by + config.score_prior))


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
        out: list[MapElement] = []
        for cluster in cluster_elements(trips, extent, self.config.cluster):
            if cluster.support < min(self.config.min_support, cluster.observed_by):
                continue
            score = cluster_score(cluster, self.config)
            for piece in clip_element(cluster.fused_points, cluster.cls.is_closed, extent.bounds_m):
                out.append(MapElement(cluster.cls, piece, score=score, support=cluster.support))
        return out


def _flat(d: dict[str, object], prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out
