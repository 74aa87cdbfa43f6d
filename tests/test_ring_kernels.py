"""The compiled ring-cluster fusion against the per-cluster numpy fusion, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from egcvmap_stream.domain import ElementClass
from egcvmap_stream.fusion.cluster_fusion import fuse_ring, fuse_rings
from egcvmap_stream.fusion.clustering import ClusterConfig, _link_clusters, _observations, _ring_links
from egcvmap_stream.geometry.resampling import resample_batch
from egcvmap_stream.sim import SimConfig, simulate_scene

CONFIG = ClusterConfig()


class _Rings:
    """The fields of clustering's observations that ring fusion reads."""

    def __init__(self, stack: np.ndarray, trip: np.ndarray) -> None:
        self.stack, self.trip = stack, trip


def _assert_same(obs: object, groups: list[list[int]]) -> None:
    batched = fuse_rings(obs, groups, CONFIG)  # type: ignore[arg-type]
    assert len(batched) == len(groups)
    for group, (fused, members) in zip(groups, batched, strict=True):
        ref_fused, ref_members = fuse_ring(obs, group, CONFIG)  # type: ignore[arg-type]
        assert fused.tobytes() == ref_fused.tobytes()
        assert [m.trip_index for m in members] == [m.trip_index for m in ref_members]
        for m, r in zip(members, ref_members, strict=True):
            assert m.points.tobytes() == r.points.tobytes()


@pytest.mark.parametrize("seed", range(6))
def test_noisy_rings_fuse_as_in_numpy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    corners = np.array([[0.0, 0.0], [6.0, 0.0], [6.0, 3.0], [0.0, 3.0]])
    rings, trips, groups = [], [], []
    for c in range(5):
        group = []
        for t in range(int(rng.integers(1, 11))):
            ring = corners + rng.normal(0.0, 0.3, (4, 2)) + 20.0 * c
            if rng.random() < 0.2:
                ring = ring + rng.normal(0.0, 4.0, 2)  # an outlier
            ring = np.roll(ring, int(rng.integers(4)), axis=0)
            rings.append(ring[::-1] if rng.random() < 0.5 else ring)
            trips.append(int(rng.permutation(10)[t]))
            group.append(len(rings) - 1)
        groups.append(group[::-1])
    stack = resample_batch(rings, CONFIG.num_points, True)[0]
    _assert_same(_Rings(stack, np.array(trips)), groups)


def test_simulated_crosswalk_clusters_fuse_as_in_numpy() -> None:
    fused = 0
    for seed in range(900000, 900004):
        obs = _observations(simulate_scene(seed, SimConfig(n_trips=10)).trips, ElementClass.CROSSWALK, CONFIG)
        groups = _link_clusters(obs, _ring_links(obs, CONFIG.crosswalk_link_m))
        _assert_same(obs, groups)
        fused += sum(len(g) > 2 for g in groups)
    assert fused > 0
