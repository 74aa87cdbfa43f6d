"""The view's HTTP server (standard library ``ThreadingHTTPServer``): one page, JSON, events.

Routes (GET only):

* ``/`` the page; ``/static/<file>`` its script and style (shipped in the package);
* ``/events`` Server-Sent Events: ``snapshot`` first, then ``change`` (and ``truth``)
  events in ``seq`` order; a client that fell behind gets a fresh ``snapshot``;
* ``/api/tiles`` every tile's metadata; ``/api/snapshot`` what ``/events`` starts with;
* ``/api/tile/<qk>``, ``/api/tile/<qk>/history``, ``/api/tile/<qk>/version/<v>``;
* ``/api/truth`` the ground-truth overlay; ``/healthz``.

Each event-stream client holds one thread; streams end when the server closes.
"""

from __future__ import annotations

import json
import logging
import re
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any
from urllib.parse import urlsplit

from egcvmap_stream.viewer.model import CLOSED, RESYNC, ViewModel

log = logging.getLogger(__name__)

STATIC_FILES: dict[str, str] = {
    "index.html": "text/html; charset=utf-8",
    "view.js": "text/javascript; charset=utf-8",
    "view.css": "text/css; charset=utf-8",
}
_TILE_ROUTE = re.compile(r"/api/tile/([0-3]{19})(?:/(history)|/version/([0-9]{1,18}))?")


def static_bytes(name: str) -> bytes:
    return resources.files("egcvmap_stream.viewer").joinpath("static", name).read_bytes()


class ViewServer:
    """Serves ``model`` on ``host:port`` (port 0: a free one) from a background thread."""

    def __init__(self, model: ViewModel, host: str = "127.0.0.1", port: int = 8765,
                 heartbeat_s: float = 10.0) -> None:
        self.model = model
        self.heartbeat_s = heartbeat_s
        self._stop = threading.Event()
        self._static = {name: static_bytes(name) for name in STATIC_FILES}
        self._httpd = ThreadingHTTPServer((host, port), self._handler_class())
        self._httpd.daemon_threads = True
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="view-http", daemon=True)

    @property
    def port(self) -> int:
        return int(self._httpd.server_address[1])

    @property
    def host(self) -> str:
        return str(self._httpd.server_address[0])

    @property
    def url(self) -> str:
        host = self.host
        shown = f"[{host}]" if ":" in host else host
        return f"http://{shown}:{self.port}/"

    def start(self) -> ViewServer:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self.model.close()
        if self._thread.is_alive():
            self._httpd.shutdown()
            self._thread.join(timeout=10.0)
        self._httpd.server_close()

    def __enter__(self) -> ViewServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- request handling ----------------------------------------------------------------------

    def _handler_class(self) -> type[BaseHTTPRequestHandler]:
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"
            server_version = "egcvmap-view"

            def log_message(self, format: str, *args: Any) -> None:
                log.debug("%s %s", self.address_string(), format % args)

            def do_GET(self) -> None:
                server._route(self)

            def do_HEAD(self) -> None:
                self.send_error(HTTPStatus.METHOD_NOT_ALLOWED)

        return Handler

    def _route(self, request: BaseHTTPRequestHandler) -> None:
        path = urlsplit(request.path).path
        if path in ("/", "/index.html"):
            self._send(request, HTTPStatus.OK, self._static["index.html"], STATIC_FILES["index.html"])
            return
        if path.startswith("/static/"):
            name = path[len("/static/"):]
            if name in self._static:
                self._send(request, HTTPStatus.OK, self._static[name], STATIC_FILES[name])
            else:
                self._send_json(request, HTTPStatus.NOT_FOUND, {"error": f"no static file {name!r}"})
            return
        if path == "/favicon.ico":
            self._send(request, HTTPStatus.NO_CONTENT, b"", "image/x-icon")
            return
        if path == "/events":
            self._stream_events(request)
            return
        if path == "/healthz":
            self._send_json(request, HTTPStatus.OK, {"ok": True, "tiles": len(self.model.versions())})
            return
        if path == "/api/tiles":
            self._send_json(request, HTTPStatus.OK, {"tiles": self.model.tiles()})
            return
        if path == "/api/snapshot":
            self._send(request, HTTPStatus.OK, self.model.snapshot_text().encode("utf-8"), "application/json")
            return
        if path == "/api/truth":
            self._send_json(request, HTTPStatus.OK, self.model.truth_json())
            return
        match = _TILE_ROUTE.fullmatch(path)
        if match is None:
            self._send_json(request, HTTPStatus.NOT_FOUND, {"error": f"no route {path!r}"})
            return
        tile, history, version = match.groups()
        if history:
            body = self.model.history_json(tile)
        elif version is not None:
            body = self.model.version_json(tile, int(version))
        else:
            body = self.model.tile_json(tile)
        if body is None:
            what = f"version {version} of tile {tile}" if version is not None else f"tile {tile}"
            self._send_json(request, HTTPStatus.NOT_FOUND, {"error": f"{what} is not held"})
        else:
            self._send_json(request, HTTPStatus.OK, body)

    @staticmethod
    def _send(request: BaseHTTPRequestHandler, status: HTTPStatus, body: bytes, content_type: str) -> None:
        try:
            request.send_response(status)
            request.send_header("Content-Type", content_type)
            request.send_header("Content-Length", str(len(body)))
            request.send_header("Cache-Control", "no-store")
            request.end_headers()
            request.wfile.write(body)
        except (BrokenPipeError, ConnectionResetError):
            pass

    def _send_json(self, request: BaseHTTPRequestHandler, status: HTTPStatus, body: object) -> None:
        data = json.dumps(body, separators=(",", ":"), allow_nan=False).encode("utf-8")
        self._send(request, status, data, "application/json")

    def _stream_events(self, request: BaseHTTPRequestHandler) -> None:
        subscription, snapshot = self.model.subscribe()
        try:
            request.send_response(HTTPStatus.OK)
            request.send_header("Content-Type", "text/event-stream; charset=utf-8")
            request.send_header("Cache-Control", "no-store")
            request.send_header("X-Accel-Buffering", "no")
            request.end_headers()
            request.close_connection = True
            self._write_event(request, "snapshot", snapshot)
            while not self._stop.is_set():
                item = subscription.get(self.heartbeat_s)
                if item is None:
                    request.wfile.write(b": keep-alive\n\n")
                    request.wfile.flush()
                    continue
                kind, text = item
                if kind == CLOSED:
                    break
                if kind == RESYNC:
                    text, kind = self.model.snapshot_text(), "snapshot"
                self._write_event(request, kind, text)
        except (BrokenPipeError, ConnectionResetError, TimeoutError):
            pass
        finally:
            self.model.unsubscribe(subscription)

    @staticmethod
    def _write_event(request: BaseHTTPRequestHandler, kind: str, data: str) -> None:
        # The data is one line of JSON (json.dumps escapes newlines), as SSE needs.
        request.wfile.write(f"event: {kind}\ndata: {data}\n\n".encode())
        request.wfile.flush()
