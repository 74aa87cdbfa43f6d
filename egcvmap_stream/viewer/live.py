"""Feeding the view from the live wire: ``TileSubscriber`` replicas, one per tile list or region.

With neither tiles nor regions given, regions are discovered: a state query over every
region at start, then a key-only subscription to every tile's diffs; each region seen
gets its own ``TileSubscriber`` (which does the late join, gap resync and hash checks).
Subscribers are started from this module's own thread, never from a zenoh callback.

``on_change`` (optional) is called after the model with each change, e.g. a recorder.
``min_score`` is every subscriber's (the changes it reports are through that cut).
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import zenoh

from egcvmap_stream.errors import EgcvmapError
from egcvmap_stream.keyexpr import REGION_ALL, KeyKind, parse_tile_from_key, region_key
from egcvmap_stream.planner import TileChange, TileSubscriber
from egcvmap_stream.tiles import in_shard, outermost_shards, region_of, validate_shard, validate_tile
from egcvmap_stream.transport.queries import get_replies
from egcvmap_stream.transport.subscribers import Received, subscribe
from egcvmap_stream.viewer.model import ViewModel

log = logging.getLogger(__name__)


class LiveSource:
    """Keeps ``model`` current from zenoh; ``with LiveSource(session, model, ...)``."""

    def __init__(self, session: zenoh.Session, model: ViewModel, tiles: Sequence[str] = (),
                 regions: Sequence[str] = (), on_change: Callable[[TileChange], None] | None = None,
                 query_timeout_s: float = 5.0, min_score: float = 0.0) -> None:
        self._session = session
        self._min_score = min_score
        self._model = model
        self._tiles = tuple(validate_tile(t, "--tile") for t in tiles)
        # a shard inside another one named is already replicated by that one's subscriber
        self._regions = outermost_shards([validate_shard(r, "--region") for r in regions])
        self._extra = on_change
        self._query_timeout_s = query_timeout_s
        self._lock = threading.Lock()
        self._subscribers: dict[str, TileSubscriber] = {}
        self._discovered: queue.Queue[str | None] = queue.Queue()
        self._discovery: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    @property
    def discovering(self) -> bool:
        return not (self._tiles or self._regions)

    def regions(self) -> list[str]:
        with self._lock:
            return sorted(self._subscribers)

    def on_change(self, change: TileChange) -> None:
        self._model.apply_change(change, time.time_ns())
        if self._extra is not None:
            self._extra(change)

    def start(self) -> LiveSource:
        if self._tiles:
            # Tiles inside a region (or shard) a --region also names are served by its subscriber.
            tiles = [t for t in self._tiles if not any(in_shard(t, r) for r in self._regions)]
            if tiles:
                self._add("tiles", TileSubscriber(self._session, tiles=tiles, on_change=self.on_change,
                                                  query_timeout_s=self._query_timeout_s,
                                                  min_score=self._min_score))
        for region in self._regions:
            self._add_region(region)
        if self.discovering:
            self._discovery = subscribe(self._session, region_key(REGION_ALL, KeyKind.DIFF),
                                        self._on_diff_key, time.time_ns)
            self._thread = threading.Thread(target=self._discover, name="view-discovery", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._discovery is not None:
            self._discovery.undeclare()
            self._discovery = None
        self._discovered.put(None)
        if self._thread is not None:
            self._thread.join(timeout=30.0)
        with self._lock:
            subscribers = list(self._subscribers.values())
            self._subscribers.clear()
        for subscriber in subscribers:
            subscriber.close()

    def __enter__(self) -> LiveSource:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _add(self, name: str, subscriber: TileSubscriber) -> None:
        with self._lock:
            if name in self._subscribers or self._stop.is_set():
                return
            self._subscribers[name] = subscriber
        subscriber.start()

    def _add_region(self, region: str) -> None:
        with self._lock:
            if region in self._subscribers:
                return
        log.info("view: replicating region %s", region)
        self._add(region, TileSubscriber(self._session, region=region, on_change=self.on_change,
                                         query_timeout_s=self._query_timeout_s, min_score=self._min_score))

    def _on_diff_key(self, received: Received) -> None:
        # zenoh thread: only enqueue the region.
        with contextlib.suppress(EgcvmapError):
            self._discovered.put(region_of(parse_tile_from_key(received.key, KeyKind.DIFF)))

    def _discover(self) -> None:
        result = get_replies(self._session, region_key(REGION_ALL, KeyKind.STATE), self._query_timeout_s)
        for message in result.replies:
            try:
                self._add_region(region_of(parse_tile_from_key(message.key, KeyKind.STATE)))
            except EgcvmapError:
                continue
        while not self._stop.is_set():
            region = self._discovered.get()
            if region is None:
                return
            self._add_region(region)
