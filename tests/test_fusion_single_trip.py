"""The single-trip baseline."""

from __future__ import annotations

import numpy as np

from egcvmap_stream.domain import ElementClass, LocalTrip, MapElement, TileExtent
from egcvmap_stream.fusers import make_fuser
from egcvmap_stream.fusion.single_trip import SingleTripFuser

LANE = ElementClass.LANE_DIVIDER


def trip(k: int, elements: list[MapElement]) -> LocalTrip:
    return LocalTrip(f"v{k}", f"t{k}", k, tuple(elements))


def test_outputs_the_newest_trip_clipped_and_scored() -> None:
    old = trip(0, [MapElement(LANE, [[-10, 0], [10, 0]])])
    new = trip(1, [MapElement(LANE, [[-40, 5], [20, 5]]), MapElement(LANE, [[0, 8], [5, 8]], score=0.4)])
    out = SingleTripFuser().fuse([old, new], TileExtent())
    assert len(out) == 2
    np.testing.assert_allclose(out[0].points, [[-30, 5], [20, 5]])
    assert [e.score for e in out] == [1.0, 0.4]
    assert all(e.support == 1 and e.element_id is None for e in out)


def test_element_wholly_outside_the_tile_is_dropped() -> None:
    out = SingleTripFuser().fuse([trip(0, [MapElement(LANE, [[31, 0], [34, 0]])])], TileExtent())
    assert out == []


def test_no_trips_no_elements() -> None:
    assert SingleTripFuser().fuse([], TileExtent()) == []


def test_factory_builds_it_by_name() -> None:
    fuser = make_fuser("single-trip")
    assert fuser.name == "single-trip"
    assert fuser.model_id == "single-trip/1"
