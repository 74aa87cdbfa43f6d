"""The embedded demo: a live city block end to end on one machine (edge: zenoh, processes, files).

The demo starts a zenoh router on loopback and tile workers as separate processes
(each serving its own z12 regions, recording its own inputs, decisions and outputs), streams
a simulated fleet over a district of z19 tiles (mixed conditions, a real map change half
way), and replicates every tile in a planner. Afterwards it merges the workers' recordings
into one ``demo.mcap`` (tiles are disjoint between workers and configurations are equal, so
the merge replays as one worker serving every region), and writes the summary, pictures and
GeoJSON.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from egcvmap_stream.demo.analysis import DemoLog, PlannerEvent, SentBatch, area_map, to_local
from egcvmap_stream.domain import MapElement, TileUpdate
from egcvmap_stream.sim import DistrictConfig, simulate_district
from egcvmap_stream.sim.district import District
from egcvmap_stream.tiles import lonlat_to_tile_xy, region_of, tile_bounds_lonlat, tile_xy_to_quadkey

if TYPE_CHECKING:
    import zenoh

    from egcvmap_stream.viewer.model import ViewModel

log = logging.getLogger(__name__)

#: z19 tiles per z12 region along each axis.
_TILES_PER_REGION = 1 << (19 - 12)


@dataclass(frozen=True, slots=True)
class DemoConfig:
    out_dir: Path = Path("demo-out")
    tiles: tuple[int, int] = (3, 3)  # the district is W x H z19 tiles
    trips: int = 150
    vehicles: int = 40
    workers: int = 2
    fuser: str = "learned"  # the shipped Trip-Aware Transformer
    checkpoint: str | None = None  # the learned fuser's weights (None: the default shipped ones)
    seed: int = 7
    rate_trips_per_s: float = 2.5
    window_trips: int = 10
    debounce_ms: float = 300.0
    centre_lon: float = 121.47
    centre_lat: float = 31.23
    settle_timeout_s: float = 30.0


def region_corner_centre(lon: float, lat: float) -> tuple[float, float]:
    """A point in the z19 tile at the nearest z12 corner, so a district around it spans 4 regions."""
    x, y = lonlat_to_tile_xy(lon, lat)
    x = round(x / _TILES_PER_REGION) * _TILES_PER_REGION
    y = round(y / _TILES_PER_REGION) * _TILES_PER_REGION
    west, south, east, north = tile_bounds_lonlat(tile_xy_to_quadkey(x, y))
    return (west + east) / 2.0, (south + north) / 2.0


def assign_regions(tiles: tuple[str, ...], workers: int) -> list[list[str]]:
    regions = sorted({region_of(t) for t in tiles})
    workers = max(1, min(workers, len(regions)))
    return [regions[k::workers] for k in range(workers)]


class _Progress:
    """One line on stderr every ``period_s``: trips sent, versions, current accuracy."""

    def __init__(self, total: int, period_s: float = 2.0) -> None:
        self.total = total
        self.period_s = period_s
        self._last = 0.0

    def maybe(self, force: bool, line: Callable[[], str]) -> None:
        now = time.monotonic()
        if force or now - self._last >= self.period_s:
            self._last = now
            print(line(), file=sys.stderr, flush=True)


def run_demo(config: DemoConfig, view: ViewModel | None = None) -> dict[str, object]:
    """Run the demo; returns the summary (also written to ``summary.json``).

    ``view``: a live web map's model, fed the planner's changes and the district's ground
    truth as the fleet sees it (before the map change, then after; ``egcvmap demo --view``).
    """
    from egcvmap_stream.demo import report
    from egcvmap_stream.planner import TileChange, TileSubscriber
    from egcvmap_stream.services import ChildService, RouterProcess
    from egcvmap_stream.transport.session import SessionConfig, open_session

    out = config.out_dir
    started = time.monotonic()
    lon, lat = region_corner_centre(config.centre_lon, config.centre_lat)
    district = simulate_district(config.seed, DistrictConfig(
        centre_lon=lon, centre_lat=lat, tiles_x=config.tiles[0], tiles_y=config.tiles[1],
        n_trips=config.trips, n_vehicles=config.vehicles))
    (out / "recordings").mkdir(parents=True, exist_ok=True)  # only once the district is valid
    change_tiles = district.change.tiles if district.change else ()
    what = district.change.description if district.change else "none"
    print(f"demo: district of {len(district.tiles)} tiles, {len(district.trips)} trips from "
          f"{config.vehicles} vehicles; map change ({what}) in {', '.join(change_tiles) or '-'}",
          file=sys.stderr, flush=True)

    demo_log = DemoLog()
    lock = threading.Lock()
    replicas: dict[str, TileUpdate] = {}
    if view is not None:
        first_ns = district.trips[0].captured_at_ns if district.trips else None
        view.set_truth(district.ground_truth_lonlat(first_ns))

    def on_change(change: TileChange) -> None:
        if view is not None:
            view.apply_change(change)
        with lock:
            replicas[change.tile] = change.update
            demo_log.planner.append(PlannerEvent(
                time.time_ns(), change.tile, change.version, len(change.added), len(change.removed),
                len(change.modified), change.resynced, change.update))

    region_sets = assign_regions(district.tiles, config.workers)
    if len(region_sets) < config.workers:
        print(f"demo: the district touches {len(region_sets)} z12 region(s), so {len(region_sets)} "
              f"worker(s) serve it, not {config.workers}", file=sys.stderr, flush=True)
    workers: list[ChildService] = []
    worker_files: list[Path] = []
    with RouterProcess() as endpoint:  # not in this process: RouterProcess says why
        try:
            for k, regions in enumerate(region_sets):
                path = out / "recordings" / f"worker-{k}.mcap"
                path.unlink(missing_ok=True)
                worker_files.append(path)
                args = ["worker", "--connect", endpoint, "--worker-id", f"demo-{k}", "--fuser", config.fuser,
                        "--window-trips", str(config.window_trips), "--debounce-ms", str(config.debounce_ms),
                        "--record", str(path), "--metrics-interval", "30"]
                if config.checkpoint is not None:
                    args += ["--checkpoint", config.checkpoint]
                for region in regions:
                    args += ["--region", region]
                workers.append(ChildService(args))
            for k, worker in enumerate(workers):
                worker.wait_line(r"serving", timeout_s=120.0)
                print(f"demo: worker demo-{k} serving regions {', '.join(region_sets[k])}",
                      file=sys.stderr, flush=True)
            with open_session(SessionConfig.client([endpoint])) as session:
                planners = [TileSubscriber(session, region=r, on_change=on_change).start()
                            for regions in region_sets for r in regions]
                try:
                    _stream(config, district, session, demo_log, replicas, lock, view)
                    _settle(config, demo_log, replicas, lock)
                finally:
                    for planner in planners:
                        planner.close()
        finally:
            codes = [w.stop() for w in workers]
    if any(codes):
        log.warning("worker exit codes %s", codes)
    # the replicas are final now (planners closed): the summary's final figures are these
    final_ns = district.trips[-1].captured_at_ns if district.trips else None
    print(f"demo: settled  versions {len(demo_log.planner)}  mAP fused "
          f"{area_map(district, final_ns, {t: to_local(t, u.elements) for t, u in replicas.items()}):5.1f}  "
          f"(the summary's final_mAP_fused)", file=sys.stderr, flush=True)

    def say(line: str) -> None:
        print(f"demo: {line}", file=sys.stderr, flush=True)

    say("merging the workers' recordings into demo.mcap")
    report.merge_recordings(worker_files, out / "demo.mcap", region_sets)
    summary = report.write_outputs(config, district, demo_log, replicas, out,
                                   elapsed_s=time.monotonic() - started,
                                   worker_lines=[w.lines for w in workers], say=say)
    return summary


def _stream(config: DemoConfig, district: District, session: zenoh.Session, demo_log: DemoLog,
            replicas: dict[str, TileUpdate], lock: threading.Lock, view: ViewModel | None = None) -> None:
    from egcvmap_stream.vehicle import VehiclePublisher

    progress = _Progress(len(district.trips))
    latest_single: dict[str, list[MapElement]] = {}
    start = time.monotonic()
    changed_at = district.change.at_ns if district.change is not None else None
    with VehiclePublisher(session, match_timeout_s=5.0) as vehicle:
        for k, trip in enumerate(district.trips):
            delay = start + k / config.rate_trips_per_s - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            if view is not None and changed_at is not None and trip.captured_at_ns >= changed_at:
                view.set_truth(district.ground_truth_lonlat(trip.captured_at_ns))  # the change, from now on
                changed_at = None
            live = dataclasses.replace(trip, captured_at_ns=time.time_ns())
            for batch in vehicle.publish_trip(live):
                sent_ns = batch.sent_at_ns or time.time_ns()
                demo_log.sent.append(SentBatch(k, trip.captured_at_ns, sent_ns, batch))
                latest_single[batch.tile] = to_local(batch.tile, batch.elements)
            last = k + 1 == len(district.trips)

            def line(k: int = k, sim_ns: int = trip.captured_at_ns) -> str:
                with lock:
                    fused = {t: to_local(t, u.elements) for t, u in replicas.items()}
                    versions = len(demo_log.planner)
                fused_map = area_map(district, sim_ns, fused)
                single_map = area_map(district, sim_ns, latest_single)
                demo_log.progress.append((k + 1, sim_ns, fused_map, single_map))
                return (f"demo: trips {k + 1}/{len(district.trips)}  versions {versions}  "
                        f"mAP fused {fused_map:5.1f}  single-trip {single_map:5.1f}")

            progress.maybe(last, line)


def _settle(config: DemoConfig, demo_log: DemoLog, replicas: dict[str, TileUpdate],
            lock: threading.Lock) -> None:
    """Wait until every tile's replica holds the newest trip sent to it (or time runs out)."""
    newest: dict[str, str] = {}
    for sent in demo_log.sent:
        newest[sent.batch.tile] = sent.batch.trip_id
    deadline = time.monotonic() + config.settle_timeout_s
    while time.monotonic() < deadline:
        with lock:
            pending = [t for t, trip_id in newest.items()
                       if t not in replicas or trip_id not in replicas[t].trip_ids]
        if not pending:
            return
        time.sleep(0.1)
    log.warning("tiles still without their newest trip after %.0f s: %s", config.settle_timeout_s, pending)


def print_headline(summary: dict[str, object], out: Path) -> None:
    from egcvmap_stream.demo.analysis import REFLECT_TOLERANCE_M
    from egcvmap_stream.demo.report import GROUND_TRUTH_FILE

    head = summary["headline"]
    assert isinstance(head, dict)
    print(json.dumps(head, indent=1))
    reflect = head.get("trips_to_reflect_change") or {}
    if any(n is None for n in reflect.values()):
        print(f"trips_to_reflect_change null: no version of that tile showed the change (every added "
              f"element, none removed, within {REFLECT_TOLERANCE_M} m) by the end of the run")
    print(f"files: {out / 'demo.mcap'}  {out / 'summary.json'}  {out / 'map.png'}  {out / 'map.geojson'}  "
          f"{out / GROUND_TRUTH_FILE}  {out / 'tiles'}/")
