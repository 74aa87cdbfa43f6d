"""Learned fusion with the Trip-Aware Transformer (the ``learned`` fuser).

Trips in tile-local metres in, scored elements out: features are resampled and normalised
by the tile's extent; an anchored model first clusters the trips classically (every
cluster becomes a query); predictions are denormalised, crosswalks emitted as closed rings,
clipped to the tile. The fuser takes a loaded checkpoint payload: reading the file and
setting torch's process-wide threads are the edge's job (``egcvmap_stream.fusers``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import fields
from typing import Any

import torch

from egcvmap_stream.domain import LocalTrip, MapElement, TileExtent
from egcvmap_stream.fusion.clustering import ClusterConfig, cluster_elements
from egcvmap_stream.model.checkpoint import model_from_payload, weights_hash
from egcvmap_stream.model.features import collate, tile_features
from egcvmap_stream.model.inference import DUPLICATE_FACTOR, DUPLICATE_RADIUS_M, decode_tile

#: Defaults for evaluation: keep every scored element.
EVAL_SCORE_THRESHOLD = 0.0
#: A sensible threshold for publishing maps to planners (confident elements only).
PUBLISH_SCORE_THRESHOLD = 0.3


def cluster_config_from(payload: dict[str, Any]) -> ClusterConfig:
    """The clustering the model was trained with (parameters it does not name: defaults)."""
    known = {f.name for f in fields(ClusterConfig)}
    stored = payload.get("cluster_config", {})
    return ClusterConfig(**{k: v for k, v in stored.items() if k in known})


class LearnedFuser:
    """``fuse(trips, extent)`` with a trained checkpoint's payload (``model.checkpoint``).

    ``score_threshold`` drops elements scored below it; ``top_k`` keeps the best ``k``
    (``None``: all); ``duplicate_factor`` multiplies the score of a duplicate line
    (``model.inference.suppress_duplicates``; 1 leaves duplicates as the network scores them).
    """

    def __init__(
        self,
        payload: dict[str, Any],
        score_threshold: float = EVAL_SCORE_THRESHOLD,
        top_k: int | None = None,
        duplicate_factor: float = DUPLICATE_FACTOR,
    ) -> None:
        self.model = model_from_payload(payload)
        self.config = self.model.config
        self.card: dict[str, Any] = dict(payload.get("card", {}))
        self.cluster_config = cluster_config_from(payload)
        self.score_threshold = float(score_threshold)
        self.top_k = top_k
        if not 0.0 <= duplicate_factor <= 1.0:
            raise ValueError(f"duplicate_factor must be in [0, 1], got {duplicate_factor}")
        self.duplicate_factor = float(duplicate_factor)
        self._variant = str(payload.get("name", self.config.query_mode))
        self._hash = weights_hash(self.model)

    @property
    def name(self) -> str:
        return "learned"

    @property
    def model_id(self) -> str:
        top = "all" if self.top_k is None else str(self.top_k)
        # the decoding's duplicate suppression is part of what the model publishes
        factor = self.duplicate_factor
        dedup = "" if factor == 1.0 else f"+dup{DUPLICATE_RADIUS_M:g}x{factor:g}"
        return f"learned/{self._variant}/{self._hash}{dedup}(score>={self.score_threshold:g},top={top})"

    def fuse(self, trips: Sequence[LocalTrip], extent: TileExtent) -> list[MapElement]:
        return self.fuse_many([trips], extent)[0]

    def fuse_many(self, tiles: Sequence[Sequence[LocalTrip]], extent: TileExtent) -> list[list[MapElement]]:
        """Fuse several tiles in one batched forward pass (same results as one by one)."""
        cfg = self.config
        anchored = cfg.query_mode == "anchored"
        kept = [list(trips)[-cfg.max_trips :] for trips in tiles]
        features = []
        for trips in kept:
            clusters = cluster_elements(trips, extent, self.cluster_config) if anchored and trips else []
            features.append(
                tile_features(
                    trips, clusters, extent, cfg.n_points, cfg.max_trips, cfg.max_elements, cfg.max_members
                )
            )
        out: list[list[MapElement]] = [[] for _ in tiles]
        live = [
            i
            for i, f in enumerate(features)
            if any(len(p) for p in f.trip_points) and (not anchored or len(f.anchor_classes))
        ]
        if not live:
            return out
        with torch.inference_mode():
            preds = self.model(collate([features[i] for i in live], cfg.n_points, anchored))
        for row, i in enumerate(live):
            out[i] = decode_tile(
                preds, row, features[i], extent, self.score_threshold, self.top_k, self.duplicate_factor
            )
        return out
