"""The compiled ring-cluster fusion against the per-cluster numpy fusion, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from egcvmap_stream.domain import ElementClass
from egcvmap_stream.fusion.cluster_fusion import Groups, fuse_ring, fuse_rings
from egcvmap_stream.fusion.clustering import ClusterConfig, _link_clusters, _observations, _ring_links
from egcvmap_stream.geometry.points import run_starts
from egcvmap_stream.geometry.resampling import resample_batch
from egcvmap_stream.sim import SimConfig, simulate_scene

CONFIG = ClusterConfig()


class _Rings:
    """The fields of clustering's observations that ring fusion reads."""

    def __init__(self, stack: np.ndarray, trip: np.ndarray) -> None:
        self.stack, self.trip = stack, trip


def _assert_same(obs: object, groups: list[list[int]]) -> None:
    trip = obs.trip  # type: ignore[attr-defined]
    ordered = [sorted(g, key=lambda k: int(trip[k])) for g in groups]
    start = run_starts(np.array([len(g) for g in ordered], dtype=np.int64))
    fused, aligned = fuse_rings(obs, Groups(np.array([k for g in ordered for k in g], dtype=np.int64), start),  # type: ignore[arg-type]
                                CONFIG)
    assert len(fused) == len(groups)
    for c, group in enumerate(groups):
        ref_fused, ref_members = fuse_ring(obs, group, CONFIG)  # type: ignore[arg-type]
        assert fused[c].tobytes() == ref_fused.tobytes()
        assert ordered[c] == sorted(group, key=lambda k: int(trip[k]))
        assert [int(trip[k]) for k in ordered[c]] == [m.trip_index for m in ref_members]
        for m, r in zip(aligned[start[c] : start[c + 1]], ref_members, strict=True):
            assert m.tobytes() == r.points.tobytes()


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
        obs = _observations(simulate_scene(seed, SimConfig(n_trips=10)).trips, CONFIG)[ElementClass.CROSSWALK]
        groups = _link_clusters(obs, _ring_links(obs, CONFIG.crosswalk_link_m)).lists()
        _assert_same(obs, groups)
        fused += sum(len(g) > 2 for g in groups)
    assert fused > 0
