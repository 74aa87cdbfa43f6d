"""The embedded demo end to end, small: real router, worker processes, fleet, planner, files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from egcvmap_stream.cli import main
from egcvmap_stream.datasets import read_element_file
from egcvmap_stream.recording import read_metadata

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_small_demo_writes_everything_and_replays_identically(tmp_path: Path, capsys) -> None:
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--trips", "24", "--rate", "8", "--vehicles", "12"]) == 0
    err = capsys.readouterr().err.splitlines()
    # every step after the fleet says what it does; the settled figure is the summary's final one
    after = err[next(i for i, line in enumerate(err) if line.startswith("demo: settled")):]
    steps = [line.split(":")[1].split()[0] for line in after]
    assert [s for s in steps if s != "summary"] == ["settled", "merging", "fusing", "computing", "writing",
                                                    "drawing"], after
    assert steps[4:12] == ["summary"] * 8  # mAP per version, tile by tile (9 tiles)
    settled = float(after[0].split("mAP fused")[1].split()[0])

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
    assert head["final_mAP_fused"] == pytest.approx(settled, abs=0.051)
    capsys.readouterr()
    assert main(["replay", str(out / "demo.mcap"), "--check"]) == 0

    # The ground truth the demo wrote scores every version in the report's mAP column.
    truth = read_element_file(out / "ground_truth.tsv")
    assert truth and all(e.points[:, 0].min() >= -180 and e.points[:, 0].max() <= 180 for e in truth)

    def report_rows(*extra: str) -> dict[str, list[list[str]]]:
        capsys.readouterr()
        assert main(["replay", str(out / "demo.mcap"), "--report", *extra]) == 0
        rows: dict[str, list[list[str]]] = {}
        for line in capsys.readouterr().out.splitlines():
            if line.startswith("tile "):
                tile = rows.setdefault(line.split()[1].rstrip(":"), [])
            elif line.split()[0].isdigit():
                tile.append(line.split())
        return rows

    plain, scored = report_rows(), report_rows("--ground-truth", str(out / "ground_truth.tsv"))
    assert plain.keys() == scored.keys()
    # tiles of the district hold ground truth: each version gets a score (tiles that only a
    # trip's context margin reached hold none, and stay unscored)
    for tile in summary["district"]["tiles"]:
        assert scored[tile] and len(scored[tile]) == len(plain[tile]), tile
        for with_truth, without in zip(scored[tile], plain[tile], strict=True):
            assert len(with_truth) == len(without) + 1 and 0.0 <= float(with_truth[-1]) <= 100.0
