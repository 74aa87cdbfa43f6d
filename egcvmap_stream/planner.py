"""The planner client: a local replica of tile maps, kept current from diffs.

``TileSubscriber(session, tiles=[...])`` or ``TileSubscriber(session, region="...")`` (a z12
region, or a finer shard: a quadkey prefix of up to 19 digits):

1. declares the diff subscriber first; its callback only enqueues (buffering);
2. fetches ``.../state`` of the tiles (or every tile of the region);
3. applies the buffered and later diffs with a higher version, in order.

A diff that does not continue the replica's version (a gap: diffs were missed) makes it
resync with ``.../state?since=<replica version>`` (the held diffs, or the full state).
A resync that does not reach the newest version a diff announced (its query timed out, or
found no worker yet) is tried again every ``retry_s``, so the last diffs of a burst are not
lost with no later diff to reveal the gap; a tile whose diffs were dropped (the inbox full,
or paused) is resynced once the subscriber takes diffs again.
Whenever a worker's liveliness token appears to the session (a worker started, or this
session reconnected to a router and heard the tokens again), every replicated tile is
resynced (``worker_appearances``): diffs published while the planner was cut off reveal no
gap if no later diff comes.
A live diff whose ``lease_epoch`` is below the highest one seen for its tile (in a diff
or a state reply) is dropped (``stale_epoch_diffs``): it comes from a worker that lost
the shard's lease to a standby and sent it before noticing (schemas/README.md, Lease
epochs). Publications without an epoch (workers without a lease) are applied as ever.
After each applied diff or received state it recomputes the content hash from the
elements (``content_hash_of_update``); on a mismatch it resyncs instead of showing the
state. So ``replica(tile)`` is always a version the worker published, exactly.

``on_change`` runs on the subscriber's own thread with each ``TileChange``.

The worker publishes every element its existence test accepts, with its score and support;
what score is good enough is the planner's choice: ``min_score`` (default 0, everything)
filters what ``elements(tile)`` returns and what a ``TileChange`` reports (an element whose
score falls below it is reported removed, one that rises to it added; a ``None`` score
counts as 1). ``replica(tile)`` stays the published version, unfiltered.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import zenoh

from egcvmap_stream import codec
from egcvmap_stream.clock import Clock, SystemClock
from egcvmap_stream.domain import MapElement, TileDiff, TileUpdate
from egcvmap_stream.errors import EgcvmapError
from egcvmap_stream.keyexpr import (
    WORKERS_ALL_KEY,
    KeyKind,
    diff_key,
    diffs_region_key,
    parse_tile_from_key,
    state_key,
    state_region_key,
)
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.tiles import validate_shard, validate_tile
from egcvmap_stream.transport.queries import get_replies, on_liveliness_appearing
from egcvmap_stream.transport.subscribers import BoundedInbox, Received, subscribe
from egcvmap_stream.updater.diff import apply_diff, diff_updates, empty_update
from egcvmap_stream.updater.hashing import content_hash_of_update

log = logging.getLogger(__name__)

RETRY_S = 1.0


@dataclass(frozen=True, slots=True)
class TileChange:
    """The replica of ``tile`` moved from ``previous_version`` to ``version``.

    ``added``/``modified`` carry the new elements (WGS84), ``removed`` the ids that left;
    ``resynced`` when it came from a state query rather than a live diff. ``update.fuser``
    and ``model_id`` are known once a full state was received (diffs do not carry them).
    """

    tile: str
    version: int
    previous_version: int
    added: tuple[MapElement, ...]
    removed: tuple[str, ...]
    modified: tuple[MapElement, ...]
    update: TileUpdate
    resynced: bool


class TileSubscriber:
    """Replicates tiles; ``with TileSubscriber(...) as planner: planner.replica(tile)``."""

    def __init__(
        self,
        session: zenoh.Session,
        tiles: Sequence[str] = (),
        region: str | None = None,
        on_change: Callable[[TileChange], None] | None = None,
        query_timeout_s: float = 5.0,
        inbox_capacity: int = 10_000,
        clock: Clock | None = None,
        retry_s: float = RETRY_S,
        min_score: float = 0.0,
    ) -> None:
        if bool(tiles) == (region is not None):
            raise ValueError("give either tiles or a region")
        if not 0.0 <= min_score <= 1.0:
            raise ValueError(f"min_score: {min_score!r} not in [0, 1]")
        self._min_score = min_score
        self._session = session
        self._tiles = tuple(validate_tile(t, "tiles[]") for t in tiles)
        self._region = validate_shard(region, "region") if region is not None else None
        self._on_change = on_change
        self._query_timeout_s = query_timeout_s
        self._clock = clock or SystemClock()
        self._inbox: BoundedInbox[Received, None] = BoundedInbox(inbox_capacity)
        self._replicas: dict[str, TileUpdate] = {}
        self._needs_resync: set[str] = set()
        self._retry_ns = int(retry_s * 1e9)
        self._announced: dict[str, int] = {}  # tile -> the newest version a diff named
        self._epochs: dict[str, int] = {}  # tile -> the highest lease epoch seen
        self._last_try_ns: dict[str, int] = {}
        self._dropped: set[str] = set()  # tiles whose diffs the zenoh thread dropped
        self._dropped_lock = threading.Lock()
        self._worker_appeared = threading.Event()
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._paused = threading.Event()
        self._thread = threading.Thread(target=self._run, name="tile-subscriber", daemon=True)
        self._subscribers: list[Any] = []
        self.applied_diffs = 0
        self.resyncs = 0
        self.missed_diffs = 0
        self.hash_mismatches = 0
        self.stale_epoch_diffs = 0
        self.worker_appearances = 0

    # -- lifecycle -----------------------------------------------------------------------------

    def start(self) -> TileSubscriber:
        keys = [diff_key(t) for t in self._tiles] if self._tiles else [diffs_region_key(str(self._region))]
        for key in keys:
            self._subscribers.append(subscribe(self._session, key, self._on_diff_sample, self._clock.now_ns))
        self._subscribers.append(on_liveliness_appearing(self._session, WORKERS_ALL_KEY,
                                                         lambda _key: self._worker_appeared.set()))
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._inbox.close()
        for subscriber in self._subscribers:
            subscriber.undeclare()
        self._subscribers.clear()
        if self._thread.is_alive():
            self._thread.join(timeout=30.0)

    def __enter__(self) -> TileSubscriber:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def pause(self) -> None:
        """Discard incoming diffs (counted in ``missed_diffs``) until ``resume``."""
        self._paused.set()

    def resume(self) -> None:
        self._paused.clear()

    # -- reading the replica (any thread) -------------------------------------------------------

    def replica(self, tile: str) -> TileUpdate | None:
        with self._cond:
            return self._replicas.get(tile)

    def elements(self, tile: str) -> tuple[MapElement, ...]:
        """The replica's elements with ``score >= min_score`` (WGS84); empty before any version."""
        current = self.replica(tile)
        return () if current is None else self._filtered(current).elements

    def versions(self) -> dict[str, int]:
        with self._cond:
            return {tile: u.version for tile, u in sorted(self._replicas.items())}

    def wait_until(self, predicate: Callable[[TileSubscriber], bool], timeout_s: float) -> bool:
        """Block until ``predicate(self)`` holds after some change, or ``timeout_s`` passed."""
        with self._cond:
            return self._cond.wait_for(lambda: predicate(self), timeout=timeout_s)

    def wait_version(self, tile: str, version: int, timeout_s: float) -> bool:
        return self.wait_until(lambda s: (s.versions().get(tile, -1) >= version), timeout_s)

    # -- zenoh thread ----------------------------------------------------------------------------

    def _on_diff_sample(self, received: Received) -> None:
        if self._paused.is_set() or not self._inbox.offer(received, wait_s=1.0):
            self.missed_diffs += 1
            try:
                tile = parse_tile_from_key(received.key, KeyKind.DIFF)
            except EgcvmapError:
                return
            with self._dropped_lock:
                self._dropped.add(tile)  # resynced once diffs are taken again

    # -- own thread ------------------------------------------------------------------------------

    def _run(self) -> None:
        self._initial_fetch()
        while not self._stop.is_set():
            _, items = self._inbox.drain(0.2)
            for received in items:
                self._handle_diff(received)
            if self._worker_appeared.is_set():
                self._worker_appeared.clear()  # tokens heard together resync once
                self.worker_appearances += 1
                self._resync_everything()
            self._schedule_retries()
            for tile in sorted(self._needs_resync):
                self._resync(tile)

    def _schedule_retries(self) -> None:
        """Tiles whose diffs were dropped, and tiles behind a version a diff announced
        (their last resync at least ``retry_s`` ago), are resynced."""
        if not self._paused.is_set():
            with self._dropped_lock:
                dropped, self._dropped = self._dropped, set()
            self._needs_resync |= dropped
        now = self._clock.now_ns()
        for tile, version in self._announced.items():
            current = self.replica(tile)
            if current is not None and current.version >= version:
                continue
            if now - self._last_try_ns.get(tile, now - self._retry_ns) >= self._retry_ns:
                self._needs_resync.add(tile)

    def _initial_fetch(self) -> None:
        if self._tiles:
            for tile in self._tiles:
                self._resync(tile, initial=True)
            return
        self._fetch_region()

    def _resync_everything(self) -> None:
        """Every tile of the subscription brought up to what its worker holds now."""
        if self._tiles:
            self._needs_resync.update(self._tiles)
            return
        self.resyncs += 1
        self._fetch_region()

    def _fetch_region(self) -> None:
        result = get_replies(self._session, state_region_key(str(self._region)), self._query_timeout_s)
        for message in result.replies:
            if message.kind == MessageKind.TILE_UPDATE:
                self._take_full_state(message.payload)

    def _handle_diff(self, received: Received) -> None:
        try:
            tile = parse_tile_from_key(received.key, KeyKind.DIFF)
            diff = codec.decode_tile_diff(received.payload)
        except EgcvmapError as exc:
            log.warning("ignoring a bad diff on %s: %s", received.key, exc)
            return
        if diff.tile != tile:
            log.warning("ignoring a diff for tile %s on %s", diff.tile, received.key)
            return
        if not self._current_epoch(tile, diff.lease_epoch):
            self.stale_epoch_diffs += 1
            log.warning("tile %s: ignoring diff %d->%d of lease epoch %d (epoch %d seen): from a worker "
                        "that lost the shard", tile, diff.from_version, diff.to_version, diff.lease_epoch,
                        self._epochs[tile])
            return
        self._announced[tile] = max(self._announced.get(tile, 0), diff.to_version)
        current = self.replica(tile)
        if current is None:
            # A tile seen for the first time: its full state carries what diffs do not
            # (fuser, model id); the diff from version 0 is the fallback.
            self._resync(tile, initial=True)
            current = self.replica(tile)
            if current is None and diff.from_version != 0:
                return
        base = current if current is not None else empty_update(tile)
        if diff.to_version <= base.version:
            return
        if diff.from_version != base.version:
            log.info("tile %s: gap (replica %d, diff %d->%d); resyncing", tile, base.version,
                     diff.from_version, diff.to_version)
            self._needs_resync.add(tile)
            return
        if self._apply(base, diff, resynced=False):
            self.applied_diffs += 1

    def _current_epoch(self, tile: str, epoch: int | None) -> bool:
        """False for an epoch below the highest seen for ``tile``; else remember it."""
        if epoch is None:
            return True
        if epoch < self._epochs.get(tile, 0):
            return False
        self._epochs[tile] = epoch
        return True

    def _apply(self, base: TileUpdate, diff: TileDiff, resynced: bool) -> bool:
        try:
            new = apply_diff(base, diff)
        except EgcvmapError as exc:
            log.warning("tile %s: diff %d->%d does not apply (%s); resyncing", base.tile,
                        diff.from_version, diff.to_version, exc)
            self._needs_resync.add(base.tile)
            return False
        if content_hash_of_update(new) != diff.content_hash:
            self.hash_mismatches += 1
            log.warning("tile %s: version %d content hash mismatch after the diff; resyncing",
                        base.tile, diff.to_version)
            self._needs_resync.add(base.tile)
            return False
        self._show(base, new, diff.added, diff.removed, diff.modified, resynced)
        return True

    def _resync(self, tile: str, initial: bool = False) -> None:
        self._needs_resync.discard(tile)
        self._last_try_ns[tile] = self._clock.now_ns()
        if not initial:
            self.resyncs += 1
        current = self.replica(tile)
        selector = state_key(tile) if current is None else f"{state_key(tile)}?since={current.version}"
        result = get_replies(self._session, selector, self._query_timeout_s)
        diffs: list[TileDiff] = []
        for message in result.replies:
            if message.kind == MessageKind.TILE_UPDATE:
                self._take_full_state(message.payload)
            elif message.kind == MessageKind.TILE_DIFF:
                try:
                    diffs.append(codec.decode_tile_diff(message.payload))
                except EgcvmapError as exc:
                    log.warning("tile %s: bad diff in a state reply: %s", tile, exc)
        for diff in sorted(diffs, key=lambda d: d.from_version):
            base = self.replica(tile) or empty_update(tile)
            if diff.to_version <= base.version or diff.from_version != base.version:
                continue
            if not self._apply(base, diff, resynced=True):
                # The held diffs do not lead to a state we can verify: take the full state.
                self._needs_resync.discard(tile)
                for message in get_replies(self._session, state_key(tile), self._query_timeout_s).replies:
                    if message.kind == MessageKind.TILE_UPDATE:
                        self._take_full_state(message.payload)
                break

    def _take_full_state(self, payload: bytes) -> None:
        try:
            update = codec.decode_tile_update(payload)
        except EgcvmapError as exc:
            log.warning("bad tile update in a state reply: %s", exc)
            return
        self._current_epoch(update.tile, update.lease_epoch)  # replies are not filtered, only noted
        if content_hash_of_update(update) != update.content_hash:
            self.hash_mismatches += 1
            log.error("tile %s: full state version %d fails its content hash; not shown",
                      update.tile, update.version)
            return
        base = self.replica(update.tile) or empty_update(update.tile)
        if update.version <= base.version:
            return
        change = diff_updates(base, update)
        self._show(base, update, change.added, change.removed, change.modified, resynced=True)

    def _show(self, base: TileUpdate, new: TileUpdate, added: tuple[MapElement, ...],
              removed: tuple[str, ...], modified: tuple[MapElement, ...], resynced: bool) -> None:
        with self._cond:
            self._replicas[new.tile] = new
            self._cond.notify_all()
        if self._on_change is not None:
            if self._min_score > 0.0:  # the change as the planner sees it, through its cut
                seen = diff_updates(self._filtered(base), self._filtered(new))
                added, removed, modified = seen.added, seen.removed, seen.modified
            change = TileChange(new.tile, new.version, base.version, added, removed, modified, new, resynced)
            try:
                self._on_change(change)
            except Exception:  # the replica must keep going whatever a callback does
                log.exception("on_change callback failed for tile %s version %d", new.tile, new.version)

    def _filtered(self, update: TileUpdate) -> TileUpdate:
        return scored_at_least(update, self._min_score)


def scored_at_least(update: TileUpdate, min_score: float) -> TileUpdate:
    """``update`` with only the elements scored at least ``min_score`` (a ``None`` score counts as 1;
    its hash stays the published one's, not theirs)."""
    if min_score <= 0.0:
        return update
    kept = tuple(e for e in update.elements if (1.0 if e.score is None else e.score) >= min_score)
    return replace(update, elements=kept)
