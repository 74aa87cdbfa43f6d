"""What the page shows, held server-side: tiles, their bounded history, ground truth, events.

``ViewModel`` is fed either by ``planner.TileChange`` values (live) or by whole
``TileUpdate`` values (synthetic states, replays). Per tile it keeps the latest state, the
version that last changed each element (tracked from the diffs it saw; elements of the
first state it saw count as changed in that version), and the last ``history`` versions
with trip counts, diff sizes and the states themselves, so the page can show any of them.

Every change becomes one JSON event with a sequence number; ``subscribe`` hands out a
bounded queue of serialised events plus a snapshot taken under the same lock, so a client
that applies the snapshot and then every event with a higher ``seq`` holds exactly the
model's state. A subscriber that falls too far behind gets a resync marker instead of an
unbounded queue: it then asks for a fresh snapshot.

``min_score`` is the viewer's cut, the planner's (``TileSubscriber(min_score=...)``): the
model holds and shows only the elements scored at least that (a ``None`` score counts as
1), so an element whose score falls below it leaves the view and one that rises to it
enters it; 0 shows everything published.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from egcvmap_stream.domain import MapElement, TileUpdate
from egcvmap_stream.planner import TileChange, scored_at_least
from egcvmap_stream.tiles import tile_of
from egcvmap_stream.updater.diff import diff_updates, empty_update
from egcvmap_stream.viewer.projection import ViewFrame

JsonDict = dict[str, Any]

#: Queue item telling an event-stream handler to send a fresh snapshot.
RESYNC = "__resync__"
#: Queue item telling an event-stream handler to end the stream.
CLOSED = "__closed__"


@dataclass(frozen=True, slots=True)
class VersionRecord:
    """One version of a tile as the view received it."""

    version: int
    previous_version: int
    created_at_ns: int
    received_at_ns: int
    trips: int
    added: int
    modified: int
    removed: int
    resynced: bool

    def to_json(self) -> JsonDict:
        return {
            "version": self.version, "previous_version": self.previous_version,
            "created_at_ns": self.created_at_ns, "received_at_ns": self.received_at_ns,
            "trips": self.trips, "added": self.added, "modified": self.modified,
            "removed": self.removed, "diff_size": self.added + self.modified + self.removed,
            "resynced": self.resynced,
        }


def element_json(element: MapElement, frame: ViewFrame, changed_in: int | None) -> JsonDict:
    """An element for the page: view-metre points rounded to the centimetre."""
    score = None if element.score is None else round(float(element.score), 4)
    return {
        "id": element.element_id,
        "cls": element.cls.value,
        "score": score,
        "support": element.support,
        "changed_in": changed_in,
        "pts": np.round(frame.project(element.points), 2).tolist(),
    }


class _Tile:
    __slots__ = ("changed_in", "elements_json", "first_previous", "first_version", "fragment", "history",
                 "outline", "received_at_ns", "states", "update")

    def __init__(self, update: TileUpdate, previous_version: int, outline: tuple[float, ...],
                 history: int) -> None:
        self.update = update
        self.first_version = update.version
        self.first_previous = previous_version
        self.outline = outline
        self.changed_in: dict[str, int] = {}
        self.elements_json: dict[str, JsonDict] = {}
        self.history: deque[VersionRecord] = deque(maxlen=history)
        self.states: OrderedDict[int, TileUpdate] = OrderedDict()
        self.received_at_ns = 0
        self.fragment: str | None = None  # the tile's snapshot JSON, until it changes


class Subscription:
    """A bounded queue of serialised events for one event-stream client."""

    def __init__(self, capacity: int) -> None:
        self._queue: queue.Queue[tuple[str, str]] = queue.Queue(maxsize=capacity)

    def offer(self, kind: str, text: str) -> None:
        try:
            self._queue.put_nowait((kind, text))
        except queue.Full:
            self._drain()
            self._queue.put_nowait((RESYNC, ""))

    def close(self) -> None:
        self._drain()
        self._queue.put_nowait((CLOSED, ""))

    def _drain(self) -> None:
        while True:
            try:
                self._queue.get_nowait()
            except queue.Empty:
                return

    def get(self, timeout_s: float) -> tuple[str, str] | None:
        """The next ``(kind, serialised event)``, or ``None`` after ``timeout_s`` without one."""
        try:
            return self._queue.get(timeout=timeout_s)
        except queue.Empty:
            return None


class ViewModel:
    """Thread-safe state of the view; ``history`` versions are kept per tile."""

    def __init__(self, history: int = 64, frame: ViewFrame | None = None,
                 clock_ns: Callable[[], int] = time.time_ns, subscriber_capacity: int = 2048,
                 min_score: float = 0.0) -> None:
        if history < 1:
            raise ValueError("history must be at least 1")
        if not 0.0 <= min_score <= 1.0:
            raise ValueError(f"min_score: {min_score!r} not in [0, 1]")
        self.history = history
        self.min_score = min_score
        self._frame = frame
        self._clock_ns = clock_ns
        self._capacity = subscriber_capacity
        self._lock = threading.RLock()
        self._tiles: dict[str, _Tile] = {}
        self._truth: list[JsonDict] = []
        self._truth_lonlat: tuple[MapElement, ...] = ()
        self._subscriptions: list[Subscription] = []
        self._seq = 0
        self._listeners: list[Callable[[JsonDict], None]] = []

    # -- frame ---------------------------------------------------------------------------------

    @property
    def frame(self) -> ViewFrame | None:
        with self._lock:
            return self._frame

    def _frame_for(self, tile: str) -> ViewFrame:
        if self._frame is None:
            self._frame = ViewFrame.at_tile(tile)
        return self._frame

    # -- feeding -------------------------------------------------------------------------------

    def apply_change(self, change: TileChange, received_at_ns: int | None = None) -> None:
        """Record a replica change from ``TileSubscriber`` (its ``on_change``)."""
        with self._lock:
            tile = self._tiles.get(change.tile)
            base = tile.update if tile is not None else None
            if base is not None and change.version <= base.version:
                return
            if self.min_score > 0.0:  # the change through the cut, against what the view holds
                shown = scored_at_least(change.update, self.min_score)
                diff = diff_updates(base or empty_update(change.tile), shown)
                old = base.element_by_id() if base is not None else {}
                self._record(shown, change.previous_version, diff.added, diff.modified,
                             [old[i] for i in diff.removed], change.resynced, received_at_ns)
                return
            removed = [base.element_by_id().get(i) for i in change.removed] if base is not None else []
            self._record(change.update, change.previous_version, change.added, change.modified,
                         [e for e in removed if e is not None], change.resynced, received_at_ns)

    def apply_update(self, update: TileUpdate, received_at_ns: int | None = None,
                     resynced: bool = True) -> None:
        """Record a whole state (synthetic or replayed); older or equal versions are ignored."""
        update = scored_at_least(update, self.min_score)
        with self._lock:
            tile = self._tiles.get(update.tile)
            if tile is None:
                diff = diff_updates(TileUpdate(update.tile, 0, None, 0, (), "", "", "", ()), update)
                self._record(update, 0, diff.added, diff.modified, [], resynced, received_at_ns)
                return
            if update.version <= tile.update.version:
                return
            diff = diff_updates(tile.update, update)
            old = tile.update.element_by_id()
            self._record(update, tile.update.version, diff.added, diff.modified,
                         [old[i] for i in diff.removed], resynced, received_at_ns)

    def _record(self, update: TileUpdate, previous_version: int, added: Sequence[MapElement],
                modified: Sequence[MapElement], removed: Sequence[MapElement], resynced: bool,
                received_at_ns: int | None) -> None:
        frame = self._frame_for(update.tile)
        tile = self._tiles.get(update.tile)
        if tile is None:
            tile = _Tile(update, previous_version, frame.tile_outline(update.tile), self.history)
            self._tiles[update.tile] = tile
        tile.update = update
        tile.fragment = None
        tile.received_at_ns = self._clock_ns() if received_at_ns is None else received_at_ns
        removed_ids = {e.element_id for e in removed}
        for element_id in removed_ids:
            tile.changed_in.pop(str(element_id), None)
            tile.elements_json.pop(str(element_id), None)
        changed: list[JsonDict] = []
        for element in (*added, *modified):
            element_id = str(element.element_id)
            tile.changed_in[element_id] = update.version
            tile.elements_json[element_id] = element_json(element, frame, update.version)
            changed.append(tile.elements_json[element_id])
        # A state reached by a resync may also have dropped or changed elements the
        # change did not list (the change lists them, but stay exact whatever it says).
        live_ids = {str(e.element_id) for e in update.elements}
        for element_id in [i for i in tile.elements_json if i not in live_ids]:
            del tile.elements_json[element_id]
            tile.changed_in.pop(element_id, None)
        for element in update.elements:
            element_id = str(element.element_id)
            if element_id not in tile.elements_json:
                tile.changed_in[element_id] = update.version
                tile.elements_json[element_id] = element_json(element, frame, update.version)
        record = VersionRecord(update.version, previous_version, update.created_at_ns,
                               tile.received_at_ns, len(update.trip_ids), len(added), len(modified),
                               len(removed), resynced)
        tile.history.append(record)
        tile.states[update.version] = update
        while len(tile.states) > self.history:
            tile.states.popitem(last=False)
        added_ids = {str(e.element_id) for e in added}
        self._publish({
            "type": "change",
            "tile": update.tile,
            "version": update.version,
            "previous_version": previous_version,
            "resynced": resynced,
            "meta": self._tile_meta(tile),
            "added": [e for e in changed if e["id"] in added_ids],
            "modified": [e for e in changed if e["id"] not in added_ids],
            "removed": [{**element_json(e, frame, None), "changed_in": update.version} for e in removed],
            "record": record.to_json(),
        })

    def set_truth(self, elements_lonlat: Sequence[MapElement]) -> None:
        """Ground truth to overlay (WGS84 elements); replaces any earlier truth."""
        with self._lock:
            self._truth_lonlat = tuple(elements_lonlat)
            if self._frame is None and self._truth_lonlat:
                centre = np.concatenate([e.points for e in self._truth_lonlat]).mean(axis=0)
                self._frame = ViewFrame.at_tile(tile_of(float(centre[0]), float(centre[1])))
            frame = self._frame
            self._truth = [] if frame is None else [
                {"cls": e.cls.value, "pts": np.round(frame.project(e.points), 2).tolist()}
                for e in self._truth_lonlat]
            self._publish({"type": "truth", "count": len(self._truth)})

    def add_listener(self, listener: Callable[[JsonDict], None]) -> None:
        """Call ``listener(event)`` under the model's lock after each event (tests, benches)."""
        with self._lock:
            self._listeners.append(listener)

    def _publish(self, event: JsonDict) -> None:
        self._seq += 1
        event["seq"] = self._seq
        text = json.dumps(event, separators=(",", ":"), allow_nan=False)
        for subscription in self._subscriptions:
            subscription.offer(str(event["type"]), text)
        for listener in self._listeners:
            listener(event)

    # -- reading -------------------------------------------------------------------------------

    def subscribe(self) -> tuple[Subscription, str]:
        """A new event queue and the serialised snapshot it continues from (taken atomically)."""
        with self._lock:
            subscription = Subscription(self._capacity)
            self._subscriptions.append(subscription)
            return subscription, self.snapshot_text()

    def unsubscribe(self, subscription: Subscription) -> None:
        with self._lock:
            if subscription in self._subscriptions:
                self._subscriptions.remove(subscription)

    def close(self) -> None:
        """End every event stream."""
        with self._lock:
            for subscription in self._subscriptions:
                subscription.close()
            self._subscriptions.clear()

    @property
    def subscriber_count(self) -> int:
        with self._lock:
            return len(self._subscriptions)

    def _tile_meta(self, tile: _Tile) -> JsonDict:
        update = tile.update
        return {
            "tile": update.tile, "version": update.version, "parent_version": update.parent_version,
            "created_at_ns": update.created_at_ns, "received_at_ns": tile.received_at_ns,
            "trips": len(update.trip_ids), "fuser": update.fuser, "model_id": update.model_id,
            "content_hash": update.content_hash, "outline": list(tile.outline),
            "first_version": tile.first_version, "first_previous": tile.first_previous,
            "elements": len(update.elements),
        }

    def snapshot(self) -> JsonDict:
        """Every tile with its elements, the frame's origin and the event sequence number."""
        with self._lock:
            return {
                **self.snapshot_head(),
                "tiles": {qk: {**self._tile_meta(t), "elements": list(t.elements_json.values())}
                          for qk, t in sorted(self._tiles.items())},
            }

    def snapshot_text(self) -> str:
        """``snapshot()`` serialised, from per-tile JSON kept until the tile changes.

        Serialising tens of thousands of elements takes a large part of a second; with the
        fragments cached, a page that connects pays only for the tiles changed since.
        """
        with self._lock:
            head = self.snapshot_head()
            parts = []
            for qk, tile in sorted(self._tiles.items()):
                if tile.fragment is None:
                    tile.fragment = json.dumps({**self._tile_meta(tile),
                                                "elements": list(tile.elements_json.values())},
                                               separators=(",", ":"), allow_nan=False)
                parts.append(f"{json.dumps(qk)}:{tile.fragment}")
            return json.dumps(head, separators=(",", ":"))[:-1] + ',"tiles":{' + ",".join(parts) + "}}"

    def snapshot_head(self) -> JsonDict:
        with self._lock:
            frame = self._frame
            return {
                "type": "snapshot",
                "seq": self._seq,
                "now_ns": self._clock_ns(),
                "origin": None if frame is None else [frame.lon0, frame.lat0],
                "history": self.history,
                "truth": len(self._truth),
            }

    def tiles(self) -> JsonDict:
        """Per tile its metadata, without elements."""
        with self._lock:
            return {qk: self._tile_meta(t) for qk, t in sorted(self._tiles.items())}

    def versions(self) -> dict[str, int]:
        with self._lock:
            return {qk: t.update.version for qk, t in sorted(self._tiles.items())}

    def latest(self, tile: str) -> TileUpdate | None:
        with self._lock:
            entry = self._tiles.get(tile)
            return None if entry is None else entry.update

    def tile_json(self, tile: str) -> JsonDict | None:
        with self._lock:
            entry = self._tiles.get(tile)
            if entry is None:
                return None
            return {**self._tile_meta(entry), "elements": list(entry.elements_json.values())}

    def history_json(self, tile: str) -> JsonDict | None:
        """The tile's versions, newest first, and which of them can be shown."""
        with self._lock:
            entry = self._tiles.get(tile)
            if entry is None:
                return None
            return {
                "tile": tile,
                "latest": entry.update.version,
                "versions": [{**r.to_json(), "available": r.version in entry.states}
                             for r in reversed(entry.history)],
            }

    def version_json(self, tile: str, version: int) -> JsonDict | None:
        """The tile as it was at ``version`` (``None`` when not held), same shape as ``tile_json``."""
        with self._lock:
            entry = self._tiles.get(tile)
            if entry is None or version not in entry.states:
                return None
            state = entry.states[version]
            frame = self._frame_for(tile)
            changed = self._changed_in_at(entry, version)
            return {
                "tile": tile, "version": version, "parent_version": state.parent_version,
                "created_at_ns": state.created_at_ns, "trips": len(state.trip_ids),
                "trip_ids": list(state.trip_ids), "fuser": state.fuser, "outline": list(entry.outline),
                "elements": [element_json(e, frame, changed.get(str(e.element_id)))
                             for e in state.elements],
            }

    @staticmethod
    def _changed_in_at(entry: _Tile, version: int) -> dict[str, int]:
        """The last change of each element up to ``version``, from the held states."""
        changed: dict[str, int] = {}
        previous: dict[str, MapElement] = {}
        for v, state in entry.states.items():
            if v > version:
                break
            current = state.element_by_id()
            for element_id, element in current.items():
                old = previous.get(element_id)
                if old is None or not old.same_as(element):
                    changed[element_id] = v
            previous = current
        return changed

    def truth_json(self) -> JsonDict:
        with self._lock:
            return {"elements": list(self._truth)}
