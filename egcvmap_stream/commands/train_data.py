"""Training and validation samples for ``egcvmap train``, simulated on the fly.

Scene ``n`` of a run with seed ``s`` is fully determined by ``(s, n)``: its simulator seed,
condition, fleet mode, number of trips and whether the map changes during it. A pool of
samples is refreshed with ``fresh_per_step`` new scenes per step; its content at any step
is a function of the step, so a resumed run sees exactly the pool the original would have.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from egcvmap_stream.domain import Condition, MapElement, TileExtent
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.fusion.clustering import ClusterConfig, cluster_elements
from egcvmap_stream.model.config import ModelConfig
from egcvmap_stream.model.features import tile_features, tile_targets
from egcvmap_stream.model.training import Sample
from egcvmap_stream.sim import LAYOUT_FAMILIES, ChangeConfig, Fleet, SimConfig, SimScene, simulate_scene
from egcvmap_stream.sim.noise import HELD_OUT_NOISE, NOISE_CHOICES, STANDARD, with_noise

CONDITIONS = (Condition.NORMAL, Condition.RAIN, Condition.NIGHT)
SEG_RADIUS_M = 1.0


def training_families(held_out: str) -> tuple[str, ...]:
    return tuple(f for f in LAYOUT_FAMILIES if f != held_out)


def training_noise(noise: str) -> str:
    """``noise`` if training may use it: the held-out noise model never enters training."""
    if noise not in NOISE_CHOICES:
        raise ValueError(f"noise: unknown model {noise!r}; choose one of {', '.join(NOISE_CHOICES)}")
    if noise == HELD_OUT_NOISE:
        raise ValueError(f"noise: {HELD_OUT_NOISE} is held out of training and validation")
    return noise


def scene_config(
    rng: np.random.Generator, families: tuple[str, ...], max_trips: int, noise: str = STANDARD
) -> SimConfig:
    """A random setting: condition, fleet, 1..max_trips trips (half the time the most), change;
    perception by noise model ``noise`` (``mixture``: one drawn per scene)."""
    n_trips = max_trips if rng.random() < 0.5 else int(rng.integers(1, max_trips + 1))
    change = ChangeConfig()
    if n_trips >= 3 and rng.random() < 0.15:
        change = ChangeConfig(at_trip=int(rng.integers(1, n_trips)))
    config = SimConfig(
        n_trips=n_trips,
        condition=CONDITIONS[int(rng.integers(3))],
        fleet=Fleet.EGO if rng.random() < 0.35 else Fleet.CROWDSOURCED,
        families=families,
        change=change,
    )
    return with_noise(config, noise)


def make_sample(
    scene: SimScene, model_config: ModelConfig, extent: TileExtent, cluster_config: ClusterConfig
) -> Sample:
    c = model_config
    clusters = cluster_elements(scene.trips, extent, cluster_config) if c.query_mode == "anchored" else []
    features = tile_features(
        scene.trips, clusters, extent, c.n_points, c.max_trips, c.max_elements, c.max_members
    )
    return Sample(features, tile_targets(scene.ground_truth, extent, c.n_points, c.seg_cells, SEG_RADIUS_M))


class SampleSource:
    """The refreshed pool of training samples."""

    def __init__(
        self,
        seed: int,
        model_config: ModelConfig,
        pool_size: int,
        fresh_per_step: int,
        max_trips: int,
        held_out_family: str,
        seed_limit: int,
        batch_size: int = 8,
        cluster_config: ClusterConfig | None = None,
        noise: str = STANDARD,
    ) -> None:
        self.seed = seed
        self.model_config = model_config
        self.pool_size = pool_size
        self.fresh = fresh_per_step
        self.max_trips = max_trips
        self.families = training_families(held_out_family)
        self.seed_limit = seed_limit
        self.batch_size = batch_size
        self.cluster_config = cluster_config or ClusterConfig()
        self.noise = training_noise(noise)
        self.extent = TileExtent()
        self.pool: list[Sample | None] = [None] * pool_size

    def scene(self, n: int) -> SimScene:
        rng = np.random.default_rng([self.seed, n, 7])
        sim_seed = int(rng.integers(self.seed_limit))
        return simulate_scene(sim_seed, scene_config(rng, self.families, self.max_trips, self.noise))

    def _put(self, n: int) -> None:
        self.pool[n % self.pool_size] = make_sample(
            self.scene(n), self.model_config, self.extent, self.cluster_config
        )

    def fill(self, until_step: int) -> None:
        """The pool as it is after ``until_step`` steps."""
        newest = self.pool_size + until_step * self.fresh  # scenes 0..newest-1 exist by then
        for slot in range(self.pool_size):
            last = slot + ((newest - 1 - slot) // self.pool_size) * self.pool_size
            self._put(last)

    def refresh(self, step: int) -> None:
        """Add the fresh scenes of ``step`` (1-based: called after the step's update)."""
        start = self.pool_size + (step - 1) * self.fresh
        for n in range(start, start + self.fresh):
            self._put(n)

    def draw(self, step: int) -> list[Sample]:
        rng = np.random.default_rng([self.seed, step, 1])
        idx = rng.choice(self.pool_size, size=min(self.batch_size, self.pool_size), replace=False)
        return [s for s in (self.pool[int(i)] for i in idx) if s is not None]


@dataclass(frozen=True, slots=True)
class ValidationSet:
    samples: list[Sample]
    ground_truths: list[tuple[MapElement, ...]]
    extent: TileExtent
    classical_map: float


def validation_set(
    first_seed: int,
    n_scenes: int,
    model_config: ModelConfig,
    held_out_family: str,
    cluster_config: ClusterConfig | None = None,
    noise: str = STANDARD,
) -> ValidationSet:
    """Ten-trip scenes of the training families, conditions and fleets in turn, perceived
    by noise model ``noise``."""
    from egcvmap_stream.evaluation import evaluate

    extent = TileExtent()
    families = training_families(held_out_family)
    noise = training_noise(noise)
    scenes = [
        simulate_scene(
            first_seed + i,
            with_noise(
                SimConfig(
                    condition=CONDITIONS[i % 3],
                    fleet=Fleet.EGO if (i // 3) % 3 == 2 else Fleet.CROWDSOURCED,
                    families=families,
                ),
                noise,
            ),
        )
        for i in range(n_scenes)
    ]
    cc = cluster_config or ClusterConfig()
    samples = [make_sample(s, model_config, extent, cc) for s in scenes]
    gts = [s.ground_truth for s in scenes]
    classical = ClassicalFuser()
    classical_map = float(evaluate(gts, [classical.fuse(s.trips, extent) for s in scenes]).mean_ap)
    return ValidationSet(samples, gts, extent, classical_map)
