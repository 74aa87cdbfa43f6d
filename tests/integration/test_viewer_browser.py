"""The live web map in a real browser: worker, router, vehicles, view server, headless chromium.

A tile worker on a loopback router fuses simulated trips; the view server replicates its
tiles with ``TileSubscriber`` and serves the page; chromium (Playwright) loads it. The
test reads what the page draws (``window.egcvmapView.state()``) and compares it with the
worker's published state, pushes more trips and waits for the new version on the page,
opens a tile's history and an older version, and checks a screenshot's pixels.
"""

from __future__ import annotations

import dataclasses
import http.client
import io
import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from egcvmap_stream import codec
from egcvmap_stream.datasets import write_scene
from egcvmap_stream.domain import ElementClass, MapElement, TileUpdate, Trip
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.keyexpr import state_key
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.services import ChildService
from egcvmap_stream.tiles import TileFrame
from egcvmap_stream.transport.queries import get_replies
from egcvmap_stream.vehicle import VehiclePublisher
from egcvmap_stream.viewer.browser import find_chromium, launch
from egcvmap_stream.viewer.live import LiveSource
from egcvmap_stream.viewer.model import ViewModel
from egcvmap_stream.viewer.server import ViewServer
from egcvmap_stream.viewer.truth import load_truth
from egcvmap_stream.worker.config import WorkerConfig
from egcvmap_stream.worker.service import TileWorker

from .conftest import fast_updater_config, row_of_tiles, synthetic_trip, wait_for

pytestmark = pytest.mark.integration

CHROMIUM = find_chromium()
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="no chromium at /usr/bin/chromium "
                                    "(CI installs Debian's chromium; or set EGCVMAP_CHROMIUM)")

#: The page's class colours (view.js), RGB.
CLASS_RGB = {"lane_divider": (31, 91, 216), "stop_line": (23, 160, 69), "crosswalk": (215, 25, 28)}


def road_trip(tiles: list[str], index: int, seed: int = 0) -> Trip:
    """The integration road (dividers, a crosswalk per tile) plus a stop line per tile."""
    trip = synthetic_trip(tiles, index, seed=seed)
    rng = np.random.default_rng([seed, index, 7])
    frame = TileFrame(tiles[0])
    stops = []
    for i in range(len(tiles)):
        x = 60.0 * i - 8.0 + rng.normal(0, 0.1)
        pts = np.array([[x, -5.5], [x, -0.5]]) + rng.normal(0, 0.03, (2, 2))
        stops.append(MapElement(ElementClass.STOP_LINE, frame.to_lonlat(pts)))
    return dataclasses.replace(trip, elements=(*trip.elements, *stops))


def road_truth(tiles: list[str]) -> list[MapElement]:
    """The road's ideal markings, tile-local metres of ``tiles[0]``."""
    length = 60.0 * len(tiles)
    x = np.array([-28.0, length - 32.0])
    out = [MapElement(ElementClass.LANE_DIVIDER, np.column_stack([x, [y, y]])) for y in (-3.5, 0.0, 3.5)]
    for i in range(len(tiles)):
        cx = 60.0 * i + 10.0
        out.append(MapElement(ElementClass.CROSSWALK, np.array([[cx - 2, -6.0], [cx + 2, -6.0],
                                                                 [cx + 2, 6.0], [cx - 2, 6.0]])))
        sx = 60.0 * i - 8.0
        out.append(MapElement(ElementClass.STOP_LINE, np.array([[sx, -5.5], [sx, -0.5]])))
    return out


def latest_state(session, tile: str) -> TileUpdate:
    result = get_replies(session, state_key(tile), timeout_s=5.0)
    updates = [codec.decode_tile_update(r.payload) for r in result.replies
               if r.kind == MessageKind.TILE_UPDATE]
    assert len(updates) == 1, (result.errors, len(result.replies))
    return updates[0]


def drawn_matches(page_state: dict, published: dict[str, TileUpdate]) -> None:
    for tile, update in published.items():
        drawn = page_state["tiles"][tile]
        assert drawn["version"] == update.version
        ids = sorted(str(e.element_id) for e in update.elements)
        assert sorted(e["id"] for e in drawn["elements"]) == ids
        assert Counter(e["class"] for e in drawn["elements"]) == Counter(e.cls.value for e in update.elements)
        assert drawn["trips"] == len(update.trip_ids)


def colour_pixels(png: bytes, masks: list[dict[str, float]]) -> dict[str, int]:
    """Pixels close in hue to each class colour (blended with the page's light background).

    ``masks``: page boxes (the legend, the header) left out, so only the map counts.
    """
    from PIL import Image

    image = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.int32)
    for box in masks:
        x0, y0 = int(box["x"]), int(box["y"])
        image[y0:y0 + int(box["height"]) + 2, x0:x0 + int(box["width"]) + 2] = 255
    r, g, b = image[..., 0], image[..., 1], image[..., 2]
    return {
        "lane_divider": int(((b > 150) & (b - r > 60) & (b - g > 40)).sum()),
        "stop_line": int(((g > 110) & (g - r > 50) & (g - b > 30)).sum()),
        "crosswalk": int(((r > 150) & (r - g > 80) & (r - b > 80) & (np.abs(g - b) < 40)).sum()),
        "distinct": len(np.unique(image.reshape(-1, 3), axis=0)),
    }


@needs_chromium
def test_page_draws_the_workers_tiles_and_follows_new_versions(client_session, tmp_path: Path) -> None:
    from playwright.sync_api import sync_playwright

    tiles = row_of_tiles(2)
    truth_dir = tmp_path / "truth"
    local = road_truth(tiles)
    # One scene named by the first tile, in its local metres, as `egcvmap simulate` writes scenes.
    write_scene(truth_dir, tiles[0], [local], local)
    config = WorkerConfig(worker_id="view-w1", metrics_interval_s=0.0)
    sent: list[str] = []
    with TileWorker(client_session(), config, fast_updater_config(), ClassicalFuser()) as worker, \
            VehiclePublisher(client_session()) as vehicle:

        def send(indices: range) -> None:
            for i in indices:
                trip = road_trip(tiles, i)
                vehicle.publish_trip(trip)
                sent.append(trip.trip_id)

        def settled() -> bool:
            return all((worker.loop.history.latest_version(t) or 0) > 0 for t in tiles) and all(
                set(sent[-2:]) <= set(latest_state(checker, t).trip_ids) for t in tiles)

        checker = client_session()
        send(range(6))
        assert wait_for(settled, 30.0, interval_s=0.2)
        model = ViewModel(history=16)
        model.set_truth(load_truth(truth_dir))
        with LiveSource(client_session(), model, tiles=tiles) as _source, \
                ViewServer(model, port=0) as server, sync_playwright() as playwright:
            browser = launch(playwright, CHROMIUM)
            try:
                page = browser.new_page(viewport={"width": 1100, "height": 700})
                errors: list[str] = []
                page.on("pageerror", lambda exc: errors.append(str(exc)))
                page.goto(server.url)
                published = {t: latest_state(checker, t) for t in tiles}
                page.wait_for_function(
                    "want => { const s = window.egcvmapView && window.egcvmapView.state();"
                    " return s && s.firstDrawAt !== null && Object.entries(want).every("
                    "([t, v]) => s.tiles[t] && s.tiles[t].version >= v); }",
                    arg={t: u.version for t, u in published.items()}, timeout=15_000)
                published = {t: latest_state(checker, t) for t in tiles}
                page.wait_for_function("want => Object.entries(want).every(([t, v]) =>"
                                       " window.egcvmapView.state().tiles[t].version === v)",
                                       arg={t: u.version for t, u in published.items()}, timeout=10_000)
                drawn_matches(page.evaluate("window.egcvmapView.state()"), published)
                assert page.evaluate("window.egcvmapView.state().connected")

                # More trips: a new version reaches the page within seconds.
                before = {t: u.version for t, u in published.items()}
                send(range(6, 12))
                assert wait_for(lambda: all(latest_state(checker, t).version > before[t] for t in tiles)
                                and settled(), 30.0, interval_s=0.2)
                published = {t: latest_state(checker, t) for t in tiles}
                page.wait_for_function("want => Object.entries(want).every(([t, v]) =>"
                                       " window.egcvmapView.state().tiles[t].version === v)",
                                       arg={t: u.version for t, u in published.items()}, timeout=20_000)
                state = page.evaluate("window.egcvmapView.state()")
                drawn_matches(state, published)
                versions = page.evaluate("window.egcvmapView.changes()")
                drawn_versions = {(c["tile"], c["version"]) for c in versions}
                assert drawn_versions >= {(t, u.version) for t, u in published.items()}
                changed = {e["changed_in"] for e in state["tiles"][tiles[0]]["elements"]}
                assert changed and max(changed) <= published[tiles[0]].version

                # Hover an element: the tooltip names it.
                element = next(e for e in published[tiles[0]].elements if e.cls is ElementClass.LANE_DIVIDER)
                middle = element.points[len(element.points) // 2: len(element.points) // 2 + 1]
                x, y = model.frame.project(middle)[0]  # type: ignore[union-attr]
                px, py = page.evaluate("([x, y]) => window.egcvmapView.screenOf(x, y)", [float(x), float(y)])
                page.mouse.move(px, py)
                page.wait_for_selector("#tip:not([hidden])", timeout=20_000)
                assert page.inner_text("#tip").count(str(element.element_id)) == 1

                # Click the tile: its history lists the versions; click an older one to show it.
                outline = model.tiles()[tiles[1]]["outline"]
                cx, cy = (outline[0] + outline[2]) / 2, outline[1] + 1.0
                px, py = page.evaluate("([x, y]) => window.egcvmapView.screenOf(x, y)", [cx, cy])
                page.mouse.click(px, py)
                newest = published[tiles[1]].version
                page.wait_for_function(f"window.egcvmapView.historyRows()[0] === {newest}", timeout=20_000)
                rows = page.evaluate("window.egcvmapView.historyRows()")
                assert rows == sorted(rows, reverse=True) and len(rows) >= 2
                page.click(f"#history tr[data-version='{rows[1]}']")
                page.wait_for_function(f"(window.egcvmapView.state().pinned || {{}}).version === {rows[1]}",
                                       timeout=20_000)
                page.click("#unpin")
                assert page.evaluate("window.egcvmapView.state().pinned") is None
                page.click("#panel-close")

                # Ground truth overlay, then a screenshot a person would recognise.
                page.check("#truth-toggle")
                page.wait_for_function("window.egcvmapView.state().truth.count > 0", timeout=20_000)
                page.mouse.move(5, 650)
                page.wait_for_function("window.egcvmapView.state().flashes === 0", timeout=10_000)
                png = page.screenshot()
                (tmp_path / "viewer.png").write_bytes(png)
                overlays = [page.locator(sel).bounding_box() for sel in ("#legend", "#bar", "#scale")]
                pixels = colour_pixels(png, [box for box in overlays if box is not None])
                assert pixels["distinct"] > 50, pixels
                assert all(pixels[c] > 40 for c in CLASS_RGB), pixels
                assert errors == []
            finally:
                browser.close()


def test_view_command_serves_a_live_worker(client_session, router_endpoint: str, tmp_path: Path) -> None:
    tiles = row_of_tiles(1)
    config = WorkerConfig(worker_id="view-w2", metrics_interval_s=0.0)
    with TileWorker(client_session(), config, fast_updater_config(), ClassicalFuser()) as worker, \
            VehiclePublisher(client_session()) as vehicle:
        for i in range(4):
            vehicle.publish_trip(road_trip(tiles, i, seed=2))
        assert wait_for(lambda: (worker.loop.history.latest_version(tiles[0]) or 0) > 0, 30.0)
        rrd = tmp_path / "view.rrd"
        view = ChildService(["view", "--connect", router_endpoint, "--port", "0", "--rerun", str(rrd)])
        try:
            url = view.wait_line(r"serving (http://\S+)", timeout_s=60.0).group(1)
            host, port = url.removeprefix("http://").rstrip("/").rsplit(":", 1)

            def tiles_served() -> dict:
                conn = http.client.HTTPConnection(host, int(port), timeout=5)
                try:
                    conn.request("GET", "/api/tiles")
                    return json.loads(conn.getresponse().read())["tiles"]
                finally:
                    conn.close()

            latest = worker.loop.history.latest_version(tiles[0])
            assert wait_for(lambda: tiles_served().get(tiles[0], {}).get("version", 0) >= (latest or 1), 30.0,
                            interval_s=0.2), tiles_served()
        finally:
            assert view.stop() == 0, view.lines[-10:]
        # Every change was also logged to the Rerun file.
        import rerun.chunk

        entities = {chunk.entity_path for chunk in rerun.chunk.RrdReader(rrd).stream()}
        assert f"/map/{tiles[0][:12]}/{tiles[0]}/outline" in entities, sorted(entities)[:20]


@needs_chromium
def test_pan_zoom_pinch_and_a_page_that_falls_behind_converges() -> None:
    from playwright.sync_api import sync_playwright

    from egcvmap_stream.viewer.synthetic import synthetic_update, tile_grid

    tiles = tile_grid(9)
    model = ViewModel(history=4, subscriber_capacity=2)
    for tile in tiles:
        model.apply_update(synthetic_update(tile, 20))
    with ViewServer(model, port=0) as server, sync_playwright() as playwright:
        browser = launch(playwright, CHROMIUM)
        try:
            page = browser.new_page(viewport={"width": 1000, "height": 700})
            page.goto(server.url)
            page.wait_for_function("window.egcvmapView && window.egcvmapView.state().firstDrawAt !== null",
                                   timeout=15_000)
            # A tile unchanged since the page loaded (known from the snapshot alone): its panel
            # counts the tile's elements.
            outline = model.tiles()[tiles[0]]["outline"]
            cx, cy = (outline[0] + outline[2]) / 2, outline[1] + 1.0
            px, py = page.evaluate("([x, y]) => window.egcvmapView.screenOf(x, y)", [cx, cy])
            page.mouse.click(px, py)
            page.wait_for_function("document.getElementById('panel-meta').textContent !== ''", timeout=20_000)
            assert page.inner_text("#panel-meta") == "v1 · 20 elements · 10 trips in window · synthetic"
            page.click("#panel-close")
            view = page.evaluate("window.egcvmapView.state().view")

            page.mouse.move(500, 350)
            page.mouse.wheel(0, -400)
            page.wait_for_function(f"window.egcvmapView.state().view.scale > {view['scale'] * 1.2}",
                                   timeout=20_000)
            zoomed = page.evaluate("window.egcvmapView.state().view")

            page.mouse.move(500, 350)
            page.mouse.down()
            page.mouse.move(600, 400, steps=5)
            page.mouse.up()
            panned = page.evaluate("window.egcvmapView.state().view")
            assert panned["cx"] == pytest.approx(zoomed["cx"] - 100 / zoomed["scale"], rel=1e-6, abs=0.5)
            assert panned["cy"] == pytest.approx(zoomed["cy"] + 50 / zoomed["scale"], rel=1e-6, abs=0.5)

            # Two touch pointers moving apart: the scale follows their distance.
            page.evaluate("""() => {
                const c = document.getElementById('map');
                const ev = (type, id, x) => c.dispatchEvent(new PointerEvent(type, {pointerId: id,
                    pointerType: 'touch', clientX: x, clientY: 350, bubbles: true, isPrimary: id === 1}));
                ev('pointerdown', 1, 460); ev('pointerdown', 2, 540);
                ev('pointermove', 1, 420); ev('pointermove', 2, 580);
                ev('pointerup', 1, 420); ev('pointerup', 2, 580);
            }""")
            pinched = page.evaluate("window.egcvmapView.state().view")
            assert pinched["scale"] == pytest.approx(panned["scale"] * 2, rel=1e-6)

            # A burst larger than the page's event queue: it catches up by snapshot if it must.
            for version in range(2, 5):
                for k, tile in enumerate(tiles):
                    model.apply_update(synthetic_update(tile, 18 + k % 5, version=version, seed=version))
            want = model.versions()
            assert set(want.values()) == {4}
            page.wait_for_function("want => Object.entries(want).every(([t, v]) =>"
                                   " window.egcvmapView.state().tiles[t].version === v)",
                                   arg=want, timeout=10_000)
            state = page.evaluate("window.egcvmapView.state()")
            for tile in tiles:
                latest = model.latest(tile)
                assert latest is not None
                drawn = sorted(e["id"] for e in state["tiles"][tile]["elements"])
                assert drawn == sorted(str(e.element_id) for e in latest.elements)
        finally:
            browser.close()


@pytest.mark.slow
def test_demo_feeds_the_view_its_planner_changes_and_ground_truth(tmp_path: Path) -> None:
    from egcvmap_stream.demo.run import DemoConfig, run_demo

    model = ViewModel()
    summary = run_demo(DemoConfig(out_dir=tmp_path / "demo", trips=16, rate_trips_per_s=8.0, vehicles=8),
                       view=model)
    tiles = summary["tiles"]
    assert isinstance(tiles, dict)
    final = {t: info["final_version"] for t, info in tiles.items() if info["final_version"] is not None}
    assert final
    versions = model.versions()
    assert {t: versions.get(t) for t in final} == final
    assert model.truth_json()["elements"]
