"""The view server's page, JSON endpoints and event stream over real HTTP on loopback."""

from __future__ import annotations

import http.client
import json
from collections.abc import Iterator

import pytest

from egcvmap_stream.viewer.model import ViewModel
from egcvmap_stream.viewer.server import ViewServer
from egcvmap_stream.viewer.synthetic import synthetic_update, tile_grid

TILES = tile_grid(4)


@pytest.fixture()
def server() -> Iterator[ViewServer]:
    model = ViewModel(history=8)
    for tile in TILES:
        model.apply_update(synthetic_update(tile, 10))
    with ViewServer(model, port=0, heartbeat_s=0.5) as srv:
        yield srv


def _get(server: ViewServer, path: str) -> tuple[int, str, bytes]:
    conn = http.client.HTTPConnection(server.host, server.port, timeout=10)
    try:
        conn.request("GET", path)
        response = conn.getresponse()
        return response.status, response.getheader("Content-Type") or "", response.read()
    finally:
        conn.close()


def _json(server: ViewServer, path: str, status: int = 200) -> dict:
    code, kind, body = _get(server, path)
    assert (code, kind) == (status, "application/json"), (path, code, body[:200])
    return json.loads(body)


def test_page_and_assets_are_served_from_the_package(server: ViewServer) -> None:
    code, kind, body = _get(server, "/")
    assert code == 200 and kind.startswith("text/html")
    page = body.decode()
    assert "/static/view.js" in page and "/static/view.css" in page
    assert "http://" not in page and "https://" not in page  # nothing from the internet
    code, kind, script = _get(server, "/static/view.js")
    assert code == 200 and kind.startswith("text/javascript") and b"EventSource('/events')" in script
    assert b"https://" not in script
    assert _get(server, "/static/view.css")[0] == 200
    assert _json(server, "/static/nope.js", 404)["error"]


def test_json_endpoints(server: ViewServer) -> None:
    tiles = _json(server, "/api/tiles")["tiles"]
    assert sorted(tiles) == sorted(TILES)
    assert all(t["version"] == 1 and t["elements"] == 10 and len(t["outline"]) == 4 for t in tiles.values())
    server.model.apply_update(synthetic_update(TILES[0], 12, version=2, seed=3))
    tile = _json(server, f"/api/tile/{TILES[0]}")
    assert tile["version"] == 2 and len(tile["elements"]) == 12
    assert {"id", "cls", "score", "support", "changed_in", "pts"} <= set(tile["elements"][0])
    history = _json(server, f"/api/tile/{TILES[0]}/history")
    assert [(v["version"], v["trips"], v["available"]) for v in history["versions"]] == [(2, 10, True),
                                                                                          (1, 10, True)]
    assert history["versions"][0]["diff_size"] > 0
    old = _json(server, f"/api/tile/{TILES[0]}/version/1")
    assert old["version"] == 1 and len(old["elements"]) == 10
    assert _json(server, f"/api/tile/{TILES[0]}/version/9", 404)["error"]
    assert _json(server, f"/api/tile/{'0' * 19}", 404)["error"]
    assert _json(server, "/api/tile/123", 404)["error"]
    assert _json(server, "/api/truth") == {"elements": []}
    snapshot = _json(server, "/api/snapshot")
    assert snapshot["type"] == "snapshot" and len(snapshot["origin"]) == 2
    assert _json(server, "/healthz") == {"ok": True, "tiles": 4}


def _events(response: http.client.HTTPResponse) -> Iterator[tuple[str, dict]]:
    kind = ""
    for raw in response:
        line = raw.decode().rstrip("\n")
        if line.startswith("event: "):
            kind = line[len("event: "):]
        elif line.startswith("data: "):
            yield kind, json.loads(line[len("data: "):])


def test_event_stream_starts_with_a_snapshot_then_sends_each_change(server: ViewServer) -> None:
    conn = http.client.HTTPConnection(server.host, server.port, timeout=10)
    try:
        conn.request("GET", "/events")
        response = conn.getresponse()
        assert response.status == 200
        assert response.getheader("Content-Type", "").startswith("text/event-stream")
        events = _events(response)
        kind, snapshot = next(events)
        assert kind == "snapshot" and sorted(snapshot["tiles"]) == sorted(TILES)
        assert server.model.subscriber_count == 1
        server.model.apply_update(synthetic_update(TILES[1], 11, version=2, seed=5))
        kind, change = next(events)
        assert kind == "change" and change["seq"] == snapshot["seq"] + 1
        assert change["tile"] == TILES[1] and change["version"] == 2
        assert len(change["added"]) + len(change["modified"]) > 0
        server.model.set_truth([])
        kind, truth = next(events)
        assert kind == "truth" and truth["count"] == 0
    finally:
        conn.close()


def test_closing_the_server_ends_event_streams() -> None:
    model = ViewModel()
    srv = ViewServer(model, port=0, heartbeat_s=0.2).start()
    conn = http.client.HTTPConnection(srv.host, srv.port, timeout=10)
    conn.request("GET", "/events")
    response = conn.getresponse()
    events = _events(response)
    assert next(events)[0] == "snapshot"
    srv.close()
    assert list(events) == []
    conn.close()
