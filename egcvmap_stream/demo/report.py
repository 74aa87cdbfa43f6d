"""The demo's outputs: merged recording, ``summary.json``, pictures and GeoJSON (edge: files)."""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from egcvmap_stream.demo.analysis import (
    DemoLog,
    area_map,
    churn,
    latencies_ms,
    percentile,
    tile_timelines,
    to_local,
    trips_to_reflect,
)
from egcvmap_stream.domain import MapElement, TileUpdate
from egcvmap_stream.sim.district import District

if TYPE_CHECKING:
    from egcvmap_stream.demo.run import DemoConfig

_METRICS_LINE = re.compile(r"^metrics (\S+) final: (.*)$")


def merge_recordings(sources: Sequence[Path], target: Path, region_sets: Sequence[Sequence[str]]) -> int:
    """Merge worker recordings into one file in log-time order; returns the message count.

    The workers share one configuration and serve disjoint regions, so the merge is the
    recording of one worker serving all of them: its metadata is the first worker's with
    the union of regions (the sources are listed in ``egcvmap.demo``).
    """
    from egcvmap_stream.recording import RecordingWriter, read_messages, read_metadata
    from egcvmap_stream.replay.recorder import WORKER, WorkerRecording

    metadata = {name: dict(values) for name, values in read_metadata([sources[0]]).items()}
    metadata[WORKER]["regions"] = json.dumps(sorted(r for regions in region_sets for r in regions))
    metadata[WORKER]["worker_id"] = "demo"
    metadata["egcvmap.demo"] = {"merged_from": json.dumps([p.name for p in sources]),
                                "regions_per_worker": json.dumps([list(r) for r in region_sets])}
    target.unlink(missing_ok=True)
    count = 0
    writer = RecordingWriter(target)
    with writer:
        for name, values in metadata.items():
            writer.add_metadata(name, values)
        recording = WorkerRecording(writer)
        for message in read_messages(list(sources)):
            recording.record(message.topic, message.kind, message.payload, message.log_time_ns,
                             message.publish_time_ns)
            count += 1
    return count


def _worker_metrics(worker_lines: Sequence[Sequence[str]]) -> dict[str, str]:
    found: dict[str, str] = {}
    for lines in worker_lines:
        for line in lines:
            if (m := _METRICS_LINE.match(line)) is not None:
                found[m.group(1)] = m.group(2)
    return found


def offline_of_final_windows(recording: Path, district: District, demo_log: DemoLog,
                             replicas: dict[str, TileUpdate]) -> dict[str, object]:
    """The final published maps against the offline fusion of each tile's final window
    (``demo.offline``), fused by the fuser the workers' recording names, with its weights."""
    from egcvmap_stream.demo.offline import compare_with_offline, final_windows, fuse_windows
    from egcvmap_stream.recording import read_metadata
    from egcvmap_stream.replay.recorder import RecordedRun, fuser_weights_hash
    from egcvmap_stream.replay.runner import build_fuser

    run = RecordedRun.from_metadata(read_metadata([recording]))
    fuser = build_fuser(run)
    if (found := fuser_weights_hash(fuser)) != run.weights_sha256:
        raise ValueError(f"{recording}: the workers ran weights {run.weights_sha256}, the fuser made from "
                         f"its metadata has {found}")
    scored = {t: replicas[t] for t in district.tiles if t in replicas}  # margin-only tiles score nothing
    windows = final_windows(demo_log.sent, scored, run.updater.window.margin_m)
    published = {t: to_local(t, u.elements) for t, u in replicas.items()}
    final_ns = district.trips[-1].captured_at_ns if district.trips else None
    return compare_with_offline(district, final_ns, published, fuse_windows(windows, fuser), windows)


def _best_snapshot(demo_log: DemoLog) -> dict[str, object] | None:
    """The progress snapshot with the highest area mAP of the planner's replicas (first of equals)."""
    if not demo_log.progress:
        return None
    trips, _, fused, _ = max(demo_log.progress, key=lambda p: p[2])
    return {"mAP": round(fused, 2), "trips": trips}


def build_summary(config: DemoConfig, district: District, demo_log: DemoLog,
                  replicas: dict[str, TileUpdate], elapsed_s: float,
                  worker_lines: Sequence[Sequence[str]], offline: dict[str, object],
                  say: Callable[[str], None] = lambda line: None) -> dict[str, object]:
    """The summary; ``offline``: ``offline_of_final_windows``' comparison."""
    change = district.change
    change_tiles = change.tiles if change else ()
    reflect = trips_to_reflect(district, demo_log)
    lat = latencies_ms(demo_log)
    churn_mean, churn_versions = churn(demo_log, config.window_trips, change_tiles)
    final_fused = {t: to_local(t, u.elements) for t, u in replicas.items()}
    final_single: dict[str, list[MapElement]] = {}
    for sent in demo_log.sent:
        final_single[sent.batch.tile] = to_local(sent.batch.tile, sent.batch.elements)
    final_ns = district.trips[-1].captured_at_ns if district.trips else None
    fused_map = area_map(district, final_ns, final_fused)
    single_map = area_map(district, final_ns, final_single)
    headline = {
        "tiles": len(district.tiles),
        "trips_sent": len({s.trip_index for s in demo_log.sent}),
        "batches_sent": len(demo_log.sent),
        "versions_published": len(demo_log.planner),
        "fuser": config.fuser,
        "workers": len(worker_lines),
        "final_mAP_fused": round(fused_map, 2),
        "final_mAP_single_trip": round(single_map, 2),
        "offline_mAP_final_windows": offline["offline_mAP"],
        "final_minus_offline_mAP": offline["published_minus_offline_mAP"],
        "best_snapshot_mAP_fused": _best_snapshot(demo_log),
        "map_change": change.description if change else None,
        "trips_to_reflect_change": reflect,
        "latency_ms_p50": round(percentile(lat, 50), 1),
        "latency_ms_p99": round(percentile(lat, 99), 1),
        "steady_state_diff_churn_pct": round(100 * churn_mean, 2) if np.isfinite(churn_mean) else None,
        "elapsed_s": round(elapsed_s, 1),
    }
    return {
        "headline": headline,
        "config": _config_dict(config),
        "district": {"seed": district.seed, "tiles": list(district.tiles),
                     "change": None if change is None else {
                         "kind": change.kind, "description": change.description,
                         "tiles": list(change.tiles), "at_ns": change.at_ns}},
        "progress": [{"trips": n, "sim_time_ns": t, "mAP_fused": round(f, 2), "mAP_single_trip": round(s, 2)}
                     for n, t, f, s in demo_log.progress],
        "latency_ms": {"p50": headline["latency_ms_p50"], "p99": headline["latency_ms_p99"],
                       "count": len(lat)},
        "diff_churn": {"steady_state_mean_pct": headline["steady_state_diff_churn_pct"],
                       "versions": churn_versions},
        "offline_fusion_of_final_windows": offline,
        "worker_metrics": _worker_metrics(worker_lines),
        "tiles": tile_timelines(district, demo_log,
                                lambda done, total: say(f"summary: mAP per version of {done}/{total} tiles")),
    }


def _config_dict(config: DemoConfig) -> dict[str, object]:
    from dataclasses import asdict

    return {k: str(v) if isinstance(v, Path) else v for k, v in asdict(config).items()}


#: The ground truth files the demo writes (WGS84 element files, ``replay --report --ground-truth``).
GROUND_TRUTH_FILE = "ground_truth.tsv"
GROUND_TRUTH_BEFORE_FILE = "ground_truth_before.tsv"


def write_ground_truth(district: District, out: Path) -> list[Path]:
    """The district's ground truth as the last trip saw it (after the map change), and with
    a change, as the first trip saw it too."""
    from egcvmap_stream.datasets import write_element_file

    final_ns = district.trips[-1].captured_at_ns if district.trips else None
    written = [out / GROUND_TRUTH_FILE]
    write_element_file(written[0], district.ground_truth_lonlat(final_ns))
    if district.change is not None and district.trips:
        written.append(out / GROUND_TRUTH_BEFORE_FILE)
        write_element_file(written[1], district.ground_truth_lonlat(district.trips[0].captured_at_ns))
    else:
        (out / GROUND_TRUTH_BEFORE_FILE).unlink(missing_ok=True)
    return written


def write_outputs(config: DemoConfig, district: District, demo_log: DemoLog,
                  replicas: dict[str, TileUpdate], out: Path, elapsed_s: float,
                  worker_lines: Sequence[Sequence[str]],
                  say: Callable[[str], None] = lambda line: None) -> dict[str, object]:
    """Write every output; ``say`` gets one line before each step (some take a while).

    ``out / "demo.mcap"`` is the merged recording already (it names the workers' fuser)."""
    from egcvmap_stream.datasets import tile_update_geojson, write_geojson
    from egcvmap_stream.demo.pictures import save_area_png, save_tile_pngs

    say(f"fusing the final windows of the {len(district.tiles)} tiles offline with the workers' fuser")
    try:
        offline = offline_of_final_windows(out / "demo.mcap", district, demo_log, replicas)
    except ValueError as exc:  # the run's other outputs are still worth writing
        say(f"no offline figures: {exc}")
        offline = {"error": str(exc), "offline_mAP": None, "published_minus_offline_mAP": None}
    say(f"computing the summary: mAP of {len(demo_log.planner)} versions and {len(demo_log.sent)} "
        "single-trip batches, latency, churn")
    summary = build_summary(config, district, demo_log, replicas, elapsed_s, worker_lines, offline, say)
    (out / "summary.json").write_text(json.dumps(summary, indent=1, sort_keys=False) + "\n", encoding="utf-8")
    write_ground_truth(district, out)
    say("writing map.geojson and map.png")
    features: list[object] = []
    for tile in sorted(replicas):
        collection = tile_update_geojson(replicas[tile])
        for feature in collection["features"]:
            feature["properties"]["tile"] = tile
            feature["properties"]["version"] = replicas[tile].version
            features.append(feature)
    write_geojson(out / "map.geojson", {"type": "FeatureCollection", "features": features,
                                        "properties": {"tiles": sorted(replicas)}})
    save_area_png(out / "map.png", district, replicas)
    say(f"drawing {len(district.tiles)} tile pictures into tiles/")
    save_tile_pngs(out / "tiles", district, demo_log, replicas)
    return summary
