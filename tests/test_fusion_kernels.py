"""The compiled line-cluster fusion against the per-cluster numpy fusion (bit for bit), and its
pieces against numpy."""

from __future__ import annotations

import numpy as np
import pytest

from egcvmap_stream.coverage import Coverage
from egcvmap_stream.domain import ElementClass, LocalTrip, MapElement, TileExtent
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.fusion.cluster_fusion import Groups, fuse_line, fuse_lines
from egcvmap_stream.fusion.clustering import ClusterConfig, _line_links, _link_clusters, _observations
from egcvmap_stream.geometry import path_length
from egcvmap_stream.geometry.clip_kernels import clip_lines_compiled
from egcvmap_stream.geometry.fragment_kernels import chain_pieces_compiled, fragment_joins_compiled
from egcvmap_stream.geometry.fusion_kernels import (
    end_tangents_compiled,
    fuse_lines_compiled,
    interp_compiled,
    line_lengths_compiled,
    pairwise_sum,
    path_length_compiled,
    resample_lines_compiled,
)
from egcvmap_stream.geometry.kernels import warm_up
from egcvmap_stream.geometry.link_kernels import link_roots_compiled
from egcvmap_stream.geometry.overlap_kernels import line_overlaps_compiled, lying_along_compiled
from egcvmap_stream.geometry.resampling import resample_batch
from egcvmap_stream.geometry.ring_kernels import fuse_rings_compiled
from egcvmap_stream.sim import SimConfig, simulate_scene

LANE = ElementClass.LANE_DIVIDER
STOP = ElementClass.STOP_LINE


@pytest.mark.parametrize("n", [0, 1, 2, 7, 8, 9, 15, 16, 17, 127, 128, 129, 135, 255, 256, 257, 1000, 4099])
def test_pairwise_sum_adds_as_numpy_does(n: int) -> None:
    rng = np.random.default_rng(n)
    a = rng.standard_normal(n) * 10.0 ** rng.uniform(-4, 4, n)
    assert pairwise_sum(a) == float(a.sum())


def test_path_length_equals_the_numpy_one() -> None:
    rng = np.random.default_rng(1)
    for n in (1, 2, 3, 9, 130, 300, 700):
        line = np.cumsum(rng.standard_normal((n, 2)), axis=0)
        assert path_length_compiled(line[:, 0].copy(), line[:, 1].copy()) == path_length(line)


def test_interp_equals_numpy_at_knots_between_and_beyond_them() -> None:
    rng = np.random.default_rng(2)
    xp = np.cumsum(rng.uniform(0.0, 2.0, 40))
    xp[10] = xp[9]  # a repeated knot (a zero-length step)
    fp = rng.standard_normal(40)
    at = np.concatenate([xp, rng.uniform(xp[0] - 3.0, xp[-1] + 3.0, 500)])
    expected = np.interp(at, xp, fp)
    assert all(interp_compiled(float(x), xp, fp) == e for x, e in zip(at, expected, strict=True))


def _trip(k: int, lines: list[np.ndarray]) -> LocalTrip:
    return LocalTrip(f"v{k}", f"t{k}", k, tuple(MapElement(LANE, ln) for ln in lines))


def _classes(trips: list[LocalTrip], config: ClusterConfig) -> list[tuple[object, Groups, float]]:
    """Per line class with observations: the observations, the multi-member clusters, the bin."""
    out = []
    observations = _observations(trips, config)
    for cls, radius, bin_m in ((LANE, config.lane_link_radius_m, config.lane_bin_m),
                               (STOP, config.stop_link_radius_m, config.stop_bin_m)):
        obs = observations[cls]
        if obs.polylines:
            groups = [g for g in _link_clusters(obs, _line_links(obs, radius, config)).lists() if len(g) > 1]
            start = np.cumsum([0] + [len(g) for g in groups], dtype=np.int64)
            out.append((obs, Groups(np.array([k for g in groups for k in g], dtype=np.int64), start), bin_m))
    return out


def _assert_fusions_equal(trips: list[LocalTrip]) -> int:
    config = ClusterConfig()
    coverage = Coverage.build(trips, [], TileExtent(), config.coverage_cell_m, config.coverage_dilate_m)
    fused = 0
    for obs, groups, bin_m in _classes(trips, config):
        batched = fuse_lines(obs, groups, coverage, bin_m, 1, config)  # type: ignore[arg-type]
        for c, g in enumerate(groups.lists()):
            expected = fuse_line(obs, g, coverage, bin_m, 1, config)  # type: ignore[arg-type]
            assert batched.ok[c] == (expected is not None)
            if expected is None:
                continue
            fused += 1
            assert np.array_equal(batched.points[batched.start[c] : batched.start[c + 1]], expected[0])
            assert [int(obs.trip[k]) for k in g] == [m.trip_index for m in expected[1]]  # type: ignore[attr-defined]
            members = batched.member_points[groups.start[c] : groups.start[c + 1]]
            assert all(np.array_equal(a, b.points) for a, b in zip(members, expected[1], strict=True))
    return fused


def test_compiled_fusion_equals_the_numpy_fusion_on_simulated_tiles() -> None:
    fused = sum(_assert_fusions_equal(list(simulate_scene(seed, SimConfig(n_trips=8)).trips))
                for seed in range(910_000, 910_004))
    assert fused > 40  # the scenes do hold many multi-member line clusters


def test_compiled_fusion_equals_the_numpy_fusion_on_awkward_clusters() -> None:
    """Members reversed, of very different extents, with gaps only some trips saw across,
    an outlier beyond the trim and one member running past the reference's end."""
    rng = np.random.default_rng(3)
    fused = 0
    for _ in range(12):
        trips = []
        for k in range(int(rng.integers(2, 10))):
            x0, x1 = sorted(rng.uniform(-40.0, 40.0, 2))
            if x1 - x0 < 6.0:
                x1 = x0 + 6.0
            xs = np.linspace(x0, x1, int(rng.integers(2, 30)))
            ys = 0.02 * xs**2 / 40.0 + rng.normal(0.0, 0.15, len(xs)) + (1.2 if k == 3 else 0.0)
            line = np.stack([xs, ys], axis=1)
            pieces = [line[::-1] if rng.random() < 0.5 else line]
            if len(line) > 8 and rng.random() < 0.4:  # a gap: two fragments
                pieces = [line[:4], line[6:]]
            trips.append(_trip(k, pieces))
        fused += _assert_fusions_equal(trips)
    assert fused >= 12


def test_two_parallel_observations_fuse_halfway_between() -> None:
    # Two trips saw the same straight line, 0.4 m apart, over x in [-20, 20]: the fusion is
    # the line between them, ends where they end.
    xs = np.linspace(-20.0, 20.0, 9)
    trips = [_trip(0, [np.stack([xs, np.full(9, 0.2)], axis=1)]),
             _trip(1, [np.stack([xs[::-1], np.full(9, -0.2)], axis=1)])]
    config = ClusterConfig()
    ((obs, groups, bin_m),) = _classes(trips, config)
    coverage = Coverage.build(trips, [], TileExtent(), config.coverage_cell_m, config.coverage_dilate_m)
    line, start, ok, members = fuse_lines(obs, groups, coverage, bin_m, 1, config)  # type: ignore[arg-type]
    assert ok.tolist() == [True] and start.tolist() == [0, len(line)]
    assert np.abs(line[:, 1]).max() < 1e-9
    assert line[0, 0] == pytest.approx(-20.0, abs=1e-9) and line[-1, 0] == pytest.approx(20.0, abs=1e-9)
    # both members oriented the same way, 30 points each
    assert members.shape == (2, 30, 2) and all(m[0, 0] < m[-1, 0] for m in members)


def test_the_service_warm_up_compiles_every_signature_fusion_uses() -> None:
    kernels = (fuse_lines_compiled, link_roots_compiled, line_lengths_compiled, end_tangents_compiled,
               line_overlaps_compiled, lying_along_compiled, fragment_joins_compiled, chain_pieces_compiled,
               fuse_rings_compiled, resample_lines_compiled, clip_lines_compiled)
    warm_up()
    before = [len(k.signatures) for k in kernels]
    assert all(before)
    ClassicalFuser().fuse(simulate_scene(910_010, SimConfig(n_trips=6)).trips, TileExtent())
    assert [len(k.signatures) for k in kernels] == before


def _link_roots_reference(order: np.ndarray, ii: np.ndarray, jj: np.ndarray, group: np.ndarray) -> list[int]:
    """Union-find in plain Python, each cluster's groups a bit set."""
    parent = list(range(len(group)))
    held = [1 << int(g) for g in group]

    def root(x: int) -> int:
        while parent[x] != x:
            x = parent[x]
        return x

    for k in order:
        a, b = root(int(ii[k])), root(int(jj[k]))
        if a == b or held[a] & held[b]:
            continue
        a, b = min(a, b), max(a, b)
        parent[b] = a
        held[a] |= held[b]
    return [root(x) for x in range(len(group))]


@pytest.mark.parametrize("seed", range(8))
def test_link_roots_equal_plain_union_find(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n, n_groups = int(rng.integers(1, 80)), int(rng.integers(1, 12))
    group = rng.integers(0, n_groups, n)
    k = int(rng.integers(0, 4 * n))
    ii, jj = rng.integers(0, n, k), rng.integers(0, n, k)
    order = rng.permutation(k)
    got = link_roots_compiled(order, ii, jj, group, n_groups)
    assert got.tolist() == _link_roots_reference(order, ii, jj, group)
    for r in set(got.tolist()):  # no cluster holds two items of a group
        members = group[got == r]
        assert len(set(members.tolist())) == len(members)


def _groups_of_lines(seed: int) -> list[list[np.ndarray]]:
    rng = np.random.default_rng(seed)
    groups = []
    for _ in range(int(rng.integers(1, 8))):
        lines = []
        for _ in range(int(rng.integers(0, 6))):
            n = int(rng.integers(3, 20))
            line = np.cumsum(rng.normal(0.0, 1.5, (n, 2)), axis=0) + rng.uniform(-30.0, 30.0, 2)
            if rng.random() < 0.3:
                line[1] = line[0]  # a repeated point
            if rng.random() < 0.2:
                line = line[:3] * 1e-3  # shorter than the tangents' reach
            lines.append(line)
        groups.append(lines)
    return groups


def _by_trip(per_trip: list[list[np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every group's lines one after another, as the compiled kernels take them: the points,
    where each line's begin, where each group's lines begin."""
    lines = [ln for own in per_trip for ln in own]
    pts = np.concatenate(lines) if lines else np.zeros((0, 2))
    return (pts, np.cumsum([0] + [len(ln) for ln in lines], dtype=np.int64),
            np.cumsum([0] + [len(own) for own in per_trip], dtype=np.int64))


@pytest.mark.parametrize("seed", range(5))
def test_lengths_and_end_tangents_by_group_equal_one_concat_axis_per_group(seed: int) -> None:
    from egcvmap_stream.fusion.polylines import end_tangents
    from egcvmap_stream.geometry.resampling import concat_axis

    for closed in (False, True):
        groups = _groups_of_lines(seed)
        lengths = line_lengths_compiled(*_by_trip(groups), closed)
        expected = [concat_axis(g, closed)[3] for g in groups if g]
        assert np.array_equal(lengths, np.concatenate(expected))
    tangents = end_tangents_compiled(*_by_trip(groups), 3.0)
    expected = [end_tangents(g, 3.0) for g in groups if g]
    assert np.array_equal(tangents, np.concatenate(expected))


@pytest.mark.parametrize("closed", [False, True])
def test_resampling_all_lines_at_once_equals_resample_batch(closed: bool) -> None:
    rng = np.random.default_rng(7)
    lines = [np.cumsum(rng.normal(0.0, 3.0, (int(rng.integers(2, 40)), 2)), axis=0) + rng.uniform(-50, 50, 2)
             for _ in range(60)]
    lines[4][2] = lines[4][1]  # a repeated point
    lines[9] = np.vstack([lines[9][:1], lines[9][:1], lines[9][1:]])
    pts = np.concatenate(lines)
    line_start = np.cumsum([0] + [len(ln) for ln in lines], dtype=np.int64)
    for n in (2, 16, 30):
        stack, length = resample_lines_compiled(pts, line_start, n, closed)
        ref_stack, ref_length = resample_batch(lines, n, closed)
        assert stack.tobytes() == ref_stack.tobytes() and length.tobytes() == ref_length.tobytes()
