"""The compiled line overlaps against their numpy reference, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from egcvmap_stream.domain import ElementClass
from egcvmap_stream.fusion.clustering import ClusterConfig, _line_links, _near_pairs, _observations
from egcvmap_stream.geometry.overlap_kernels import (
    line_overlaps,
    line_overlaps_reference,
    lying_along,
    lying_along_reference,
)
from egcvmap_stream.sim import SimConfig, simulate_scene


def _same(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> None:
    assert a[0].tobytes() == b[0].tobytes()
    assert np.array_equal(a[1], b[1])


@pytest.mark.parametrize("seed", range(6))
def test_random_lines_overlap_as_the_reference_measures(seed: int) -> None:
    rng = np.random.default_rng(seed)
    e, n = 40, int(rng.integers(2, 20))
    start = rng.uniform(-20.0, 20.0, (e, 1, 2))
    stack = start + np.cumsum(rng.normal(0.0, 1.0, (e, n, 2)), axis=1)
    stack[3, 1] = stack[3, 0]  # a zero-length segment
    length = np.sqrt((np.diff(stack, axis=1) ** 2).sum(axis=2)).sum(axis=1)
    ii, jj = np.triu_indices(e, 1)
    for radius in (0.5, 1.0, 3.0):
        _same(line_overlaps(stack, length, ii, jj, radius, 3.0, 0.6),
              line_overlaps_reference(stack, length, ii, jj, radius, 3.0, 0.6))


def test_no_pairs_measure_nothing() -> None:
    none = np.zeros(0, dtype=np.int64)
    dist, ok = line_overlaps(np.zeros((2, 4, 2)), np.ones(2), none, none, 1.0, 3.0, 0.6)
    assert dist.shape == ok.shape == (0,)


@pytest.mark.parametrize("cls", [ElementClass.LANE_DIVIDER, ElementClass.STOP_LINE])
def test_simulated_candidate_pairs_overlap_as_the_reference_measures(cls: ElementClass) -> None:
    config = ClusterConfig()
    for seed in (900000, 900001):
        obs = _observations(simulate_scene(seed, SimConfig(n_trips=10)).trips, config)[cls]
        ii, jj = _near_pairs(obs, 1.5)
        assert len(ii) > 0
        _same(line_overlaps(obs.stack, obs.length, ii, jj, 1.5, 3.0, 0.6),
              line_overlaps_reference(obs.stack, obs.length, ii, jj, 1.5, 3.0, 0.6))


@pytest.mark.parametrize("seed", range(6))
def test_duplicates_lying_along_others_are_dropped_as_the_reference_drops_them(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    outlines: list[np.ndarray] = []
    for _ in range(30):
        if rng.random() < 0.5 and outlines:  # a copy of an earlier outline, shifted and cut
            source = outlines[int(rng.integers(len(outlines)))]
            cut = int(rng.integers(0, len(source) // 2))
            outlines.append(source[cut:] + rng.normal(0.0, rng.choice([0.1, 0.6, 1.5]), 2))
        else:
            start = rng.uniform(-30.0, 30.0, 2)
            outlines.append(start + np.cumsum(rng.normal(0.0, 1.0, (int(rng.integers(2, 31)), 2)), axis=0))
    outlines[5] = np.vstack([outlines[5], outlines[5][:1]])  # a ring, closed
    kind = rng.integers(0, 2, len(outlines)).astype(np.int64)
    order = rng.permutation(len(outlines)).astype(np.int64)
    for radius, share in ((1.0, 0.8), (0.5, 0.3), (2.0, 1.0)):
        start = np.cumsum([0] + [len(o) for o in outlines], dtype=np.int64)
        kept = lying_along(np.concatenate(outlines), start, kind, order, radius, share)
        assert np.array_equal(kept, lying_along_reference(outlines, kind, order, radius, share))
        assert not kept.all()


@pytest.mark.parametrize("cls", [ElementClass.LANE_DIVIDER, ElementClass.STOP_LINE])
def test_the_box_candidates_link_what_every_pair_of_other_trips_links(cls: ElementClass) -> None:
    # an independent oracle of the prefilter: no pair it leaves out would have linked
    config = ClusterConfig()
    radius = config.lane_link_radius_m if cls is ElementClass.LANE_DIVIDER else config.stop_link_radius_m
    linked = 0
    for seed in (900002, 900003, 900004, 900005):
        obs = _observations(simulate_scene(seed, SimConfig(n_trips=10)).trips, config)[cls]
        dist, ii, jj = _line_links(obs, radius, config)
        linked += len(ii)
        every_i, every_j = np.triu_indices(len(obs.polylines), 1)
        other = obs.trip[every_i] != obs.trip[every_j]
        every_i, every_j = every_i[other], every_j[other]
        all_dist, ok = line_overlaps(obs.stack, obs.length, every_i, every_j, radius, config.min_overlap_m,
                                     config.min_overlap_fraction)
        assert np.array_equal(ii, every_i[ok]) and np.array_equal(jj, every_j[ok])
        assert dist.tobytes() == all_dist[ok].tobytes()
    assert linked > 0
