"""Rerun export: .rrd files written from hand-built messages and a golden recording, read back.

Every check reads the written file with Rerun's own reader (``rerun.chunk.RrdReader``) and
compares entity paths, row counts, strip counts, element ids, coordinates and timelines
with the messages that went in.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("rerun")
# After the skip: rerun and pyarrow come with the rerun extra.
import pyarrow as pa
import rerun.chunk

from egcvmap_stream import codec
from egcvmap_stream.cli import main
from egcvmap_stream.domain import (
    ELEMENT_CLASSES,
    ElementClass,
    MapElement,
    TileDiff,
    TileUpdate,
    TripBatch,
)
from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.recording import read_messages
from egcvmap_stream.replay.to_rerun import convert_to_rerun
from egcvmap_stream.tiles import TileFrame, quadkey_to_tile_xy, tile_xy_to_quadkey
from egcvmap_stream.viewer.rerun_log import (
    LOG_TIME,
    VERSION,
    RerunMapLogger,
    diff_entity,
    map_entity,
    outline_entity,
    trip_entity,
)

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = ROOT / "replay" / "golden" / "corridor_single_trip.mcap"
STRIPS = "LineStrips2D:strips"
IDS = "MapElement:element_id"
T0 = 1_700_000_000_000_000_000


@dataclass(frozen=True)
class Row:
    log_time_ns: int | None
    version: int | None
    columns: dict[str, Any]


def read_rrd(path: Path) -> dict[str, list[Row]]:
    """Every non-property entity's rows, in logging order (log time, then row id)."""
    keyed: dict[str, list[tuple[int, bytes, Row]]] = defaultdict(list)
    for chunk in rerun.chunk.RrdReader(path).stream():
        if chunk.entity_path.startswith("/__"):
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        times = (batch.column(LOG_TIME).cast(pa.int64()).to_pylist() if LOG_TIME in names
                 else [None] * batch.num_rows)
        versions = batch.column(VERSION).to_pylist() if VERSION in names else [None] * batch.num_rows
        row_ids = batch.column("rerun.controls.RowId").to_pylist()
        data = {n: batch.column(n).to_pylist() for n in names
                if n not in (LOG_TIME, VERSION, "rerun.controls.RowId")}
        for i in range(batch.num_rows):
            row = Row(times[i], versions[i], {n: values[i] for n, values in data.items()})
            keyed[chunk.entity_path.lstrip("/")].append((times[i] or 0, row_ids[i], row))
    return {entity: [row for *_, row in sorted(rows, key=lambda r: (r[0], r[1]))]
            for entity, rows in keyed.items()}


def east_of(tile: str) -> str:
    x, y, zoom = quadkey_to_tile_xy(tile)
    return tile_xy_to_quadkey(x + 1, y, zoom)


TILE = "1321211021122020103"
REGION = TILE[:12]


def lonlat(tile: str, points_m: list[list[float]]) -> np.ndarray:
    return TileFrame(tile).to_lonlat(np.array(points_m, dtype=np.float64))


def element(cls: ElementClass, tile: str, points_m: list[list[float]], element_id: str | None,
            score: float | None = 0.9) -> MapElement:
    return MapElement(cls, lonlat(tile, points_m), score=score, element_id=element_id, support=3)


def update(tile: str, version: int, elements: tuple[MapElement, ...]) -> TileUpdate:
    return TileUpdate(tile=tile, version=version, parent_version=version - 1 if version > 1 else None,
                      created_at_ns=T0 + version, trip_ids=("t1",), fuser="classical", model_id="m",
                      content_hash="0" * 64, elements=elements)


# --- hand-built messages -----------------------------------------------------------------------


def test_updates_diffs_and_trips_round_trip(tmp_path: Path) -> None:
    d1 = element(ElementClass.LANE_DIVIDER, TILE, [[-20, -5], [20, -5]], "d1")
    d2 = element(ElementClass.LANE_DIVIDER, TILE, [[-20, 5], [20, 5]], "d2", score=None)
    cw = element(ElementClass.CROSSWALK, TILE, [[0, 0], [4, 0], [4, 3], [0, 3]], "c1")
    sl = element(ElementClass.STOP_LINE, TILE, [[10, -8], [10, 8]], "s1")
    v1 = update(TILE, 1, (d1, d2, cw))
    diff = TileDiff(tile=TILE, from_version=1, to_version=2, created_at_ns=T0 + 2, added=(sl,),
                    removed=("d2",), modified=(), content_hash="1" * 64)
    v2 = update(TILE, 2, (d1, cw, sl))
    trip = TripBatch(vehicle_id="veh/1", trip_id="trip 7", tile=TILE, captured_at_ns=T0,
                     elements=(d1.with_points(d1.points), sl))
    path = tmp_path / "hand.rrd"
    with RerunMapLogger(path, frame="tile") as logger:
        logger.log_trip_batch(trip, T0 + 10)
        logger.log_update(v1, T0 + 20)
        logger.log_update(v2, T0 + 30)
        logger.log_diff(diff, T0 + 31)
    assert (logger.stats.updates, logger.stats.diffs, logger.stats.trip_batches) == (2, 1, 1)
    rows = read_rrd(path)

    expected = {map_entity(TILE, c) for c in ELEMENT_CLASSES} | {outline_entity(TILE)}
    expected |= {diff_entity(TILE, p) for p in ("added", "modified", "removed", "summary")}
    expected.add(trip_entity(TILE, "veh/1", "trip 7"))
    assert set(rows) == expected
    assert all(e.startswith((f"map/{REGION}/{TILE}/", f"diffs/{REGION}/{TILE}/", f"trips/{REGION}/{TILE}/"))
               for e in rows)

    dividers = rows[map_entity(TILE, "lane_divider")]
    assert [r.log_time_ns for r in dividers] == [T0 + 20, T0 + 30]
    assert [r.version for r in dividers] == [1, 2]
    assert [r.columns[IDS] for r in dividers] == [["d1", "d2"], ["d1"]]
    assert [r.columns["LineStrips2D:labels"] for r in dividers] == [["d1", "d2"], ["d1"]]
    scores = dividers[0].columns["MapElement:score"]
    assert scores[0] == pytest.approx(0.9) and np.isnan(scores[1])  # unknown score is NaN
    # Tile frame: tile-local metres (float32 in the file).
    np.testing.assert_allclose(dividers[0].columns[STRIPS][0], [[-20, -5], [20, -5]], atol=1e-3)
    stop_lines = rows[map_entity(TILE, "stop_line")]
    assert [len(r.columns[STRIPS]) for r in stop_lines] == [0, 1]  # an empty batch clears v1's
    ring = rows[map_entity(TILE, "crosswalk")][-1].columns[STRIPS][0]
    assert len(ring) == 5 and ring[0] == ring[-1]  # closed ring
    outline = rows[outline_entity(TILE)]
    assert outline[-1].columns["Boxes2D:labels"] == [f"{TILE} v2"]
    assert outline[-1].columns["TileUpdate:version"] == [2]

    assert rows[diff_entity(TILE, "added")][0].columns[IDS] == ["s1"]
    assert rows[diff_entity(TILE, "modified")][0].columns[STRIPS] == []
    removed = rows[diff_entity(TILE, "removed")][0]
    assert removed.version == 2 and removed.log_time_ns == T0 + 31
    assert removed.columns[IDS] == ["d2"]  # drawn from version 1, which the logger saw
    np.testing.assert_allclose(removed.columns[STRIPS][0], [[-20, 5], [20, 5]], atol=1e-3)
    summary = rows[diff_entity(TILE, "summary")][0].columns
    assert summary["TextLog:text"] == [f"{TILE} v1 -> v2: +1 ~0 -1"]
    assert summary["TileDiff:removed_ids"] == ["d2"]

    (trip_row,) = rows[trip_entity(TILE, "veh/1", "trip 7")]
    assert trip_row.log_time_ns == T0 + 10 and trip_row.version is None
    assert trip_row.columns["LineStrips2D:labels"] == ["lane_divider", "stop_line"]
    assert len(trip_row.columns[STRIPS]) == 2


def test_trip_after_update_carries_no_version(tmp_path: Path) -> None:
    path = tmp_path / "order.rrd"
    with RerunMapLogger(path) as logger:
        logger.log_update(update(TILE, 5, ()), T0)
        logger.log_trip_batch(TripBatch("v", "t", TILE, T0, ()), T0 + 1)
    rows = read_rrd(path)
    assert rows[trip_entity(TILE, "v", "t")][0].version is None
    assert rows[map_entity(TILE, "lane_divider")][0].version == 5


def test_region_frame_lines_neighbouring_tiles_up(tmp_path: Path) -> None:
    east = east_of(TILE)
    assert east[:12] == REGION
    west_frame, east_frame = TileFrame(TILE), TileFrame(east)
    xmax = west_frame.bounds_m[2]
    # One line across the shared edge, as split_trip would cut it: both pieces meet there.
    border = west_frame.to_lonlat(np.array([[xmax, 2.0]]))[0]
    west_piece = np.vstack([west_frame.to_lonlat(np.array([[xmax - 10, 2.0]])), [border]])
    east_piece = np.vstack([[border], east_frame.to_lonlat(np.array([[east_frame.bounds_m[0] + 10, 2.0]]))])
    paths = {}
    for frame in ("region", "tile"):
        paths[frame] = tmp_path / f"{frame}.rrd"
        with RerunMapLogger(paths[frame], frame=frame) as logger:
            for tile, piece in ((TILE, west_piece), (east, east_piece)):
                divider = MapElement(ElementClass.LANE_DIVIDER, piece, 0.8, "e")
                logger.log_update(update(tile, 1, (divider,)), T0)

    region = read_rrd(paths["region"])
    w_end = region[map_entity(TILE, "lane_divider")][0].columns[STRIPS][0][-1]
    e_start = region[map_entity(east, "lane_divider")][0].columns[STRIPS][0][0]
    np.testing.assert_allclose(w_end, e_start, atol=2e-3)  # float32 at a few km: mm
    # Outlines abut: the east tile starts where the west tile ends; all in the region's quadrant.
    w_box, e_box = (region[outline_entity(t)][0].columns for t in (TILE, east))
    w_min_x = w_box["Boxes2D:centers"][0][0] - w_box["Boxes2D:half_sizes"][0][0]
    w_max_x = w_box["Boxes2D:centers"][0][0] + w_box["Boxes2D:half_sizes"][0][0]
    e_min_x = e_box["Boxes2D:centers"][0][0] - e_box["Boxes2D:half_sizes"][0][0]
    assert e_min_x == pytest.approx(w_max_x, abs=2e-3)
    assert w_min_x > 0 and w_box["Boxes2D:centers"][0][1] > 0

    local = read_rrd(paths["tile"])
    w_end_t = local[map_entity(TILE, "lane_divider")][0].columns[STRIPS][0][-1]
    e_start_t = local[map_entity(east, "lane_divider")][0].columns[STRIPS][0][0]
    assert w_end_t[0] == pytest.approx(xmax, abs=1e-3)
    assert e_start_t[0] == pytest.approx(east_frame.bounds_m[0], abs=1e-3)


def test_loggers_coexist_and_close(tmp_path: Path) -> None:
    other = east_of(TILE)
    a, b = RerunMapLogger(tmp_path / "a.rrd"), RerunMapLogger(tmp_path / "b.rrd")
    a.log_update(update(TILE, 1, ()), T0)
    b.log_update(update(other, 1, ()), T0)
    a.close()
    a.close()  # idempotent
    b.close()
    assert {e.split("/")[2] for e in read_rrd(tmp_path / "a.rrd")} == {TILE}
    assert {e.split("/")[2] for e in read_rrd(tmp_path / "b.rrd")} == {other}
    with pytest.raises(ValueError, match="closed"):
        a.log_update(update(TILE, 2, ()), T0)
    with pytest.raises(ValueError, match="frame"):
        RerunMapLogger(tmp_path / "c.rrd", frame="mercator")  # type: ignore[arg-type]


# --- a golden recording (real worker, real zenoh) ----------------------------------------------


@dataclass
class Expected:
    updates: dict[str, list[tuple[int, TileUpdate]]]
    diffs: dict[str, list[tuple[int, TileDiff]]]
    trips: dict[str, list[tuple[int, TripBatch]]]
    undecodable: int


def expected_from(path: Path) -> Expected:
    out = Expected(defaultdict(list), defaultdict(list), defaultdict(list), 0)
    for m in read_messages([path]):
        try:
            if m.kind == MessageKind.TILE_UPDATE and m.topic.endswith("/update"):
                u = codec.decode_tile_update(m.payload)
                out.updates[u.tile].append((m.log_time_ns, u))
            elif m.kind == MessageKind.TILE_DIFF:
                d = codec.decode_tile_diff(m.payload)
                out.diffs[d.tile].append((m.log_time_ns, d))
            elif m.kind == MessageKind.TRIP_BATCH:
                b = codec.decode_trip_batch(m.payload)
                out.trips[trip_entity(b.tile, b.vehicle_id, b.trip_id)].append((m.log_time_ns, b))
        except InvalidMessage:
            out.undecodable += 1
    return out


def test_golden_recording_round_trip(tmp_path: Path) -> None:
    want = expected_from(GOLDEN)
    assert want.updates and want.diffs and want.trips  # the recording has all three
    out = tmp_path / "golden.rrd"
    done = convert_to_rerun([GOLDEN], out)
    assert done.out == out
    assert done.updates == sum(map(len, want.updates.values()))
    assert done.diffs == sum(map(len, want.diffs.values()))
    assert done.trip_batches == sum(map(len, want.trips.values()))
    assert done.undecodable == want.undecodable
    rows = read_rrd(out)

    entities = set(rows)
    expected = {map_entity(t, c) for t in want.updates for c in ELEMENT_CLASSES}
    expected |= {outline_entity(t) for t in want.updates}
    expected |= {diff_entity(t, p) for t in want.diffs for p in ("added", "modified", "removed", "summary")}
    expected |= set(want.trips)
    assert entities == expected

    for tile, updates in want.updates.items():
        assert [r.log_time_ns for r in rows[outline_entity(tile)]] == [t for t, _ in updates]
        last = updates[-1][1]
        for cls in ELEMENT_CLASSES:
            entity_rows = rows[map_entity(tile, cls)]
            assert [r.version for r in entity_rows] == [u.version for _, u in updates]
            ids = [e.element_id for e in last.elements if e.cls is cls]
            assert len(entity_rows[-1].columns[STRIPS]) == len(ids), (tile, cls)
            assert entity_rows[-1].columns[IDS] == ids

    summaries = [r for t in want.diffs for r in rows[diff_entity(t, "summary")]]
    assert len(summaries) == done.diffs
    for tile, diffs in want.diffs.items():
        added = rows[diff_entity(tile, "added")]
        assert [len(r.columns[STRIPS]) for r in added] == [len(d.added) for _, d in diffs]
        modified = rows[diff_entity(tile, "modified")]
        assert [len(r.columns[STRIPS]) for r in modified] == [len(d.modified) for _, d in diffs]
        # Every diff follows its from_version's update here, so each removed element is drawn.
        removed = rows[diff_entity(tile, "removed")]
        assert [r.columns[IDS] for r in removed] == [list(d.removed) for _, d in diffs]

    for entity, batches in want.trips.items():
        assert [len(r.columns[STRIPS]) for r in rows[entity]] == [len(b.elements) for _, b in batches]
    assert sum(len(rows[e]) for e in want.trips) == done.trip_batches


def test_replay_command_writes_rrd(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli.rrd"
    assert main(["replay", str(GOLDEN), "--rerun", str(out), "--frame", "tile"]) == 0
    captured = capsys.readouterr()
    assert "messages/s" in captured.out and f"wrote {out}" in captured.out
    assert "msg/s" in captured.err  # the progress counter
    want = expected_from(GOLDEN)
    rows = read_rrd(out)
    assert sum(len(rows[e]) for e in want.trips) == sum(map(len, want.trips.values()))
    # Tile frame: every drawn map point lies near its own tile's origin.
    for tile in want.updates:
        for cls in ELEMENT_CLASSES:
            for strip in rows[map_entity(tile, cls)][-1].columns[STRIPS]:
                assert np.abs(np.array(strip)).max() < 60.0


def test_replay_rerun_is_its_own_mode(tmp_path: Path) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["replay", str(GOLDEN), "--rerun", str(tmp_path / "x.rrd"), "--report"])
    assert exc.value.code == 2


def test_replay_rerun_without_the_extra_says_what_to_install(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import sys

    for name in ("egcvmap_stream.replay.to_rerun", "egcvmap_stream.viewer.rerun_log"):
        monkeypatch.delitem(sys.modules, name, raising=False)
    monkeypatch.setitem(sys.modules, "rerun", None)  # as if rerun-sdk were not installed
    out = tmp_path / "none.rrd"
    assert main(["replay", str(GOLDEN), "--rerun", str(out)]) == 2
    assert "pip install 'egcvmap-stream[rerun]'" in capsys.readouterr().err
    assert not out.exists()
