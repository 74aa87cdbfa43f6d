"""The embedded demo end to end, small: real router, worker processes, fleet, planner, files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from egcvmap_stream import codec
from egcvmap_stream.admission.step import AdmissionRules, Admitted, admit
from egcvmap_stream.cli import main
from egcvmap_stream.datasets import read_element_file
from egcvmap_stream.decision_records import FUSION_KIND, CompletionEvent, PollEvent, decode_event
from egcvmap_stream.demo.analysis import present_classes_map
from egcvmap_stream.demo.run import region_corner_centre
from egcvmap_stream.domain import MapElement, TileUpdate, TripBatch
from egcvmap_stream.evaluation import EvalConfig, evaluate
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.recording import read_messages, read_metadata
from egcvmap_stream.replay.recorder import RecordedRun
from egcvmap_stream.replay.runner import build_fuser
from egcvmap_stream.sim import DistrictConfig, simulate_district
from egcvmap_stream.tiles import TileFrame
from egcvmap_stream.updater.window import local_trips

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
    offline = summary["offline_fusion_of_final_windows"]
    assert head["offline_mAP_final_windows"] == offline["offline_mAP"]
    assert head["final_mAP_fused"] == offline["published_mAP"]
    assert head["final_minus_offline_mAP"] == pytest.approx(
        head["final_mAP_fused"] - head["offline_mAP_final_windows"], abs=0.011)
    best = head["best_snapshot_mAP_fused"]
    assert best["mAP"] == max(p["mAP_fused"] for p in summary["progress"])
    _check_offline_against_the_recording(out / "demo.mcap", summary)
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


def _check_offline_against_the_recording(recording: Path, summary: dict) -> None:
    """Each tile's offline figure again, from the workers' own record alone: the window of the
    fusion behind the tile's last version (its poll's trip keys), the trip payloads as the
    workers received them, and the fuser their metadata names."""
    run = RecordedRun.from_metadata(read_metadata([recording]))
    rules = AdmissionRules((), run.updater.window.margin_m)
    received: dict[tuple[str, str, str], TripBatch] = {}
    last_update: dict[str, TileUpdate] = {}
    polls: dict[tuple[str, int], PollEvent] = {}
    completions: dict[tuple[str, int], CompletionEvent] = {}
    for message in read_messages([recording]):
        if message.kind == MessageKind.TRIP_BATCH:
            admitted = admit(message.topic, message.payload, 0, rules)
            if isinstance(admitted, Admitted):
                b = admitted.batch
                received[(b.tile, b.vehicle_id, b.trip_id)] = b
        elif message.kind == MessageKind.TILE_UPDATE:
            update = codec.decode_tile_update(message.payload)
            last_update[update.tile] = update
        elif message.kind == FUSION_KIND:
            event = decode_event(message.payload)
            if isinstance(event, PollEvent) and event.request_id is not None:
                polls[(event.tile, event.request_id)] = event
            elif isinstance(event, CompletionEvent) and event.version is not None:
                completions[(event.tile, event.version)] = event
    config = summary["config"]  # the district again, as the demo made it
    lon, lat = region_corner_centre(config["centre_lon"], config["centre_lat"])
    district = simulate_district(config["seed"], DistrictConfig(
        centre_lon=lon, centre_lat=lat, tiles_x=config["tiles"][0], tiles_y=config["tiles"][1],
        n_trips=config["trips"], n_vehicles=config["vehicles"]))
    assert list(district.tiles) == summary["district"]["tiles"]
    final_ns = district.trips[-1].captured_at_ns
    fuser = build_fuser(run)
    for tile, row in summary["offline_fusion_of_final_windows"]["tiles"].items():
        update = last_update[tile]
        assert row["version"] == update.version
        poll = polls[(tile, completions[(tile, update.version)].request_id)]
        assert tuple(t for _, t in poll.trip_keys) == update.trip_ids
        assert row["window_trips"] == len(poll.trip_keys)
        frame = TileFrame(tile)
        trips = local_trips([received[(tile, v, t)] for v, t in poll.trip_keys], frame.frame)
        fused: list[MapElement] = list(fuser.fuse(trips, frame.extent(run.updater.window.margin_m)))
        assert row["offline_elements"] == len(fused), tile
        truth = list(district.ground_truth_tile(tile, final_ns))
        value = present_classes_map(evaluate([truth], [fused], EvalConfig(bounds_m=frame.bounds_m)))
        assert row["offline_mAP"] == pytest.approx(value, abs=0.005), tile
