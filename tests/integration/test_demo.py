"""The embedded demo end to end, small: real router, worker processes, fleet, planner, files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from egcvmap_stream.cli import main
from egcvmap_stream.recording import read_metadata

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_small_demo_writes_everything_and_replays_identically(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--trips", "24", "--rate", "8", "--vehicles", "12"]) == 0

    summary = json.loads((out / "summary.json").read_text())
    head = summary["headline"]
    assert head["tiles"] == 9 and head["workers"] == 2 and head["trips_sent"] == 24
    assert head["versions_published"] > 0
    assert set(summary["tiles"]) == set(summary["district"]["tiles"])
    assert all(v["versions"] > 0 for v in summary["tiles"].values())
    assert summary["latency_ms"]["count"] > 0
    for name in ("map.png", "map.geojson", "demo.mcap"):
        assert (out / name).stat().st_size > 0, name
    assert len(list((out / "tiles").glob("*.png"))) == 9
    geojson = json.loads((out / "map.geojson").read_text())
    assert geojson["type"] == "FeatureCollection" and geojson["features"]

    metadata = read_metadata([out / "demo.mcap"])
    assert json.loads(metadata["egcvmap.worker"]["regions"]) == sorted(
        r for regions in json.loads(metadata["egcvmap.demo"]["regions_per_worker"]) for r in regions)
    assert main(["replay", str(out / "demo.mcap"), "--check"]) == 0
