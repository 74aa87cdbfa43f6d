"""The format of a worker's decision records: when it polled a tile, what fusion it started,
when the fusion came back and what became of it; and the state queries it answered.

A recording of a worker holds its inputs (trip payloads, each at the time the loop handed it
to the tile's updater) and its outputs (updates, diffs, error reports). These events add the
moments the loop chose itself, which depend on thread scheduling and fusion time, so that an
offline replay can drive the same updater calls at the same virtual times
(``egcvmap_stream.replay``); the worker writes them (``worker.decisions``), replay reads
them, and both take the format from here. They are JSON maps on
``egcvmap/v1/workers/<id>/fusion/<tile>`` (kind ``fusion_decision``) and
``egcvmap/v1/workers/<id>/queries`` (kind ``state_query``):

* ``{"event": "poll", "tile", "now_ns", "request": null | {"request_id", "trigger",
  "base_version", "requested_at_ns", "trip_keys": [[vehicle_id, trip_id], ...]}}``
* ``{"event": "fused" | "failed", "tile", "now_ns", "request_id", "version": int | null,
  "fusion_ms", "error": str | null}`` (``version``: the version it published, null when
  the result changed nothing)
* ``{"event": "state_query", "key", "parameters", "now_ns", "replies": [[kind, key], ...],
  "error": str | null}``
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Final

from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.keyexpr import PREFIX
from egcvmap_stream.updater.tile_updater import FusionRequest

FUSION_KIND: Final = "fusion_decision"
QUERY_KIND: Final = "state_query"
#: Kinds whose payload is a JSON event of this module (not a wire message).
EVENT_KINDS: Final = (FUSION_KIND, QUERY_KIND)
#: Bumped when the events' meaning changes; replay refuses recordings of another format.
DECISIONS_FORMAT: Final = "1"


def fusion_topic(worker_id: str, tile: str) -> str:
    return f"{PREFIX}/workers/{worker_id}/fusion/{tile}"


def queries_topic(worker_id: str) -> str:
    return f"{PREFIX}/workers/{worker_id}/queries"


def _encode(event: dict[str, Any]) -> bytes:
    return json.dumps(event, sort_keys=True, separators=(",", ":")).encode()


def poll_record(tile: str, now_ns: int, request: FusionRequest | None) -> bytes:
    """The event of a ``poll(now_ns)`` on ``tile``'s updater that returned ``request``."""
    body: dict[str, Any] | None = None
    if request is not None:
        body = {"request_id": request.request_id, "trigger": request.trigger,
                "base_version": request.base_version, "requested_at_ns": request.requested_at_ns,
                "trip_keys": [[k.vehicle_id, k.trip_id] for k in request.trip_keys]}
    return _encode({"event": "poll", "tile": tile, "now_ns": now_ns, "request": body})


def completion_record(tile: str, request_id: int, now_ns: int, version: int | None, error: str | None,
                      fusion_ms: float) -> bytes:
    """The event of a fusion result (``error`` None) or failure handed back to the updater at ``now_ns``."""
    return _encode({"event": "fused" if error is None else "failed", "tile": tile, "now_ns": now_ns,
                    "request_id": request_id, "version": version, "fusion_ms": round(fusion_ms, 3),
                    "error": error})


def state_query_record(key: str, parameters: str, now_ns: int, replies: Sequence[tuple[str, str]],
                       error: str | None = None) -> bytes:
    """The event of a state query on ``key`` answered with ``replies`` (``(kind, reply_key)``) or
    ``error``."""
    return _encode({"event": "state_query", "key": key, "parameters": parameters, "now_ns": now_ns,
                    "replies": [[kind, reply_key] for kind, reply_key in replies], "error": error})


@dataclass(frozen=True, slots=True)
class PollEvent:
    tile: str
    now_ns: int
    request_id: int | None
    trigger: str | None
    base_version: int | None
    trip_keys: tuple[tuple[str, str], ...]


@dataclass(frozen=True, slots=True)
class CompletionEvent:
    tile: str
    now_ns: int
    request_id: int
    version: int | None
    fusion_ms: float
    error: str | None

    @property
    def failed(self) -> bool:
        return self.error is not None


def decode_event(payload: bytes) -> PollEvent | CompletionEvent | dict[str, Any]:
    """A ``fusion_decision`` event as a typed value (a ``state_query`` event as its map)."""
    try:
        data = json.loads(payload)
        event = data["event"]
        if event == "poll":
            request = data["request"]
            if request is None:
                return PollEvent(str(data["tile"]), int(data["now_ns"]), None, None, None, ())
            keys = tuple((str(v), str(t)) for v, t in request["trip_keys"])
            return PollEvent(str(data["tile"]), int(data["now_ns"]), int(request["request_id"]),
                             str(request["trigger"]), int(request["base_version"]), keys)
        if event in ("fused", "failed"):
            version = data["version"]
            return CompletionEvent(str(data["tile"]), int(data["now_ns"]), int(data["request_id"]),
                                   None if version is None else int(version), float(data["fusion_ms"]),
                                   None if data["error"] is None else str(data["error"]))
        if event == "state_query":
            return dict(data)
    except (ValueError, KeyError, TypeError) as exc:
        raise InvalidMessage("event", f"not a worker decision event: {exc}") from None
    raise InvalidMessage("event", f"unknown worker decision event {event!r}")
