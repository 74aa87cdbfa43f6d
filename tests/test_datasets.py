"""EGC-VMAP dataset files and GeoJSON export."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from egcvmap_stream.datasets import (
    DatasetScene,
    centre_frame,
    element_wkt,
    elements_geojson,
    list_scenes,
    read_element_file,
    read_predictions,
    read_scene,
    tile_update_geojson,
    write_element_file,
    write_geojson,
    write_predictions,
    write_scene,
)
from egcvmap_stream.domain import ElementClass, MapElement, TileUpdate
from egcvmap_stream.errors import DatasetError
from egcvmap_stream.testing import assert_maps_equal
from egcvmap_stream.tiles import LocalFrame

LANE = ElementClass.LANE_DIVIDER
STOP = ElementClass.STOP_LINE
WALK = ElementClass.CROSSWALK


def _elements(rng: np.random.Generator, score: bool = False) -> list[MapElement]:
    out = []
    for i, cls in enumerate([LANE, STOP, WALK, LANE, WALK]):
        n = 3 + i
        if cls.is_closed:
            angles = np.sort(rng.uniform(0, 2 * np.pi, n))
            unit = np.stack([np.cos(angles), np.sin(angles)], axis=1)
            pts = unit * rng.uniform(1, 5) + rng.normal(0, 20, 2)
        else:
            pts = np.cumsum(rng.normal(0, 3, (n, 2)), axis=0) + rng.normal(0, 1e-7, (n, 2))
        out.append(MapElement(cls, pts, score=float(rng.uniform()) if score else None))
    return out


def _write(path: Path, text: str) -> Path:
    path.write_bytes(text.encode("utf-8"))
    return path


def test_element_file_round_trip_is_exact(tmp_path: Path) -> None:
    elements = _elements(np.random.default_rng(1))
    path = tmp_path / "deep" / "dir" / "0.txt"
    write_element_file(path, elements)
    assert path.read_text().splitlines()[0] == "geom\ttype"
    back = read_element_file(path)
    assert_maps_equal(back, elements)
    assert all(e.score is None for e in back)


def test_predictions_round_trip_scores(tmp_path: Path) -> None:
    elements = _elements(np.random.default_rng(2), score=True)
    write_predictions(tmp_path, "scene_a", elements)
    assert (tmp_path / "scene_a.txt").read_text().splitlines()[0] == "geom\ttype\tscore"
    back = read_predictions(tmp_path, "scene_a")
    assert_maps_equal(back, elements)
    assert [e.score for e in back] == [e.score for e in elements]


def test_crosswalk_written_closed_and_read_without_closing_point(tmp_path: Path) -> None:
    ring = MapElement(WALK, np.array([[0, 0], [4, 0], [4, 3], [0, 3]], dtype=float))
    assert element_wkt(ring) == "POLYGON ((0.0 0.0, 4.0 0.0, 4.0 3.0, 0.0 3.0, 0.0 0.0))"
    write_element_file(tmp_path / "x.txt", [ring])
    (back,) = read_element_file(tmp_path / "x.txt")
    assert back.points.shape == (4, 2)


def test_scene_round_trip_numeric_trip_order(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    trips = [_elements(rng) for _ in range(12)]
    gt = _elements(rng)
    write_scene(tmp_path, "s2", trips, gt)
    write_scene(tmp_path, "s1", trips[:2], None)
    assert list_scenes(tmp_path) == ["s1", "s2"]
    scene = read_scene(tmp_path, "s2")
    assert isinstance(scene, DatasetScene)
    assert scene.name == "s2" and len(scene.trips) == 12
    for got, want in zip(scene.trips, trips, strict=True):
        assert_maps_equal(got, want)  # 10.txt and 11.txt after 9.txt
    assert scene.ground_truth is not None
    assert_maps_equal(scene.ground_truth, gt)
    assert read_scene(tmp_path, "s1").ground_truth is None


def test_rewriting_a_scene_with_fewer_trips_drops_stale_files(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    write_scene(tmp_path, "s", [_elements(rng) for _ in range(5)], None)
    write_scene(tmp_path, "s", [_elements(rng) for _ in range(2)], None)
    assert len(read_scene(tmp_path, "s").trips) == 2


def test_reads_quoting_crlf_multilinestring_and_blank_lines(tmp_path: Path) -> None:
    text = (
        '"geom"\t"type"\r\n'
        '"LINESTRING (0 0, 1 1, 2 1)"\t"lane_marking"\r\n'
        "MULTILINESTRING ((0 0, 1 0), (5 5, 6 6, 7 7))\tstop_location\r\n"
        '"POLYGON ((0 0, 2 0, 2 2, 0 2, 0 0))"\tcross_walk\r\n'
        "\r\n\r\n"
    )
    elements = read_element_file(_write(tmp_path / "0.txt", text))
    assert [e.cls for e in elements] == [LANE, STOP, STOP, WALK]
    np.testing.assert_array_equal(elements[1].points, [[0, 0], [1, 0]])
    np.testing.assert_array_equal(elements[2].points, [[5, 5], [6, 6], [7, 7]])
    np.testing.assert_array_equal(elements[3].points, [[0, 0], [2, 0], [2, 2], [0, 2]])


def test_reads_3d_coordinates_and_utf8_bom(tmp_path: Path) -> None:
    text = "\ufeffgeom\ttype\nLINESTRING Z (0 0 9, 1 1 9)\tlane_marking\n"
    (element,) = read_element_file(_write(tmp_path / "0.txt", text))
    np.testing.assert_array_equal(element.points, [[0, 0], [1, 1]])


@pytest.mark.parametrize(
    ("row", "needle"),
    [
        ("LINESTRING (0 0, 1\tlane_marking", "bad WKT"),
        ("LINESTRING (0 0, 1 1)\ttree", "unknown type"),
        ("LINESTRING (0 0, 1 1)", "fields"),
        ("POINT (0 0)\tlane_marking", "LINESTRING"),
        ("LINESTRING EMPTY\tlane_marking", "empty"),
        ("LINESTRING (0 0, 0 0)\tlane_marking", "distinct"),
        ("POLYGON ((0 0, 1 0, 0 0))\tcross_walk", ""),
        ("LINESTRING (0 0, nan 1)\tlane_marking", ""),
    ],
)
def test_malformed_rows_name_file_and_line(tmp_path: Path, row: str, needle: str) -> None:
    path = _write(tmp_path / "3.txt", f"geom\ttype\nLINESTRING (0 0, 1 1)\tlane_marking\n{row}\n")
    with pytest.raises(DatasetError) as info:
        read_element_file(path)
    assert info.value.line == 3
    assert info.value.path == str(path)
    assert str(info.value).startswith(f"{path}:3: ")
    assert needle in info.value.detail


@pytest.mark.parametrize("score", ["high", "nan", "1.5", "-0.1"])
def test_bad_score_is_rejected(tmp_path: Path, score: str) -> None:
    path = _write(tmp_path / "p.txt", f"geom\ttype\tscore\nLINESTRING (0 0, 1 1)\tlane_marking\t{score}\n")
    with pytest.raises(DatasetError, match="score") as info:
        read_element_file(path)
    assert info.value.line == 2


@pytest.mark.parametrize("header", ["geometry\ttype", "geom\tscore", "", "geom\ttype\ttype"])
def test_bad_or_missing_header(tmp_path: Path, header: str) -> None:
    path = _write(tmp_path / "h.txt", f"{header}\n" if header else "")
    with pytest.raises(DatasetError) as info:
        read_element_file(path)
    assert info.value.line == 1


def test_missing_scene_and_data_dir(tmp_path: Path) -> None:
    with pytest.raises(DatasetError):
        list_scenes(tmp_path)
    with pytest.raises(DatasetError):
        read_scene(tmp_path, "absent")
    with pytest.raises(DatasetError):
        read_scene(tmp_path, "../etc")
    with pytest.raises(DatasetError):
        read_element_file(tmp_path / "none.txt")


def test_wgs84_option_converts_through_the_frame(tmp_path: Path) -> None:
    frame = LocalFrame(11.575, 48.137)
    rng = np.random.default_rng(5)
    trips = [_elements(rng)]
    gt = _elements(rng)
    write_scene(tmp_path, "geo", trips, gt, frame=frame)
    first = read_element_file(tmp_path / "vec" / "geo" / "0.txt")  # raw lon/lat
    assert np.all(np.abs(first[0].points - [11.575, 48.137]) < 0.01)
    scene = read_scene(tmp_path, "geo", frame=frame)
    assert scene.ground_truth is not None
    assert_maps_equal(scene.trips[0], trips[0], atol=1e-6)
    assert_maps_equal(scene.ground_truth, gt, atol=1e-6)
    centred = centre_frame(first)
    assert abs(centred.lon0 - 11.575) < 0.01 and abs(centred.lat0 - 48.137) < 0.01


def test_wgs84_reader_rejects_out_of_range_coordinates(tmp_path: Path) -> None:
    path = _write(tmp_path / "0.txt", "geom\ttype\nLINESTRING (0 0, 200 95)\tlane_marking\n")
    with pytest.raises(DatasetError, match="range"):
        read_element_file(path, frame=LocalFrame(0.0, 0.0))


def _update() -> TileUpdate:
    return TileUpdate(
        tile="1202102332221212121",
        version=7,
        parent_version=6,
        created_at_ns=123,
        trip_ids=("t1", "t2"),
        fuser="classical",
        model_id="none",
        content_hash="abc",
        elements=(
            MapElement(LANE, np.array([[11.0, 48.0], [11.0001, 48.0001]]), 0.9, "e1", 2),
            MapElement(WALK, np.array([[11.0, 48.0], [11.0001, 48.0], [11.0001, 48.0001]]), 0.5, "e2", 1),
        ),
    )


def test_tile_update_geojson_structure(tmp_path: Path) -> None:
    collection = tile_update_geojson(_update())
    assert collection["type"] == "FeatureCollection"
    assert collection["properties"]["tile"] == "1202102332221212121"
    assert collection["properties"]["version"] == 7
    line, poly = collection["features"]
    assert line["type"] == "Feature" and line["geometry"]["type"] == "LineString"
    assert line["geometry"]["coordinates"] == [[11.0, 48.0], [11.0001, 48.0001]]
    assert line["properties"] == {"cls": "lane_divider", "id": "e1", "score": 0.9, "support": 2}
    assert poly["geometry"]["type"] == "Polygon"
    ring = poly["geometry"]["coordinates"][0]
    assert len(ring) == 4 and ring[0] == ring[-1]
    assert poly["properties"]["cls"] == "crosswalk"
    path = tmp_path / "out" / "tile.geojson"
    write_geojson(path, collection)
    assert json.loads(path.read_text()) == collection


def test_elements_geojson_local_and_wgs84() -> None:
    elements = [MapElement(STOP, np.array([[0.0, 0.0], [10.0, 0.0]]))]
    local = elements_geojson(elements, scene="s")
    assert local["properties"] == {"scene": "s", "crs": "local_m"}
    assert local["features"][0]["geometry"]["coordinates"] == [[0.0, 0.0], [10.0, 0.0]]
    assert "id" not in local["features"][0]
    geo = elements_geojson(elements, LocalFrame(2.35, 48.85))
    (a, b) = geo["features"][0]["geometry"]["coordinates"]
    assert a == [2.35, 48.85] and b[0] > 2.35 and b[1] == 48.85
