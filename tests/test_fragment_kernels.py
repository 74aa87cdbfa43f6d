"""The compiled fragment joins of all trips against the trip-by-trip numpy joins, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from egcvmap_stream.domain import ElementClass
from egcvmap_stream.fusion.clustering import (
    _LINK_POINTS,
    _TANGENT_REACH_M,
    ClusterConfig,
    _joined,
    _joined_in_numpy,
)
from egcvmap_stream.geometry.fragment_kernels import fragment_joins_compiled
from egcvmap_stream.geometry.fusion_kernels import end_tangents_compiled
from egcvmap_stream.geometry.points import split_rows
from egcvmap_stream.geometry.resampling import resample_batch
from egcvmap_stream.sim import SimConfig, simulate_scene

CONFIG = ClusterConfig()


def _by_trip(per_trip: list[list[np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every trip's lines one after another: the points, where each line's begin, where each
    trip's lines begin."""
    lines = [ln for own in per_trip for ln in own]
    pts = np.concatenate(lines) if lines else np.zeros((0, 2))
    return (pts, np.cumsum([0] + [len(ln) for ln in lines], dtype=np.int64),
            np.cumsum([0] + [len(own) for own in per_trip], dtype=np.int64))


def _compiled(per_trip: list[list[np.ndarray]]) -> tuple[list[np.ndarray], list[int]]:
    """:func:`_joined` of the trips' lines, one by one."""
    pts, line_start, group_start = _by_trip(per_trip)
    trip = np.repeat(np.arange(len(per_trip)), [len(own) for own in per_trip])
    joined, joined_start, joined_trip = _joined(pts, line_start, group_start, trip, CONFIG)
    return split_rows(joined, np.diff(joined_start)), joined_trip.tolist()


def _in_numpy(per_trip: list[list[np.ndarray]]) -> tuple[list[np.ndarray], list[int]]:
    raw = [p for own in per_trip for p in own]
    raw_trip = np.repeat(np.arange(len(per_trip)), [len(own) for own in per_trip])
    pts, line_start, group_start = _by_trip(per_trip)
    tangents = end_tangents_compiled(pts, line_start, group_start, _TANGENT_REACH_M)
    return _joined_in_numpy(per_trip, resample_batch(raw, _LINK_POINTS, False)[0], raw_trip, tangents,
                            group_start, CONFIG)


def _assert_same(per_trip: list[list[np.ndarray]]) -> int:
    """Both joins agree; returns how many lines the joins removed."""
    lines, trips = _compiled(per_trip)
    ref_lines, ref_trips = _in_numpy(per_trip)
    assert trips == ref_trips
    assert len(lines) == len(ref_lines)
    for a, b in zip(lines, ref_lines, strict=True):
        assert a.shape == b.shape and a.tobytes() == b.tobytes()
    return sum(len(own) for own in per_trip) - len(lines)


def _fragments(rng: np.random.Generator, n_trips: int) -> list[list[np.ndarray]]:
    """Trips seeing a few straight and curved lines cut into pieces with gaps of 0-10 m."""
    base = [np.stack([np.linspace(-40, 40, 81), off + 0.002 * np.linspace(-40, 40, 81) ** 2], axis=1)
            for off in (-3.5, 0.0, 3.5)]
    trips = []
    for _ in range(n_trips):
        own = []
        for line in base:
            cuts = np.sort(rng.choice(np.arange(5, 76), size=4, replace=False))
            keep = 0
            for cut in cuts:
                if cut - keep < 2:
                    continue
                piece = line[keep:cut] + rng.normal(0.0, 0.05, (cut - keep, 2))
                if len(piece) >= 2:
                    own.append(piece[::-1].copy() if rng.random() < 0.3 else piece)
                keep = cut + int(rng.integers(0, 8))
            if keep < 79:
                own.append(line[keep:] + rng.normal(0.0, 0.05, (len(line) - keep, 2)))
        trips.append(own)
    return trips


@pytest.mark.parametrize("seed", range(5))
def test_cut_lines_join_as_in_numpy(seed: int) -> None:
    assert _assert_same(_fragments(np.random.default_rng(seed), 4)) > 0


def test_simulated_trips_join_as_in_numpy() -> None:
    removed = 0
    for seed in range(900000, 900006):
        trips = simulate_scene(seed, SimConfig(n_trips=10)).trips
        removed += _assert_same([[e.points for e in t.elements if e.cls is ElementClass.LANE_DIVIDER]
                                 for t in trips])
    assert removed > 0


def test_trips_of_one_line_or_none_are_left_as_they_are() -> None:
    line = np.array([[0.0, 0.0], [5.0, 0.0]])
    lines, trips = _compiled([[], [line], []])
    assert trips == [1] and lines[0].tobytes() == line.tobytes()


def test_a_dot_product_at_its_threshold_is_left_to_numpy() -> None:
    # two fragments end to end: the facing test is -(t_a . t_b) = 1 against a min_cos of 1
    pts = np.array([[0.0, 0.0], [4.0, 0.0], [5.0, 0.0], [9.0, 0.0]])
    line_start, group_start = np.array([0, 2, 4]), np.array([0, 2])
    tangents = end_tangents_compiled(pts, line_start, group_start, 3.0)
    *_, unsure = fragment_joins_compiled(pts, line_start, group_start, tangents, 8.0, 1.0, 0.7, 1.0, 3.0)
    assert unsure
    *_, unsure = fragment_joins_compiled(pts, line_start, group_start, tangents, 8.0, 0.96, 0.7, 1.0, 3.0)
    assert not unsure
