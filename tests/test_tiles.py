"""Quadkeys, tile-local frames against pyproj geodesics, and splitting trips into tiles."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pyproj import Geod

from egcvmap_stream.domain import Condition, ElementClass, MapElement, Trip
from egcvmap_stream.errors import InvalidTile
from egcvmap_stream.geometry import clip_polyline, path_length
from egcvmap_stream.tiles import (
    MAX_MERCATOR_LAT,
    TileFrame,
    context_box_lonlat,
    lonlat_to_tile_xy,
    neighbours,
    outermost_shards,
    quadkey_to_tile_xy,
    region_of,
    split_trip,
    tile_bounds_lonlat,
    tile_of,
    tile_xy_to_quadkey,
    tiles_in_box,
    validate_tile,
)

GEOD = Geod(ellps="WGS84")
LATITUDES = [0.0, 31.2, 48.137, 60.17, -33.87]
lons = st.floats(-179.999, 179.999)
lats = st.floats(-MAX_MERCATOR_LAT + 1e-6, MAX_MERCATOR_LAT - 1e-6)


@given(st.integers(0, (1 << 19) - 1), st.integers(0, (1 << 19) - 1))
def test_quadkey_xy_round_trip(x: int, y: int) -> None:
    key = tile_xy_to_quadkey(x, y)
    assert validate_tile(key) == key
    assert quadkey_to_tile_xy(key) == (x, y, 19)


@given(lons, lats)
def test_tile_of_contains_the_point(lon: float, lat: float) -> None:
    tile = tile_of(lon, lat)
    west, south, east, north = tile_bounds_lonlat(tile)
    assert west - 1e-9 <= lon <= east + 1e-9
    assert south - 1e-9 <= lat <= north + 1e-9
    assert region_of(tile) == tile[:12]
    assert TileFrame(tile).region == tile[:12]


def test_region_of_validates() -> None:
    with pytest.raises(InvalidTile):
        region_of("12345")
    with pytest.raises(InvalidTile):
        TileFrame("0" * 18 + "4")


def test_neighbours_are_the_eight_adjacent_tiles() -> None:
    tile = tile_of(11.575, 48.137)
    x, y, _ = quadkey_to_tile_xy(tile)
    around = neighbours(tile)
    assert len(set(around)) == 8 and tile not in around
    assert {quadkey_to_tile_xy(t)[:2] for t in around} == {
        (x + dx, y + dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1) if dx or dy
    }
    top = tile_xy_to_quadkey(5, 0)
    assert len(neighbours(top)) == 5  # nothing north of the top row
    assert tile_xy_to_quadkey((1 << 19) - 1, 7) in neighbours(tile_xy_to_quadkey(0, 7))  # wraps in x


@pytest.mark.parametrize("lat", LATITUDES)
def test_tile_size_and_local_round_trip_below_a_millimetre(lat: float) -> None:
    frame = TileFrame(tile_of(11.575, lat))
    xmin, ymin, xmax, ymax = frame.bounds_m
    # 76 m wide at the equator, 38 m at 60 degrees; square to within the ellipsoid's flattening.
    width, height = xmax - xmin, ymax - ymin
    assert 76.5 * np.cos(np.radians(lat)) - 1 < width < 76.5 * np.cos(np.radians(lat)) + 1
    assert abs(width / height - 1.0) < 0.01
    rng = np.random.default_rng(int(abs(lat) * 100))
    local = rng.uniform([xmin - 10, ymin - 10], [xmax + 10, ymax + 10], (500, 2))
    back = frame.to_local(frame.to_lonlat(local))
    assert np.abs(back - local).max() < 1e-3
    west, south, east, north = frame.bounds_lonlat
    lonlat = rng.uniform([west, south], [east, north], (500, 2))
    lonlat_back = frame.to_lonlat(frame.to_local(lonlat))
    # 1 mm is about 9e-9 degrees of latitude.
    assert np.abs(lonlat_back - lonlat).max() < 1e-9


@pytest.mark.parametrize("lat", LATITUDES)
def test_local_distances_agree_with_geodesics(lat: float) -> None:
    frame = TileFrame(tile_of(-3.7, lat))
    west, south, east, north = frame.bounds_lonlat
    rng = np.random.default_rng(7)
    a = rng.uniform([west, south], [east, north], (300, 2))
    b = rng.uniform([west, south], [east, north], (300, 2))
    corners = np.array([[west, south], [east, north], [west, north], [east, south]])
    a, b = np.vstack([a, corners[:2]]), np.vstack([b, corners[2:]])
    _, _, geodesic = GEOD.inv(a[:, 0], a[:, 1], b[:, 0], b[:, 1])
    local = np.linalg.norm(frame.to_local(a) - frame.to_local(b), axis=1)
    keep = geodesic > 1.0
    assert np.abs(local[keep] / geodesic[keep] - 1.0).max() < 1e-3


def test_tiles_in_box_and_context_box() -> None:
    tile = tile_of(2.35, 48.85)
    west, south, east, north = tile_bounds_lonlat(tile)
    assert tiles_in_box(west + 1e-9, south + 1e-9, east - 1e-9, north - 1e-9) == [tile]
    cw, cs, ce, cn = context_box_lonlat(tile, 5.0)
    assert cw < west < east < ce and cs < south < north < cn
    assert len(tiles_in_box(cw, cs, ce, cn)) == 9


# ---------------------------------------------------------------------------- split_trip


def _corner_setup(lat: float = 48.137) -> tuple[str, TileFrame, tuple[float, float]]:
    tile = tile_of(11.575, lat)
    frame = TileFrame(tile)
    _, south, east, _ = frame.bounds_lonlat
    return tile, frame, (east, south)  # the tile's south-east corner


def _trip(elements: list[MapElement], coverage: np.ndarray | None = None) -> Trip:
    return Trip("veh-1", "trip-1", 1_000, tuple(elements), Condition.RAIN, coverage)


def _assert_inside_context(batches: list, margin_m: float) -> None:
    for batch in batches:
        frame = TileFrame(batch.tile)
        xmin, ymin, xmax, ymax = frame.context_bounds_m(margin_m)
        arrays = [e.points for e in batch.elements]
        if batch.coverage is not None:
            arrays.append(batch.coverage)
        for pts in arrays:
            local = frame.to_local(pts)
            assert (local[:, 0] >= xmin - 1e-6).all() and (local[:, 0] <= xmax + 1e-6).all()
            assert (local[:, 1] >= ymin - 1e-6).all() and (local[:, 1] <= ymax + 1e-6).all()


@pytest.mark.parametrize("lat", LATITUDES)
def test_element_crossing_a_corner_lands_in_all_four_tiles(lat: float) -> None:
    tile, frame, (lon_c, lat_c) = _corner_setup(lat)
    corner_m = frame.to_local(np.array([lon_c, lat_c]))
    line_m = corner_m + np.array([[-20.0, 20.0], [20.0, -20.0]])  # diagonal through the corner
    walk_m = corner_m + np.array([[-8.0, -8.0], [8.0, -8.0], [8.0, 8.0], [-8.0, 8.0]])
    trip = _trip(
        [
            MapElement(ElementClass.LANE_DIVIDER, frame.to_lonlat(line_m), score=0.8, element_id="a"),
            MapElement(ElementClass.CROSSWALK, frame.to_lonlat(walk_m)),
        ]
    )
    batches = split_trip(trip, margin_m=5.0)
    x, y, _ = quadkey_to_tile_xy(tile)
    expected = sorted(tile_xy_to_quadkey(x + dx, y + dy) for dx in (0, 1) for dy in (0, 1))
    assert [b.tile for b in batches] == expected
    for batch in batches:
        assert (batch.vehicle_id, batch.trip_id, batch.captured_at_ns) == ("veh-1", "trip-1", 1_000)
        assert batch.condition is Condition.RAIN and batch.coverage is None
        classes = [e.cls for e in batch.elements]
        assert classes.count(ElementClass.CROSSWALK) == 1
        assert classes.count(ElementClass.LANE_DIVIDER) == 1
        lane = next(e for e in batch.elements if e.cls is ElementClass.LANE_DIVIDER)
        assert (lane.score, lane.element_id) == (0.8, "a")
    _assert_inside_context(batches, 5.0)


def test_margin_controls_which_neighbours_see_an_element() -> None:
    tile, frame, _ = _corner_setup()
    xmax = frame.bounds_m[2]
    # A stop line 3 m inside the east edge, away from the corners.
    line_m = np.array([[xmax - 3.0, -5.0], [xmax - 3.0, 5.0]])
    trip = _trip([MapElement(ElementClass.STOP_LINE, frame.to_lonlat(line_m))])
    x, y, _ = quadkey_to_tile_xy(tile)
    east_tile = tile_xy_to_quadkey(x + 1, y)
    assert [b.tile for b in split_trip(trip, margin_m=5.0)] == sorted([tile, east_tile])
    assert [b.tile for b in split_trip(trip, margin_m=2.0)] == [tile]
    assert [b.tile for b in split_trip(trip, margin_m=0.0)] == [tile]


def test_polyline_reentering_the_context_box_gives_several_pieces() -> None:
    tile, frame, _ = _corner_setup()
    xmax = frame.bounds_m[2]
    zigzag = np.array([[0.0, 0.0], [xmax + 20.0, 0.0], [xmax + 20.0, 10.0], [0.0, 10.0]])
    trip = _trip([MapElement(ElementClass.LANE_DIVIDER, frame.to_lonlat(zigzag))])
    batch = next(b for b in split_trip(trip, margin_m=5.0) if b.tile == tile)
    assert len(batch.elements) == 2


def test_coverage_only_tiles_get_empty_batches() -> None:
    tile, frame, _ = _corner_setup()
    xmax = frame.bounds_m[2]
    coverage_m = np.array([[-10.0, -10.0], [xmax + 25.0, -10.0], [xmax + 25.0, 10.0], [-10.0, 10.0]])
    line_m = np.array([[-5.0, 0.0], [5.0, 0.0]])
    trip = _trip(
        [MapElement(ElementClass.LANE_DIVIDER, frame.to_lonlat(line_m))], coverage=frame.to_lonlat(coverage_m)
    )
    batches = split_trip(trip)
    x, y, _ = quadkey_to_tile_xy(tile)
    east_tile = tile_xy_to_quadkey(x + 1, y)
    assert [b.tile for b in batches] == sorted([tile, east_tile])
    by_tile = {b.tile: b for b in batches}
    assert len(by_tile[tile].elements) == 1 and by_tile[tile].coverage is not None
    assert by_tile[east_tile].elements == () and by_tile[east_tile].coverage is not None
    _assert_inside_context(batches, 5.0)


def test_empty_trip_gives_no_batches() -> None:
    assert split_trip(_trip([])) == []
    with pytest.raises(ValueError):
        split_trip(_trip([]), margin_m=-1.0)


@given(
    st.lists(st.tuples(st.floats(-150, 150), st.floats(-150, 150)), min_size=2, max_size=8),
    st.sampled_from(LATITUDES),
    st.floats(0.0, 10.0),
)
def test_split_loses_nothing_and_stays_inside(points: list, lat: float, margin_m: float) -> None:
    _, frame, _ = _corner_setup(lat)
    element = MapElement(ElementClass.LANE_DIVIDER, frame.to_lonlat(np.array(points)))
    batches = split_trip(_trip([element]), margin_m=margin_m)
    _assert_inside_context(batches, margin_m)
    assert [b.tile for b in batches] == sorted({b.tile for b in batches})
    # Clipping each batch back to its own tile (no margin) recovers the whole length.
    total = 0.0
    for batch in batches:
        tf = TileFrame(batch.tile)
        for piece in batch.elements:
            for p in clip_polyline(tf.to_local(piece.points), tf.bounds_m):
                total += path_length(frame.to_local(tf.to_lonlat(p)))  # one frame for all lengths
    length = path_length(frame.to_local(element.points))
    assert abs(total - length) <= 1e-6 * max(length, 1.0) + 1e-6


def test_tile_of_clamps_polar_latitudes() -> None:
    assert lonlat_to_tile_xy(0.0, 89.9)[1] == 0
    assert lonlat_to_tile_xy(0.0, -89.9)[1] == (1 << 19) - 1


def test_outermost_shards_drops_repeats_and_nested_ones() -> None:
    region = "132121102130"
    assert outermost_shards([region + "1", region, region + "12", region]) == (region,)
    assert outermost_shards([region + "1", region + "2", region + "1"]) == (region + "1", region + "2")
    assert outermost_shards([region + "10", region + "1"]) == (region + "1",)
    assert outermost_shards([]) == ()
