"""The tile worker on zenoh: subscriptions, queryables, liveliness, reliable outputs.

Per served region (``--region``; every region when none is given) it subscribes to
``egcvmap/v1/trips/<region>/*`` and answers ``egcvmap/v1/tiles/<region>/*/state`` and the
acknowledged ingestion ``egcvmap/v1/ingest/<region>/*`` (``worker.ingest``); a finer
shard (a 13-19 digit quadkey prefix) puts ``<shard>$*`` in the tile chunk instead; it
answers ``egcvmap/v1/workers/<id>/metrics`` (msgpack) and holds the liveliness token
``egcvmap/v1/workers/<id>``. Every output (update, diff, error report) is put with BLOCK
congestion control. The ``WorkerLoop`` does the work on its own thread; should that
thread end with an error, the worker withdraws its liveliness token at once (a supervisor
watching it sees the worker gone), stops taking input, sets ``dead`` and calls
``on_death`` (the CLI then exits non-zero): a worker that cannot work does not look alive.

State queries: a concrete tile key answers that tile (``?since=<version>``: the held
diffs since then, in order, else the full update; no state yet: an error reply naming
``no_state``); a key with wildcards answers the latest update of every held tile it
matches.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Sequence
from types import TracebackType
from typing import Any

import msgpack
import zenoh

from egcvmap_stream.clock import Clock, SystemClock
from egcvmap_stream.errors import InvalidMessage, LeaseLost
from egcvmap_stream.fusion.base import Fuser
from egcvmap_stream.keyexpr import (
    REGION_ALL,
    KeyKind,
    ingest_region_key,
    metrics_key,
    parse_tile_from_key,
    state_key,
    state_region_key,
    trips_region_key,
    worker_key,
)
from egcvmap_stream.limits import parse_version_text
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.ratelimit import RateLimiter
from egcvmap_stream.transport.publishers import KeyedPublisher
from egcvmap_stream.transport.queries import declare_liveliness, declare_queryable, reply
from egcvmap_stream.transport.subscribers import subscribe
from egcvmap_stream.updater.tile_updater import UpdaterConfig
from egcvmap_stream.worker.compiled import load_compiled_code
from egcvmap_stream.worker.config import WorkerConfig
from egcvmap_stream.worker.decisions import record_state_query
from egcvmap_stream.worker.fencing import FencedOutbox
from egcvmap_stream.worker.hooks import NullRecorder, TileStateStore, WireRecorder
from egcvmap_stream.worker.ingest import ingest_callback
from egcvmap_stream.worker.loop import WorkerLoop
from egcvmap_stream.worker.outbox import Outbox

log = logging.getLogger(__name__)


class ZenohOutbox:
    """The loop's outputs as reliable (BLOCK) puts, the message kind in the attachment."""

    def __init__(self, session: zenoh.Session, max_publishers: int = 4096) -> None:
        self._publishers = KeyedPublisher(session, match_timeout_s=0.0, max_publishers=max_publishers)

    def publish(self, key: str, payload: bytes, kind: str) -> None:
        self._publishers.put(key, payload, attachment=kind.encode())

    def close(self) -> None:
        self._publishers.close()


class TileWorker:
    """A running worker on ``session``: ``with TileWorker(...) as worker: ...``.

    The session stays the caller's (opened before, closed after the worker).
    """

    def __init__(
        self,
        session: zenoh.Session,
        config: WorkerConfig,
        updater_config: UpdaterConfig,
        fuser: Fuser,
        clock: Clock | None = None,
        recorder: WireRecorder | None = None,
        store: TileStateStore | None = None,
        rate_limiter: RateLimiter | None = None,
        on_death: Callable[[], None] | None = None,
        publish_guard: Callable[[], bool] | None = None,
        lease_epoch: Callable[[str], int | None] | None = None,
    ) -> None:
        """``publish_guard``: outputs go out only while it is true (a shard lease, ``worker.fencing``);
        ``lease_epoch``: a tile's lease epoch, carried by its updates and diffs."""
        self.session = session
        self.config = config
        self._clock = clock or SystemClock()
        self._recorder = recorder or NullRecorder()
        self._outbox = ZenohOutbox(session)
        outbox: Outbox = self._outbox if publish_guard is None else FencedOutbox(self._outbox, publish_guard)
        self.loop = WorkerLoop(config, updater_config, fuser, outbox, clock=self._clock,
                               recorder=recorder, store=store, rate_limiter=rate_limiter,
                               lease_epoch=lease_epoch)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run_loop, name=f"worker-{config.worker_id}", daemon=True)
        #: Set when the loop thread ended with an error; ``failure`` says which.
        self.dead = threading.Event()
        self.failure: str | None = None
        #: Set (why, in words) when a commit found the shard lease lost; the loop stopped.
        self.lease_lost: str | None = None
        self._on_death = on_death
        self._token: Any = None
        self._token_lock = threading.Lock()
        self._declared: list[Any] = []
        self._subscribers: list[Any] = []
        self._started = False
        self._prepared = False

    @property
    def metrics(self) -> Any:
        return self.loop.metrics

    def prepare(self) -> TileWorker:
        """What ``start`` does before it declares anything: load the compiled kernels and
        restore the stored tiles. A warm standby prepares before it holds the shard's lease,
        then ``catch_up``s with what the holder writes."""
        if not self._prepared:
            load_compiled_code()  # no tile fused nor batch decoded waits for a compiler
            self.loop.restore()  # stored tiles answer state queries from the first one
            self._prepared = True
        return self

    def catch_up(self, tiles: Sequence[str]) -> None:
        """Restore ``tiles`` anew from the store (written since ``prepare``); before ``start`` only."""
        if self._started:
            raise RuntimeError("catch_up after start: the loop owns the tiles")
        self.loop.restore(tiles)

    def start(self) -> TileWorker:
        regions = self.config.regions or (REGION_ALL,)
        self.prepare()
        # Queryables and the token first, then the loop, then the subscribers (inputs last).
        for region in regions:
            self._declared.append(
                declare_queryable(self.session, state_region_key(region), self._on_state_query))
        self._declared.append(declare_queryable(self.session, metrics_key(self.config.worker_id),
                                                self._on_metrics_query))
        self._token = declare_liveliness(self.session, worker_key(self.config.worker_id))
        self._thread.start()
        for region in regions:
            self._subscribers.append(subscribe(self.session, trips_region_key(region), self.loop.offer,
                                               self._clock.now_ns))
            self._subscribers.append(declare_queryable(self.session, ingest_region_key(region),
                                                       ingest_callback(self.loop.offer, self._clock.now_ns)))
        self._started = True
        log.info("worker %s serving %s", self.config.worker_id,
                 ", ".join(self.config.regions) if self.config.regions else "every region")
        return self

    def close(self) -> None:
        """Stop taking input, stop the loop, then withdraw queryables and the token."""
        self._stop.set()
        self.loop.inbox.close()
        for subscriber in self._subscribers:
            subscriber.undeclare()
        self._subscribers.clear()
        if self._started:
            self._thread.join(timeout=30.0)
        self.loop.close()
        self._withdraw_token()
        for entity in reversed(self._declared):
            entity.undeclare()
        self._declared.clear()
        self._outbox.close()
        self._started = False

    def _run_loop(self) -> None:
        try:
            self.loop.run(self._stop)
        except LeaseLost as exc:  # expected of a worker that stalled: said in one line, no traceback
            self.lease_lost = str(exc)
            log.info("worker %s: %s; withdrawing its liveliness token", self.config.worker_id, exc)
            # Not a death: whoever holds the lease (the CLI) sees it lost and decides what follows.
            self._withdraw_token()
            self.loop.inbox.close()
        except BaseException as exc:
            self.failure = f"{type(exc).__name__}: {exc}"
            log.critical("worker %s: the worker loop stopped (%s); withdrawing its liveliness token",
                         self.config.worker_id, self.failure, exc_info=exc)
            self._withdraw_token()
            self.loop.inbox.close()  # what still arrives is refused at once, not left to time out
            self.dead.set()
            if self._on_death is not None:
                self._on_death()

    def _withdraw_token(self) -> None:
        with self._token_lock:
            token, self._token = self._token, None
        if token is not None:
            token.undeclare()

    def __enter__(self) -> TileWorker:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def metrics_snapshot(self) -> dict[str, Any]:
        snapshot = self.loop.metrics.snapshot()
        snapshot["worker_id"] = self.config.worker_id
        snapshot["regions"] = list(self.config.regions)
        snapshot["tiles"] = self.loop.history.tiles()
        return snapshot

    # -- queryables (zenoh threads: answer from ready data only) -----------------------------

    def _on_state_query(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        try:
            tile = parse_tile_from_key(key, KeyKind.STATE)
        except InvalidMessage:
            self._answer_wildcard(query)
            return
        since_text = query.parameters.get("since")
        since: int | None = None
        if since_text is not None:
            try:
                since = parse_version_text(since_text, "since")
            except InvalidMessage as exc:
                query.reply_err(f"invalid_parameter: {exc}".encode())
                return
        answers = self.loop.history.answer(tile, since)
        if not answers:
            error = f"no_state: tile {tile} has no published version"
            record_state_query(self._recorder, self.config.worker_id, key, str(query.parameters),
                               self._clock.now_ns(), (), error)
            query.reply_err(error.encode())
            return
        for kind, payload in answers:
            reply(query, key, payload, kind)
        record_state_query(self._recorder, self.config.worker_id, key, str(query.parameters),
                           self._clock.now_ns(), [(kind, key, payload) for kind, payload in answers])

    def _answer_wildcard(self, query: zenoh.Query) -> None:
        wanted = query.key_expr
        sent: list[tuple[str, str, bytes]] = []
        for tile in self.loop.history.tiles():
            concrete = state_key(tile)
            if wanted.intersects(zenoh.KeyExpr(concrete)):
                answers = self.loop.history.answer(tile, None)
                for kind, payload in answers:
                    if kind == MessageKind.TILE_UPDATE:
                        reply(query, concrete, payload, kind)
                        sent.append((kind, concrete, payload))
        record_state_query(self._recorder, self.config.worker_id, str(wanted), str(query.parameters),
                           self._clock.now_ns(), sent)

    def _on_metrics_query(self, query: zenoh.Query) -> None:
        payload = msgpack.packb(self.metrics_snapshot(), use_bin_type=True)
        reply(query, metrics_key(self.config.worker_id), payload, MessageKind.WORKER_METRICS)
