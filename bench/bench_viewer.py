"""Live web map figures in headless chromium (Playwright, the system chromium).

Sections (``--only NAME`` runs one):

* ``load``: synthetic tile states (N tiles x M elements each) injected into the view
  server's model; a fresh page is opened ``--loads`` times and the time from navigation
  start to the first draw with tiles in it is read from the page (``firstDrawAt``).
* ``frames``: the same states, fitted in a 1280 x 800 viewport; the page redraws on every
  animation frame for ``--frames`` frames: every tile rasterised again (a snapshot, a
  zoom that settled), the map layer recomposed from the tiles' cached images (a pan that
  stopped), one tile's square (what a diff costs), panning 2 px a frame (the map layer is
  moved and redrawn once the view is still), and the cached map layer with the overlays on
  top (a frame while diffs flash).
  Frame interval (between ``requestAnimationFrame`` callbacks; the canvas is rasterised in
  software, ``--disable-gpu``) and the draw call's own time, median and p95.
* ``live``: a router on loopback, a tile worker process (classical fuser), the view
  server replicating with ``TileSubscriber``, a simulated 3 x 3 district streamed trip by
  trip from this process.
  Per new version: from the worker creating it (``created_at_ns``, just before the put) to
  the view server's model, and to the page's redraw that shows it.

Run: ``.venv/bin/python bench/bench_viewer.py`` (about a minute on 2 busy cores).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time
from collections.abc import Sequence

from smoke import add_smoke_flag, parse_args

from egcvmap_stream.viewer.browser import find_chromium, launch
from egcvmap_stream.viewer.model import ViewModel
from egcvmap_stream.viewer.server import ViewServer
from egcvmap_stream.viewer.synthetic import synthetic_update, tile_grid

VIEWPORT = {"width": 1280, "height": 800}
FIRST_DRAWN = "window.egcvmapView && window.egcvmapView.state().firstDrawAt !== null"


def pct(values: Sequence[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def synthetic_model(tiles: int, elements: int) -> ViewModel:
    model = ViewModel(history=4)
    now = time.time_ns()
    for tile in tile_grid(tiles):
        model.apply_update(synthetic_update(tile, elements, created_at_ns=now))
    return model


def bench_synthetic(browser, cases: Sequence[tuple[int, int]], loads: int, frames: int,
                    sections: set[str]) -> None:
    for tiles, elements in cases:
        model = synthetic_model(tiles, elements)
        with ViewServer(model, port=0) as server:
            load_ms: list[float] = []
            n_loads = loads if "load" in sections else 1
            for _ in range(n_loads):
                page = browser.new_page(viewport=VIEWPORT)
                page.goto(server.url)
                page.wait_for_function(FIRST_DRAWN, timeout=60_000)
                load_ms.append(page.evaluate("egcvmapView.state().firstDrawAt - performance.timeOrigin"))
                if len(load_ms) < n_loads or "frames" not in sections:
                    page.close()
            label = f"{tiles:4d} tiles x {elements:3d} elements ({tiles * elements:6d})"
            if "load" in sections:
                print(f"load    {label}: page load to first tiles drawn median"
                      f" {statistics.median(load_ms):7.1f} ms  (min {min(load_ms):.1f},"
                      f" max {max(load_ms):.1f}, {loads} loads)", flush=True)
            if "frames" in sections:
                for mode, name in (("full", "whole map"), ("settled", "pan stopped"), ("diff", "one tile"),
                                   ("pan", "panning"), ("cached", "diffs flash")):
                    result = page.evaluate(f"window.egcvmapView.measureFrames({frames}, '{mode}')")
                    intervals, draws = result["intervals"], result["draws"]
                    print(f"frames  {label}, {name:11s}: frame interval median"
                          f" {statistics.median(intervals):6.1f} ms p95 {pct(intervals, 0.95):6.1f} ms;"
                          f" draw median {statistics.median(draws):6.1f} ms p95 {pct(draws, 0.95):6.1f} ms"
                          f" ({frames} frames)", flush=True)
                page.close()


def bench_live(browser, trips: int, rate: float) -> None:
    from egcvmap_stream import codec
    from egcvmap_stream.keyexpr import REGION_ALL, diffs_region_key
    from egcvmap_stream.services import ChildService
    from egcvmap_stream.sim import DistrictConfig, simulate_district
    from egcvmap_stream.transport.session import (
        ANY_LOOPBACK_PORT,
        SessionConfig,
        listen_port,
        loopback_endpoint,
        open_session,
    )
    from egcvmap_stream.transport.subscribers import Received, subscribe
    from egcvmap_stream.vehicle import VehiclePublisher
    from egcvmap_stream.viewer.live import LiveSource

    district = simulate_district(11, DistrictConfig(tiles_x=3, tiles_y=3, n_trips=trips, n_vehicles=20))
    model = ViewModel(history=16)
    server_ms: dict[tuple[str, int], float] = {}

    def on_event(event: dict) -> None:
        if event["type"] == "change":
            meta = event["meta"]
            delay_ns = meta["received_at_ns"] - meta["created_at_ns"]
            server_ms[(event["tile"], event["version"])] = delay_ns / 1e6

    model.add_listener(on_event)
    with open_session(SessionConfig.router(listen=[ANY_LOOPBACK_PORT])) as router:
        endpoint = loopback_endpoint(listen_port(router))
        worker = ChildService(["worker", "--connect", endpoint, "--worker-id", "bench-view",
                               "--fuser", "classical", "--window-trips", "10", "--debounce-ms", "50",
                               "--max-pending-trips", "1", "--metrics-interval", "0"])
        sessions: list = []
        try:
            worker.wait_line(r"serving", timeout_s=120.0)
            sessions = [open_session(SessionConfig.client([endpoint])) for _ in range(3)]
            # A bare subscriber on every diff: when each reaches this process off the wire.
            wire: list[Received] = []
            probe = subscribe(sessions[2], diffs_region_key(REGION_ALL), wire.append, time.time_ns)
            with LiveSource(sessions[0], model, tiles=district.tiles), \
                    ViewServer(model, port=0) as server, \
                    VehiclePublisher(sessions[1], match_timeout_s=5.0) as vehicle:
                page = browser.new_page(viewport=VIEWPORT)
                page.goto(server.url)
                page.wait_for_function("window.egcvmapView && window.egcvmapView.state().connected",
                                       timeout=30_000)
                start = time.monotonic()
                for k, trip in enumerate(district.trips):
                    delay = start + k / rate - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    vehicle.publish_trip(dataclasses.replace(trip, captured_at_ns=time.time_ns()))
                time.sleep(2.0)
                changes = page.evaluate("window.egcvmapView.changes()")
                page.close()
            probe.undeclare()
        finally:
            for session in reversed(sessions):
                session.close()
            worker.stop()
    arrived: dict[tuple[str, int], float] = {}
    for received in wire:
        diff = codec.decode_tile_diff(received.payload)
        arrived[(diff.tile, diff.to_version)] = (received.received_at_ns - diff.created_at_ns) / 1e6
    live = [c for c in changes if c["drawnMs"] is not None and c["created_at_ns"]]
    # The first version of each tile arrives with the page's snapshot or a state query: skip those.
    drawn = [c["drawnMs"] - c["created_at_ns"] / 1e6 for c in live if c["version"] > 1]
    to_server = [server_ms[(c["tile"], c["version"])] for c in live
                 if c["version"] > 1 and (c["tile"], c["version"]) in server_ms]
    on_wire = [arrived[(c["tile"], c["version"])] for c in live
               if c["version"] > 1 and (c["tile"], c["version"]) in arrived]
    in_page = [c["drawnMs"] - c["receivedMs"] for c in live if c["version"] > 1]
    if not drawn:
        print("live: no versions reached the page", flush=True)
        return
    print(f"live    {len(drawn)} versions over {len(district.tiles)} tiles, {trips} trips at {rate:g}/s,"
          " from the worker stamping a version:", flush=True)
    for name, values in (("diff off the wire (bare subscriber)", on_wire),
                         ("view server's model (TileSubscriber)", to_server),
                         ("page redrawn", drawn),
                         ("page only: event received -> redrawn", in_page)):
        print(f"live      {name:38s} median {statistics.median(values):6.1f} ms"
              f"  p95 {pct(values, 0.95):6.1f} ms  ({len(values)} versions)", flush=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=("load", "frames", "live"), action="append", default=None)
    parser.add_argument("--cases", default="9x100,100x100,400x100", metavar="NxM,...",
                        help="synthetic cases: N tiles x M elements per tile")
    parser.add_argument("--loads", type=int, default=5)
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--trips", type=int, default=60)
    parser.add_argument("--rate", type=float, default=4.0, metavar="TRIPS/S")
    add_smoke_flag(parser, cases="4x5", loads=1, frames=2, trips=3)
    args = parse_args(parser)
    sections = set(args.only or ("load", "frames", "live"))
    cases = [tuple(int(v) for v in c.split("x")) for c in args.cases.split(",") if c]
    chromium = find_chromium()
    if chromium is None:
        print("bench_viewer: no chromium (/usr/bin/chromium or $EGCVMAP_CHROMIUM)")
        return 2
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        browser = launch(playwright, chromium)
        print(f"chromium {browser.version} headless, viewport {VIEWPORT['width']}x{VIEWPORT['height']}",
              flush=True)
        try:
            if sections & {"load", "frames"}:
                bench_synthetic(browser, cases, args.loads, args.frames, sections)  # type: ignore[arg-type]
            if "live" in sections:
                bench_live(browser, args.trips, args.rate)
        finally:
            browser.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
