"""The worker loop: one thread owns every tile's updater; zenoh threads only enqueue.

Flow per trip payload: zenoh callback -> ``offer`` (bounded inbox; overflow policy in
``transport.subscribers``) -> loop: ``admission.step.admit`` (key, served region, decoding, the
payload's tile, the cut to it, what the worker holds, rate limit; replay takes the same step),
then ``TileUpdater.on_batch``; every rejection is counted by reason, logged, and published as
an ``error_report`` on the tile's errors key.
When an updater's deadline comes, its ``FusionRequest`` goes to the fusion executor; the
result comes back through the inbox's control lane, ``on_fused`` makes the publication,
and the loop records it in the history (for the state queryable) and then puts the full
update and the diff.

No zenoh here: outputs go through an ``Outbox`` (the service's reliable publishers, or a
list in tests), recording and persistence through the ``hooks`` ports.
"""

from __future__ import annotations

import contextlib
import heapq
import logging
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, replace

from egcvmap_stream import codec
from egcvmap_stream.admission.step import AdmissionRules, Admitted, Refused, admit, into_window
from egcvmap_stream.clock import Clock, SystemClock
from egcvmap_stream.domain import ErrorReport, MapElement
from egcvmap_stream.errors import InvalidMessage, LeaseLost, StateError, StorageFull
from egcvmap_stream.fusion.base import Fuser
from egcvmap_stream.keyexpr import PREFIX, diff_key, errors_key, trips_key, update_key
from egcvmap_stream.limits import printable, wire_model_id
from egcvmap_stream.protocol import IngestStatus, MessageKind, Reason
from egcvmap_stream.ratelimit import RateLimiter
from egcvmap_stream.tiles import is_tile_key
from egcvmap_stream.transport.subscribers import BoundedInbox, Received
from egcvmap_stream.updater import UpdaterConfig
from egcvmap_stream.updater.tile_updater import FusionRequest, Publication, TileUpdater
from egcvmap_stream.worker.bounds import HeldTrips, Refusals
from egcvmap_stream.worker.config import WorkerConfig
from egcvmap_stream.worker.decisions import record_completion, record_poll
from egcvmap_stream.worker.duplicates import DuplicateDigest
from egcvmap_stream.worker.history import PublishedHistory
from egcvmap_stream.worker.hooks import NullRecorder, TileStateStore, WireRecorder
from egcvmap_stream.worker.ingest import IngestRequest, Verdict, accepted_verdict, refused_verdict
from egcvmap_stream.worker.metrics import WorkerMetrics
from egcvmap_stream.worker.outbox import Outbox, check_own_tile, worker_errors_key
from egcvmap_stream.worker.quarantine import fuse_or_quarantine

log = logging.getLogger(__name__)

#: Why a trip is refused while the state store's disk is full (``OVERLOADED``: transient).
STORAGE_FULL_DETAIL = "the worker's storage is full; the trip was not stored, send it again later"
#: Most trip payloads handled per loop turn, so fusion results are not starved.
_BATCH = 256
#: Trip payloads handled per commit within a turn; between two such chunks the loop takes
#: the acknowledged batches that came meanwhile, so one waits for a chunk, not a turn.
_CHUNK = 32


@dataclass(frozen=True, slots=True)
class _FusionDone:
    tile: str
    request: FusionRequest
    elements_m: list[MapElement] | None
    error: str | None
    fusion_ms: float
    quarantined: tuple[int, ...] = ()  # window indices of the trips left out of the fusion


class WorkerLoop:
    """Owns the tile updaters of one worker; drive it with ``run(stop)`` or ``step``.

    ``fusion_threads == 0`` in the config's stead: pass ``inline_fusion=True`` to fuse on
    the loop thread (deterministic order, for tests and benchmarks of the core).
    """

    def __init__(
        self,
        config: WorkerConfig,
        updater_config: UpdaterConfig,
        fuser: Fuser,
        outbox: Outbox,
        clock: Clock | None = None,
        recorder: WireRecorder | None = None,
        store: TileStateStore | None = None,
        metrics: WorkerMetrics | None = None,
        history: PublishedHistory | None = None,
        inline_fusion: bool = False,
        rate_limiter: RateLimiter | None = None,
        lease_epoch: Callable[[str], int | None] | None = None,
    ) -> None:
        """``lease_epoch``: a tile's shard lease epoch, stamped on its updates and diffs."""
        self.config = config
        self.updater_config = updater_config
        self.fuser = fuser
        self.metrics = metrics or WorkerMetrics()
        self.history = history or PublishedHistory(config.history_diffs, config.max_history_bytes)
        self.inbox: BoundedInbox[Received, _FusionDone] = BoundedInbox(
            config.queue_capacity, config.queue_max_bytes, config.ingest_queue_capacity,
            config.ingest_queue_max_bytes)
        self._outbox = outbox
        self._clock = clock or SystemClock()
        self._recorder = recorder or NullRecorder()
        self._store = store
        self._rate_limiter = rate_limiter
        self._rules = AdmissionRules(config.regions, updater_config.window.margin_m)
        self._lease_epoch = lease_epoch
        self._acks: list[tuple[IngestRequest, Verdict]] = []
        self._executor = None if inline_fusion else ThreadPoolExecutor(
            config.fusion_threads, thread_name_prefix=f"fusion-{config.worker_id}")
        self._updaters: dict[str, TileUpdater] = {}
        self._heap: list[tuple[int, str]] = []
        self._scheduled: dict[str, int] = {}
        self._fusing: set[str] = set()
        self._failed: set[str] = set()  # tiles whose last fusion failed
        self._dirty: set[str] = set()  # tiles with accepted trips not yet handed to a fusion
        self._stale_fusions: set[str] = set()  # fusing tiles whose updater was dropped
        self._storage_full = False
        self._pending_since: dict[str, dict[tuple[str, str], int]] = {}
        self._refused = Refusals(config.max_refusal_reports)
        self._held = HeldTrips(config)
        self._last_metrics_log = time.monotonic()
        self._duplicates = DuplicateDigest()
        self.model_id = wire_model_id(fuser.model_id)
        if self.model_id != fuser.model_id:
            log.info("fuser model id %r published as %r", fuser.model_id, self.model_id)

    # -- producers (any thread) ------------------------------------------------------------

    def offer(self, received: Received) -> bool:
        """Hand a trip payload to the loop (from zenoh's callback thread); never raises or waits."""
        self.metrics.count("received")
        # Each tile key gets its fair share of the inbox; acknowledged batches their own lane.
        if self.inbox.offer(received, len(received.payload), key=received.key,
                            priority=isinstance(received, IngestRequest)):
            return True
        self.metrics.reject(Reason.OVERLOADED)
        self._refused.add(received.key, received.payload, received.received_at_ns)
        return False

    # -- the loop ----------------------------------------------------------------------------

    def run(self, stop: threading.Event) -> None:
        while not stop.is_set():
            self.step(max_wait_s=0.2)

    def step(self, max_wait_s: float = 0.0) -> None:
        """One turn: wait (bounded) for input, handle it, start fusions that are due."""
        wait_s = min(max_wait_s, self._seconds_to_next_deadline())
        control, items = self.inbox.drain(wait_s, max_items=_BATCH)
        for done in control:
            try:
                self._on_fusion_done(done)
            except LeaseLost:  # not this tile's failure: the worker must stop serving every tile
                raise
            except Exception:  # one tile's failure must not stop the others
                self.metrics.count("publish_failed")
                log.exception("tile %s: handling the fusion result failed", done.tile)
        for start in range(0, len(items), _CHUNK):
            if start:
                self._handle_trips(self.inbox.take_priority())
            self._handle_trips(items[start:start + _CHUNK])
        self._report_refused()
        self._start_due_fusions(self._clock.now_ns())
        self.metrics.gauge("queue_depth", self.inbox.depth())
        self.metrics.gauge("queue_bytes", self.inbox.queued_bytes)
        self.metrics.gauge("held_trip_bytes", self._held.total_bytes)
        self.metrics.gauge("tiles", len(self._updaters))
        self.metrics.gauge("fusions_in_flight", len(self._fusing))
        self.metrics.gauge("pending_tiles", len(self._dirty))
        self._duplicates.flush(self._clock.now_ns())
        self._maybe_log_metrics()

    def _handle_trips(self, items: list[Received]) -> None:
        if self._storage_full and items and not self._storage_has_room(items):
            return
        committed = False
        handled = 0
        try:
            # One commit for the whole turn; ingest replies only after it (durable before acked).
            with self._store.transaction() if self._store is not None and items else contextlib.nullcontext():
                for received in items:
                    self._on_trip(received)
                    handled += 1
            committed = True
            if self._storage_full:
                self._storage_full = False
                log.warning("worker %s: the state store takes writes again", self.config.worker_id)
        except StorageFull as exc:
            # Not fatal: the turn was rolled back; its trips are refused as transient (sent
            # again later, they are taken once there is room) and its tiles restart from the store.
            self._on_storage_full(exc, items, handled)
            for tile in {t for t in map(_tile_of_key, items) if t in self._updaters}:
                self._reload(tile)
        finally:
            self._answer_ingest(committed)

    def _storage_has_room(self, items: list[Received]) -> bool:
        """While the disk was full: an empty commit first; refuse the turn at once if it fails."""
        assert self._store is not None
        try:
            with self._store.transaction():
                pass
        except StorageFull as exc:
            self._on_storage_full(exc, items, 0)
            self._answer_ingest(False)
            return False
        return True

    def idle(self) -> bool:
        """Nothing queued, fusing, or waiting for a fusion (far window-expiry deadlines aside)."""
        return not self.inbox.depth() and not self._fusing and not self._dirty

    def close(self) -> None:
        self._duplicates.flush(self._clock.now_ns(), force=True)
        self.inbox.close()
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)

    def tiles(self) -> list[str]:
        return sorted(self._updaters)

    def restore(self, tiles: Iterable[str] | None = None) -> int:
        """Resume every served tile the store holds (call before any input); returns how many.

        Each tile's updater continues from its stored snapshot (window, remembered trips,
        latest version and ids, pending work, which is scheduled again), and the history
        answers state queries with the stored latest update and diffs at once. With
        ``tiles``, only those, restored anew (a warm standby following the holder's writes).
        """
        if self._store is None:
            return 0
        restored = 0
        for tile in self._store.tiles() if tiles is None else tiles:
            if not self.config.serves(tile):
                continue
            if tile in self._updaters:
                self._drop(tile)
                self.history.forget(tile)
            updater = self._updater(tile)
            update = updater.latest_update()
            if update is not None:
                payload, diffs = self._store.published(tile)
                for stored_diff in diffs:
                    self.history.record(tile, stored_diff[1], b"", stored_diff)
                self.history.record(tile, update.version, payload or codec.encode_tile_update(update), None)
            self._held.sync(tile, updater.window_keys, self._store.trip_sizes(tile))
            self._schedule(tile)
            restored += 1
            log.info("tile %s restored at version %d, %d trips in the window", tile, updater.version,
                     len(updater.window_keys))
        return restored

    # -- input -------------------------------------------------------------------------------

    def _on_trip(self, received: Received) -> None:
        now_ns = self._clock.now_ns()
        self.metrics.observe("queue_wait_ms", (now_ns - received.received_at_ns) / 1e6)
        # Logged at the time the updater sees it: replay feeds it at exactly this time.
        self._recorder.record(received.key, MessageKind.TRIP_BATCH, received.payload, now_ns, None)
        try:
            refusal = self._admit(received, now_ns)
        except InvalidMessage as exc:
            refusal = Refused(exc.reason, str(exc))
        except StateError:  # the store failed: the whole turn is rolled back (``step``)
            raise
        except Exception as exc:  # the edge keeps serving whatever one payload does
            log.exception("unexpected failure on %s", printable(received.key))
            refusal = Refused(Reason.INTERNAL_ERROR, f"{type(exc).__name__}: {exc}")
        verdict = accepted_verdict()
        if refusal is not None:
            self._reject(received, refusal.reason, refusal.message, now_ns)
            verdict = refused_verdict(refusal.reason, refusal.message)
        if isinstance(received, IngestRequest):
            self._acks.append((received, verdict))

    def _on_storage_full(self, error: StorageFull, items: list[Received], handled: int) -> None:
        self.metrics.count("storage_full")
        if not self._storage_full:
            self._storage_full = True
            log.critical("worker %s: %s; trips are refused until there is room", self.config.worker_id, error)
        now_ns = self._clock.now_ns()
        for received in items:
            if not isinstance(received, IngestRequest):  # not acknowledged: reported instead
                self._reject(received, Reason.OVERLOADED, STORAGE_FULL_DETAIL, now_ns)
        for received in items[handled:]:  # never reached this turn: answered all the same
            if isinstance(received, IngestRequest):
                self._acks.append((received, refused_verdict(Reason.OVERLOADED, STORAGE_FULL_DETAIL)))
        self._acks = [(request, refused_verdict(Reason.OVERLOADED, STORAGE_FULL_DETAIL)
                       if verdict.status is IngestStatus.ACCEPTED else verdict)
                      for request, verdict in self._acks]

    def _reload(self, tile: str) -> None:
        """Drop the tile's in-memory updater: the next use restores it from the store."""
        self._drop(tile)
        if tile in self._fusing:
            self._stale_fusions.add(tile)  # its result belongs to the dropped updater
        elif self._store is not None and self._store.load(tile) is not None:
            self._updater(tile)
            self._schedule(tile)

    def _drop(self, tile: str) -> None:
        """Forget the tile's updater and what the loop tracks of it (its deadline, pending trips)."""
        del self._updaters[tile]
        self._scheduled.pop(tile, None)
        self._dirty.discard(tile)
        self._pending_since.pop(tile, None)

    def _answer_ingest(self, committed: bool) -> None:
        acks, self._acks = self._acks, []
        if not committed and not self._storage_full and acks:
            log.critical("the state store failed to commit; %d ingest requests refused", len(acks))
        for request, verdict in acks:
            if not committed and verdict.status is IngestStatus.ACCEPTED:
                verdict = refused_verdict(Reason.INTERNAL_ERROR,
                                          "the worker could not store the trip durably")
            self.metrics.count(f"ingest_{verdict.status.value}")
            request.respond(verdict)

    def _admit(self, received: Received, now_ns: int) -> Refused | None:
        """Admit one trip payload into its tile's window and store it; its refusal, or None."""
        admitted = admit(received.key, received.payload, now_ns, self._rules, self._rate_limiter, self._hold)
        if not isinstance(admitted, Admitted):
            return admitted
        tile, batch, stored = admitted.tile, admitted.batch, admitted.stored
        updater = self._updater(tile)
        outcome = into_window(updater, admitted, now_ns, self._rate_limiter)
        if isinstance(outcome, Refused):
            return outcome
        self.metrics.count("accepted")
        self._dirty.add(tile)
        pending = self._pending_since.setdefault(tile, {})
        pending[(batch.vehicle_id, batch.trip_id)] = received.received_at_ns
        for evicted in outcome.evicted:
            pending.pop((evicted.vehicle_id, evicted.trip_id), None)
        self._held.sync(tile, updater.window_keys, {batch.key: len(stored)})
        if self._store is not None:
            self._store.save(tile, updater.snapshot(), now_ns,
                             payloads={batch.key: (stored, received.received_at_ns)})
        self._schedule(tile)
        return None

    def _hold(self, tile: str, stored_bytes: int) -> None:
        self._held.check(tile, len(self._updaters), tile not in self._updaters, stored_bytes)

    def _reject(self, received: Received, reason: str, detail: str, now_ns: int) -> None:
        self.metrics.reject(reason)
        vehicle_id, trip_id = _identity(received.payload)
        if reason == Reason.DUPLICATE_TRIP:
            self._duplicates.note(received.key, vehicle_id, trip_id, now_ns)
        else:
            log.warning("rejected %s (%s): %s [vehicle %s trip %s]", printable(received.key), reason,
                        printable(detail, 500), vehicle_id, trip_id)
        report = ErrorReport(received.key, reason, detail[:500], received.received_at_ns, vehicle_id, trip_id)
        self._emit(self._errors_key_for(received.key), codec.encode_error_report(report),
                   MessageKind.ERROR_REPORT, now_ns)
        self.metrics.count("error_reports")

    def _report_refused(self) -> None:
        now_ns = self._clock.now_ns()
        for r in self._refused.take():
            detail = "the worker's queue was full; " + (
                "payload not processed" if r.count == 1 else f"{r.count} payloads not processed"
                + (f" (the first: trip {r.trip_id})" if r.trip_id else ""))
            report = ErrorReport(r.key, Reason.OVERLOADED, detail, r.received_at_ns, r.vehicle_id, r.trip_id,
                                 r.count)
            self._emit(self._errors_key_for(r.key), codec.encode_error_report(report),
                       MessageKind.ERROR_REPORT, now_ns)
            self.metrics.count("error_reports")

    def _errors_key_for(self, key: str) -> str:
        chunks = key.split("/")
        tile = chunks[-1] if chunks else ""
        if is_tile_key(tile) and key.startswith(f"{PREFIX}/trips/"):
            return errors_key(tile)
        return worker_errors_key(self.config.worker_id)

    def _updater(self, tile: str) -> TileUpdater:
        updater = self._updaters.get(tile)
        if updater is None:
            resume = self._store.load(tile) if self._store is not None else None
            updater = self.updater_config.build(tile, resume=resume)
            self._updaters[tile] = updater
        return updater

    # -- deadlines and fusion ------------------------------------------------------------------

    def _schedule(self, tile: str) -> None:
        if tile in self._fusing:
            return
        deadline = self._updaters[tile].next_deadline_ns()
        if deadline is None:
            self._scheduled.pop(tile, None)
            return
        if self._scheduled.get(tile) != deadline:
            self._scheduled[tile] = deadline
            heapq.heappush(self._heap, (deadline, tile))

    def _seconds_to_next_deadline(self) -> float:
        while self._heap and self._scheduled.get(self._heap[0][1]) != self._heap[0][0]:
            heapq.heappop(self._heap)
        if not self._heap:
            return float("inf")
        return max(0.0, (self._heap[0][0] - self._clock.now_ns()) / 1e9)

    def _start_due_fusions(self, now_ns: int) -> None:
        while self._heap and self._heap[0][0] <= now_ns:
            deadline, tile = heapq.heappop(self._heap)
            if self._scheduled.get(tile) != deadline:
                continue
            del self._scheduled[tile]
            request = self._updaters[tile].poll(now_ns)
            record_poll(self._recorder, self.config.worker_id, tile, now_ns, request)
            if request is None:
                self._schedule(tile)
                continue
            self._fusing.add(tile)
            self._dirty.discard(tile)
            if self._executor is None:
                self._on_fusion_done(self._fuse(tile, request, tile in self._failed))
            else:
                future = self._executor.submit(self._fuse, tile, request, tile in self._failed)
                future.add_done_callback(self._fusion_finished)

    def _fuse(self, tile: str, request: FusionRequest, isolate: bool) -> _FusionDone:
        """Fuse the request; ``isolate`` (the tile's last fusion failed too): on failure, look
        for the trips it fails with (a single failure may be transient: it is only retried)."""
        started = time.perf_counter()
        fused = fuse_or_quarantine(self.fuser, request.trips, request.extent, isolate)
        if fused.error is not None:  # without a fusing subset, retried after the updater's backoff
            log.error("fusion of tile %s failed: %s; %s", tile, fused.error,
                      "no trips could be left out" if fused.elements_m is None
                      else f"{len(fused.quarantined)} trip(s) left out")
        fusion_ms = (time.perf_counter() - started) * 1e3
        return _FusionDone(tile, request, fused.elements_m, fused.error, fusion_ms, fused.quarantined)

    def _fusion_finished(self, future: Future[_FusionDone]) -> None:
        if not future.cancelled():
            self.inbox.put_control(future.result())

    def _on_fusion_done(self, done: _FusionDone) -> None:
        tile = done.tile
        self._fusing.discard(tile)
        if tile in self._stale_fusions:  # its updater was dropped meanwhile: start from the store
            self._stale_fusions.discard(tile)
            if self._store is not None and self._store.load(tile) is not None:
                self._updater(tile)
                self._schedule(tile)
            return
        updater = self._updaters[tile]
        now_ns = self._clock.now_ns()
        self.metrics.observe("fusion_ms", done.fusion_ms)
        if done.elements_m is None:
            self.metrics.count("fusion_failed")
            self._failed.add(tile)
            updater.on_fusion_failed(done.request, now_ns)
            record_completion(self._recorder, self.config.worker_id, tile, done.request.request_id, now_ns,
                              None, done.error, done.fusion_ms)
            self._dirty.add(tile)
        else:
            self.metrics.count("fused")
            self._failed.discard(tile)
            request = self._quarantine(tile, done, now_ns) if done.quarantined else done.request
            publication = updater.on_fused(request, done.elements_m, now_ns, self.fuser.name, self.model_id)
            record_completion(self._recorder, self.config.worker_id, tile, done.request.request_id, now_ns,
                              None if publication is None else publication.update.version, None,
                              done.fusion_ms)
            if publication is not None:
                self._publish(tile, publication, request, now_ns)
            elif self._store is not None:
                self._store.save(tile, updater.snapshot(), now_ns)
        self._schedule(tile)

    def _quarantine(self, tile: str, done: _FusionDone, now_ns: int) -> FusionRequest:
        """Drop the trips the fusion could not take from the tile's window, report each, and
        return the request as it was fused (without them)."""
        request, left_out = done.request, set(done.quarantined)
        keys = [request.trip_keys[i] for i in sorted(left_out)]
        self._updaters[tile].quarantine(keys)
        self._held.sync(tile, self._updaters[tile].window_keys)
        pending = self._pending_since.get(tile, {})
        for key in keys:
            pending.pop((key.vehicle_id, key.trip_id), None)
            self.metrics.reject(Reason.UNFUSABLE_TRIP)
            log.warning("tile %s: trip %s of vehicle %s quarantined, the fusion failed with it", tile,
                        key.trip_id, key.vehicle_id)
            report = ErrorReport(trips_key(tile), Reason.UNFUSABLE_TRIP, "the tile's fusion fails with this "
                                 "trip; it was dropped from the window", now_ns, key.vehicle_id, key.trip_id)
            self._emit(errors_key(tile), codec.encode_error_report(report), MessageKind.ERROR_REPORT, now_ns)
            self.metrics.count("error_reports")
        kept = [i for i in range(len(request.trips)) if i not in left_out]
        return replace(request, trips=tuple(request.trips[i] for i in kept),
                       trip_keys=tuple(request.trip_keys[i] for i in kept),
                       trip_ids=tuple(request.trip_ids[i] for i in kept))

    def _publish(self, tile: str, publication: Publication, request: FusionRequest, now_ns: int) -> None:
        update, diff = publication.update, publication.diff
        if not update.tile == diff.tile == tile:  # never a version on another tile's keys
            raise StateError(f"tile {tile}: a publication of tile {update.tile}/{diff.tile} refused")
        if self._lease_epoch is not None:
            epoch = self._lease_epoch(tile)
            update, diff = replace(update, lease_epoch=epoch), replace(diff, lease_epoch=epoch)
        update_payload = codec.encode_tile_update(update)
        diff_payload = codec.encode_tile_diff(diff)
        if self._store is not None:  # stored before anyone sees it: a version is never reused
            self._store.save(tile, self._updaters[tile].snapshot(), now_ns, update_payload=update_payload,
                             diff=(diff.from_version, diff.to_version, diff_payload))
        # History first: a planner that sees the diff and queries the state gets at least it.
        self.history.record(tile, update.version, update_payload,
                            (diff.from_version, diff.to_version, diff_payload))
        self._emit(update_key(tile), update_payload, MessageKind.TILE_UPDATE, now_ns)
        self._emit(diff_key(tile), diff_payload, MessageKind.TILE_DIFF, now_ns)
        self.metrics.count("published")
        published_ns = self._clock.now_ns()
        self.metrics.gauge("last_publish_ns", published_ns)
        pending = self._pending_since.get(tile, {})
        for trip in request.trips:
            received_ns = pending.pop((trip.vehicle_id, trip.trip_id), None)
            if received_ns is not None:
                self.metrics.observe("trip_to_update_ms", (published_ns - received_ns) / 1e6)
        log.info("tile %s version %d (parent %s): %d elements, +%d -%d ~%d, %d trips",
                 tile, update.version, update.parent_version, len(update.elements), len(diff.added),
                 len(diff.removed), len(diff.modified), len(update.trip_ids))

    def _emit(self, key: str, payload: bytes, kind: str, now_ns: int) -> None:
        check_own_tile(key, payload, kind)
        self._recorder.record(key, kind, payload, now_ns, now_ns)
        self._outbox.publish(key, payload, kind)

    def _maybe_log_metrics(self) -> None:
        interval = self.config.metrics_interval_s
        if interval <= 0:
            return
        now = time.monotonic()
        if now - self._last_metrics_log >= interval:
            self._last_metrics_log = now
            log.info("worker %s metrics: %s", self.config.worker_id, self.metrics.log_line())


def _tile_of_key(received: Received) -> str:
    return received.key.rsplit("/", 1)[-1]


def _identity(payload: bytes) -> tuple[str | None, str | None]:
    try:
        return codec.peek_identity(payload)
    except Exception:  # identity is best effort on a payload already rejected
        return None, None
