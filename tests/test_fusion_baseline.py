"""The simple baseline fuser on hand-computed cases, and every fuser's output staying in its tile."""

from __future__ import annotations

import numpy as np
import pytest

from egcvmap_stream.domain import ElementClass, LocalTrip, MapElement, TileExtent
from egcvmap_stream.fusers import make_fuser
from egcvmap_stream.fusion.baseline import BaselineFuser, group_by_chamfer
from egcvmap_stream.geometry import resample
from egcvmap_stream.sim import SimConfig, simulate_scene

LANE = ElementClass.LANE_DIVIDER
CROSS = ElementClass.CROSSWALK


def trip(k: int, elements: list[MapElement]) -> LocalTrip:
    return LocalTrip(f"v{k}", f"t{k}", k, tuple(elements))


def lane(y: float, x0: float = -10.0, x1: float = 10.0) -> MapElement:
    return MapElement(LANE, [[x0, y], [x1, y]])


def ring(x: float, y: float) -> MapElement:
    return MapElement(CROSS, [[x, y], [x + 4, y], [x + 4, y + 10], [x, y + 10]])


def test_hand_computed_groups_means_and_scores() -> None:
    # Lanes at y = 0, 0.8, 1.6 over the same x (Chamfer 0.8 between neighbours, 1.6 between
    # the outer two): supports 2, 3, 2, so the middle one seeds and takes all three, mean
    # y = 0.8, score 3/4. A lane at y = 10 drawn the other way is alone: score 1/4, its own
    # direction. Two rings 0.3 m apart tie on support 2: the first trip's seeds, output
    # as it is; the far ring is alone. A lane leaving the tile is clipped at x = 30.
    trips = [
        trip(0, [lane(0.0), ring(0.0, 15.0)]),
        trip(1, [lane(0.8), ring(0.3, 15.0)]),
        trip(2, [lane(1.6)]),
        trip(3, [lane(10.0, x0=10.0, x1=-10.0), ring(-25.0, -25.0), lane(-20.0, x0=20.0, x1=40.0)]),
    ]
    out = BaselineFuser().fuse(trips, TileExtent())
    lanes = [e for e in out if e.cls is LANE]
    rings = [e for e in out if e.cls is CROSS]
    assert [(e.score, e.support) for e in lanes] == [(0.75, 3), (0.25, 1), (0.25, 1)]
    np.testing.assert_allclose(lanes[0].points, resample(lane(0.8).points, 50), atol=1e-12)
    np.testing.assert_allclose(lanes[1].points[[0, -1]], [[10.0, 10.0], [-10.0, 10.0]])
    np.testing.assert_allclose(lanes[2].points[[0, -1]], [[20.0, -20.0], [30.0, -20.0]])
    assert [(e.score, e.support) for e in rings] == [(0.5, 2), (0.25, 1)]
    # (clipping may start the ring at another corner or turn it round: compare corners)
    for out_ring, seed in zip(rings, [ring(0.0, 15.0), ring(-25.0, -25.0)], strict=True):
        assert sorted(map(tuple, out_ring.points)) == sorted(map(tuple, seed.points))


def test_a_seed_takes_only_unused_elements() -> None:
    # Four parallel lines 0.9 m apart: supports 2, 3, 3, 2. The line at 0.9 seeds first
    # (first of the tied 3s) and takes 0, 0.9, 1.8; the line at 2.7 is left alone although
    # 1.8 was its neighbour.
    stack = np.stack([resample(lane(y).points, 50) for y in (0.0, 0.9, 1.8, 2.7)])
    groups = group_by_chamfer(stack, 1.0)
    assert [(seed, members.tolist()) for seed, members in groups] == [(1, [0, 1, 2]), (3, [3])]


def test_no_trips_no_elements_and_the_factory_builds_it() -> None:
    fuser = make_fuser("baseline")
    assert fuser.name == "baseline"
    assert fuser.fuse([], TileExtent()) == []
    assert fuser.model_id == "baseline/1(num_points=50,radius_m=1)"


@pytest.mark.parametrize("name", ["single-trip", "baseline", "classical"])
def test_every_fuser_clips_its_output_to_its_tile(name: str) -> None:
    # Simulated trips carry context beyond the tile; a fuser's output is its tile.
    scene = simulate_scene(1234, SimConfig(n_trips=6))
    extent = TileExtent()
    x0, y0, x1, y1 = extent.bounds_m
    beyond = [e for t in scene.trips for e in t.elements if (np.abs(e.points) > x1).any()]
    assert beyond, "the scene should reach beyond the tile"
    out = make_fuser(name).fuse(scene.trips, extent)
    assert out
    for element in out:
        assert (element.points >= [x0, y0]).all() and (element.points <= [x1, y1]).all()
