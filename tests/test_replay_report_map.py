"""The replay report's mAP column scores a version within its own tile, not a 60 m box."""

from __future__ import annotations

import numpy as np
import pytest

from egcvmap_stream.domain import ElementClass, MapElement
from egcvmap_stream.replay.report import version_map_percent
from egcvmap_stream.tiles import TileFrame, tile_of

TILE = tile_of(121.47, 31.23)  # a z19 tile about 65 m across


def test_the_truth_as_the_map_scores_100_up_to_the_tile_edge() -> None:
    frame = TileFrame(TILE)
    x0, y0, x1, y1 = frame.bounds_m
    assert x1 - x0 > 64.0 and y1 - y0 > 64.0
    # dividers 1.5 m inside the tile's east and west edges (outside the simulator's 60 m
    # box), a stop line inside both, a crosswalk at the north edge
    local = [
        MapElement(ElementClass.LANE_DIVIDER, np.array([[x1 - 1.5, -20.0], [x1 - 1.5, 20.0]])),
        MapElement(ElementClass.LANE_DIVIDER, np.array([[x0 + 1.5, -20.0], [x0 + 1.5, 20.0]])),
        MapElement(ElementClass.STOP_LINE, np.array([[-2.0, 0.0], [2.0, 0.0]])),
        MapElement(ElementClass.CROSSWALK, np.array([[-5.0, y1 - 4.0], [5.0, y1 - 4.0], [5.0, y1 - 1.0],
                                                     [-5.0, y1 - 1.0]])),
    ]
    lonlat = [e.with_points(frame.to_lonlat(e.points)) for e in local]
    assert version_map_percent(TILE, lonlat, lonlat) == pytest.approx(100.0)
    # without the east divider, half the dividers are found: AP 50 for the class
    assert version_map_percent(TILE, lonlat[1:], lonlat) == pytest.approx((50.0 + 100.0 + 100.0) / 3)


def test_a_tile_without_truth_is_unscored() -> None:
    frame = TileFrame(TILE)
    far = MapElement(ElementClass.STOP_LINE, np.array([[500.0, 0.0], [504.0, 0.0]]))
    assert version_map_percent(TILE, [], [far.with_points(frame.to_lonlat(far.points))]) is None
