"""Small hand-made scenes for the model tests: a few straight elements, noisy trips."""

from __future__ import annotations

import numpy as np
import torch

from egcvmap_stream.domain import ElementClass, LocalTrip, MapElement, TileExtent
from egcvmap_stream.fusion.clustering import cluster_elements
from egcvmap_stream.model.config import ModelConfig
from egcvmap_stream.model.features import tile_features, tile_targets
from egcvmap_stream.model.training import Sample

# The model tests run on one thread, as inference does in tile workers.
torch.set_num_threads(1)

EXTENT = TileExtent()


def ground_truth(shift: float = 0.0) -> tuple[MapElement, ...]:
    out = [
        MapElement(ElementClass.LANE_DIVIDER, [[-30.0, y + shift], [30.0, y + shift]])
        for y in (-6.0, -2.5, 1.0)
    ]
    out.append(MapElement(ElementClass.STOP_LINE, [[-6.0 + shift, 8.0], [4.0 + shift, 8.0]]))
    out.append(
        MapElement(
            ElementClass.CROSSWALK,
            [[-6.0, 11.0 + shift], [6.0, 11.0 + shift], [6.0, 15.0 + shift], [-6.0, 15.0 + shift]],
        )
    )
    return tuple(out)


def noisy_trips(
    gt: tuple[MapElement, ...], n_trips: int, seed: int, sigma: float = 0.15
) -> tuple[LocalTrip, ...]:
    rng = np.random.default_rng(seed)
    trips = []
    for t in range(n_trips):
        bias = rng.normal(0.0, sigma, 2)
        elements = tuple(
            MapElement(g.cls, g.points + bias + rng.normal(0.0, sigma / 3, g.points.shape)) for g in gt
        )
        trips.append(LocalTrip(f"v{t}", f"t{t}", t, elements))
    return tuple(trips)


def sample(
    config: ModelConfig, seed: int, n_trips: int = 4, shift: float = 0.0, sigma: float = 0.15
) -> Sample:
    gt = ground_truth(shift)
    trips = noisy_trips(gt, n_trips, seed, sigma)
    clusters = cluster_elements(trips, EXTENT)
    features = tile_features(
        trips, clusters, EXTENT, config.n_points, config.max_trips, config.max_elements, config.max_members
    )
    return Sample(features, tile_targets(gt, EXTENT, config.n_points, config.seg_cells, 1.0))


def tiny(config: ModelConfig) -> ModelConfig:
    from dataclasses import replace

    return replace(
        config,
        d_model=32,
        n_heads=2,
        ffn_dim=64,
        encoder_layers=1,
        decoder_layers=min(config.decoder_layers, 2),
        num_instance_queries=8,
        seg_grid=8,
        pe_frequencies=4,
    )
