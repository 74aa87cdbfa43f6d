"""``egcvmap view --rerun``: the change callback logs whole states after resyncs, diffs otherwise."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("rerun")

import rerun.chunk

from egcvmap_stream.commands.view import rerun_callback
from egcvmap_stream.planner import TileChange
from egcvmap_stream.updater.diff import diff_updates
from egcvmap_stream.viewer.rerun_log import RerunMapLogger
from egcvmap_stream.viewer.synthetic import ORIGIN_TILE, synthetic_update


def test_changes_become_updates_then_diffs_in_the_rrd(tmp_path: Path) -> None:
    tile, region = ORIGIN_TILE, ORIGIN_TILE[:12]
    v1 = synthetic_update(tile, 6, version=1)
    v2 = synthetic_update(tile, 7, version=2, seed=1)
    diff = diff_updates(v1, v2)
    logger = RerunMapLogger(tmp_path / "view.rrd")
    record = rerun_callback(logger)
    record(TileChange(tile, 1, 0, v1.elements, (), (), v1, resynced=True))
    record(TileChange(tile, 2, 1, diff.added, diff.removed, diff.modified, v2, resynced=False))
    logger.close()
    entities = {chunk.entity_path for chunk in rerun.chunk.RrdReader(tmp_path / "view.rrd").stream()}
    assert f"/map/{region}/{tile}/outline" in entities
    assert f"/diffs/{region}/{tile}/summary" in entities
