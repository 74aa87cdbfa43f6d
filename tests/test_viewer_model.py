"""The view's model, frame and ground-truth loading, without a server or a browser."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from egcvmap_stream.datasets import elements_geojson, write_scene
from egcvmap_stream.domain import ElementClass, MapElement, TileUpdate
from egcvmap_stream.planner import TileChange
from egcvmap_stream.tiles import TileFrame, quadkey_to_tile_xy, tile_xy_to_quadkey
from egcvmap_stream.updater.diff import diff_updates
from egcvmap_stream.updater.hashing import content_hash_of_update
from egcvmap_stream.viewer.model import RESYNC, Subscription, ViewModel
from egcvmap_stream.viewer.projection import ViewFrame
from egcvmap_stream.viewer.synthetic import ORIGIN_TILE, synthetic_update, tile_grid
from egcvmap_stream.viewer.truth import load_truth

TILE = ORIGIN_TILE


def _east(tile: str, dx: int = 1) -> str:
    x, y, _ = quadkey_to_tile_xy(tile)
    return tile_xy_to_quadkey(x + dx, y)


def _update(version: int, elements: list[MapElement], tile: str = TILE, trips: int = 3) -> TileUpdate:
    draft = TileUpdate(tile, version, version - 1 or None, 1_000 * version,
                       tuple(f"t{version}-{i}" for i in range(trips)), "classical", "", "", tuple(elements))
    return TileUpdate(tile, version, draft.parent_version, draft.created_at_ns, draft.trip_ids, draft.fuser,
                      draft.model_id, content_hash_of_update(draft), draft.elements)


def _line(element_id: str, y_m: float, cls: ElementClass = ElementClass.LANE_DIVIDER,
          score: float = 0.8, tile: str = TILE) -> MapElement:
    frame = TileFrame(tile)
    pts = frame.to_lonlat(np.array([[-20.0, y_m], [20.0, y_m]]))
    return MapElement(cls, pts, score=score, element_id=element_id, support=3)


def test_neighbouring_tiles_share_edges_and_units_are_metres() -> None:
    frame = ViewFrame.at_tile(TILE)
    a = frame.tile_outline(TILE)
    b = frame.tile_outline(_east(TILE))
    assert b[0] == pytest.approx(a[2], abs=1e-6)
    assert b[1] == pytest.approx(a[1], abs=1e-6) and b[3] == pytest.approx(a[3], abs=1e-6)
    xmin, ymin, xmax, ymax = TileFrame(TILE).bounds_m
    assert a[2] - a[0] == pytest.approx(xmax - xmin, rel=0.01)
    assert a[3] - a[1] == pytest.approx(ymax - ymin, rel=0.01)
    lonlat = np.array([[121.47, 31.23], [121.48, 31.22]])
    assert np.allclose(frame.unproject(frame.project(lonlat)), lonlat, atol=1e-10)


def test_changes_track_the_version_that_last_changed_each_element() -> None:
    model = ViewModel()
    events: list[dict] = []
    model.add_listener(events.append)
    v1 = _update(1, [_line("a", 0.0), _line("b", 3.5), _line("c", -3.5, ElementClass.STOP_LINE)])
    model.apply_update(v1, received_at_ns=5)
    moved_b = _line("b", 4.0)
    v2 = _update(2, [_line("a", 0.0), moved_b, _line("d", 7.0)])
    model.apply_update(v2, received_at_ns=6)
    model.apply_update(v1)  # an older version is ignored
    assert [e["type"] for e in events] == ["change", "change"]
    change = events[-1]
    assert (change["version"], change["previous_version"]) == (2, 1)
    assert [e["id"] for e in change["added"]] == ["d"]
    assert [e["id"] for e in change["modified"]] == ["b"]
    assert [e["id"] for e in change["removed"]] == ["c"]
    assert change["record"] == {**change["record"], "trips": 3, "added": 1, "modified": 1, "removed": 1,
                                "diff_size": 3}
    tile = model.tile_json(TILE)
    assert tile is not None
    assert {e["id"]: e["changed_in"] for e in tile["elements"]} == {"a": 1, "b": 2, "d": 2}
    assert tile["version"] == 2 and tile["first_version"] == 1
    # Points are in view metres: the divider at y=0 spans 40 m.
    a = next(e for e in tile["elements"] if e["id"] == "a")
    assert abs(a["pts"][1][0] - a["pts"][0][0]) == pytest.approx(40.0, rel=0.01)


def test_live_changes_from_the_planner_are_applied_like_diffs() -> None:
    model = ViewModel()
    base = _update(1, [_line("a", 0.0), _line("b", 3.5)])
    new = _update(2, [_line("a", 0.5), _line("e", -2.0)])
    model.apply_change(TileChange(TILE, 1, 0, base.elements, (), (), base, resynced=True))
    diff = diff_updates(base, new)
    model.apply_change(TileChange(TILE, 2, 1, diff.added, diff.removed, diff.modified, new, resynced=False))
    tile = model.tile_json(TILE)
    assert tile is not None
    assert sorted((e["id"], e["changed_in"]) for e in tile["elements"]) == [("a", 2), ("e", 2)]
    history = model.history_json(TILE)
    assert history is not None
    assert [(v["version"], v["resynced"]) for v in history["versions"]] == [(2, False), (1, True)]


@pytest.mark.parametrize("feed", ["states", "live changes"])
def test_min_score_shows_only_elements_scored_at_least_it(feed: str) -> None:
    """The viewer's cut is the planner's: an element below it is not shown, one falling below
    it leaves the view (reported removed), one rising to it enters (reported added); an
    unscored element counts as 1."""
    model = ViewModel(min_score=0.5)
    events: list[dict] = []
    model.add_listener(events.append)
    v1 = _update(1, [_line("a", 0.0, score=0.9), _line("b", 3.5, score=0.3), _line("c", 7.0, score=0.6),
                     MapElement(ElementClass.STOP_LINE, _line("d", -3.5).points, element_id="d")])
    v2 = _update(2, [_line("a", 0.0, score=0.9), _line("b", 3.5, score=0.5), _line("c", 7.0, score=0.4),
                     MapElement(ElementClass.STOP_LINE, _line("d", -3.5).points, element_id="d")])
    if feed == "states":
        model.apply_update(v1)
        model.apply_update(v2)
    else:  # the subscriber's change lists are the published diff: the model applies its own cut
        model.apply_change(TileChange(TILE, 1, 0, v1.elements, (), (), v1, resynced=True))
        diff = diff_updates(v1, v2)
        model.apply_change(TileChange(TILE, 2, 1, diff.added, diff.removed, diff.modified, v2,
                                      resynced=False))
    assert [sorted(e["id"] for e in ev["added"]) for ev in events] == [["a", "c", "d"], ["b"]]
    assert [e["id"] for e in events[1]["removed"]] == ["c"]
    assert events[1]["modified"] == []
    tile = model.tile_json(TILE)
    assert tile is not None
    assert sorted(e["id"] for e in tile["elements"]) == ["a", "b", "d"]
    latest = model.latest(TILE)
    assert latest is not None and sorted(str(e.element_id) for e in latest.elements) == ["a", "b", "d"]
    with pytest.raises(ValueError, match="min_score"):
        ViewModel(min_score=1.5)


def test_history_is_bounded_and_old_versions_can_be_shown() -> None:
    model = ViewModel(history=3)
    for version in range(1, 6):
        model.apply_update(_update(version, [_line("a", 0.1 * version), _line(f"n{version}", 5.0)]))
    history = model.history_json(TILE)
    assert history is not None
    assert [v["version"] for v in history["versions"]] == [5, 4, 3]
    assert model.version_json(TILE, 2) is None
    v3 = model.version_json(TILE, 3)
    assert v3 is not None
    assert sorted(e["id"] for e in v3["elements"]) == ["a", "n3"]
    assert v3["trips"] == 3 and len(v3["trip_ids"]) == 3
    assert model.version_json("0" * 19, 1) is None


def test_snapshot_then_events_reproduce_the_state_and_slow_clients_resync() -> None:
    model = ViewModel(subscriber_capacity=2)
    model.apply_update(synthetic_update(TILE, 5))
    subscription, text = model.subscribe()
    snapshot = json.loads(text)
    assert {**snapshot, "now_ns": 0} == {**json.loads(json.dumps(model.snapshot())), "now_ns": 0}
    assert set(snapshot["tiles"]) == {TILE} and len(snapshot["tiles"][TILE]["elements"]) == 5
    model.apply_update(synthetic_update(TILE, 6, version=2))
    item = subscription.get(1.0)
    assert item is not None and item[0] == "change"
    assert json.loads(item[1])["seq"] == snapshot["seq"] + 1
    for version in range(3, 7):
        model.apply_update(synthetic_update(TILE, 6, version=version))
    item = subscription.get(1.0)
    assert item is not None and item[0] == RESYNC
    model.unsubscribe(subscription)
    assert model.subscriber_count == 0
    closing = Subscription(4)
    closing.close()
    item = closing.get(1.0)
    assert item is not None and item[0] == "__closed__"


def test_synthetic_grid_tiles_are_distinct_and_valid() -> None:
    tiles = tile_grid(9)
    assert len(set(tiles)) == 9
    update = synthetic_update(tiles[0], 25)
    assert len(update.elements) == 25
    assert {e.cls for e in update.elements} == set(ElementClass)
    assert update.content_hash == content_hash_of_update(update)


def test_truth_from_a_data_directory_and_from_geojson(tmp_path: Path) -> None:
    other = _east(TILE)
    local = [MapElement(ElementClass.LANE_DIVIDER, np.array([[-10.0, 0.0], [10.0, 0.0]]))]
    write_scene(tmp_path / "data", TILE, [local], local)  # named by its tile
    write_scene(tmp_path / "data", "sim0000001", [local], local)  # placed on the --tile given
    truth = load_truth(tmp_path / "data", tiles=[TILE, other])
    assert len(truth) == 2
    centres = sorted(float(e.points.mean(axis=0)[0]) for e in truth)
    expected = sorted(float(TileFrame(t).frame.lon0) for t in (TILE, other))
    assert np.allclose(centres, expected, atol=1e-7)
    path = tmp_path / "truth.geojson"
    path.write_text(json.dumps(elements_geojson(local, TileFrame(TILE).frame)))
    assert len(load_truth(path)) == 1
    model = ViewModel()
    model.set_truth(truth)
    assert len(model.truth_json()["elements"]) == 2
    assert model.frame is not None
