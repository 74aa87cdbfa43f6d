"""``egcvmap worker``: serve tiles of some regions: fuse trips, publish versions and diffs.

With no ``--connect`` the worker's own session is a zenoh router listening on ``--listen``
(default ``tcp/127.0.0.1:7447``), so one command serves a machine; vehicles and planners
connect to it. With ``--connect`` it is a client of that router (or, with ``--listen``
too, a router of its own joined to the other).
"""

from __future__ import annotations

import argparse
import os
import re
import socket
import sys
import threading
import time
from typing import TYPE_CHECKING, cast

if TYPE_CHECKING:
    from egcvmap_stream.fusion.base import Fuser
    from egcvmap_stream.ratelimit import RateLimiter
    from egcvmap_stream.replay.recorder import WorkerRecording
    from egcvmap_stream.store import TileStore
    from egcvmap_stream.store.lease import ShardLeases
    from egcvmap_stream.store.postgres import PostgresTileStore
    from egcvmap_stream.transport.session import SessionConfig
    from egcvmap_stream.updater import UpdaterConfig
    from egcvmap_stream.worker.config import WorkerConfig
    from egcvmap_stream.worker.service import TileWorker

from egcvmap_stream.commands.options import byte_size, positive_int
from egcvmap_stream.commands.session_flags import add_session_flags, open_flagged_session
from egcvmap_stream.weights import (
    DEFAULT_CHECKPOINT,
    PACKAGE_PREFIX,
    SIMULATOR_NOISE_CHECKPOINT,
    SMALL_CHECKPOINT,
)


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "worker",
        help="run a tile worker (hosts a zenoh router itself unless --connect is given)",
        description="Serve z19 tiles of the given z12 regions: keep a sliding window of trips per "
        "tile, fuse on triggers, publish versioned updates and diffs, answer state queries.",
    )
    add_session_flags(parser, connect_help="router to connect to (repeatable)",
                      listen_help="endpoint to listen on (router mode; default tcp/127.0.0.1:7447 "
                      "when no --connect is given; port 0 picks a free one, printed at start)")
    parser.add_argument("--region", action="append", default=[], metavar="QK12",
                        help="z12 region to serve, or a finer shard of one: a quadkey prefix of 13-19 "
                             "digits (repeatable; default every region)")
    parser.add_argument("--fuser", choices=("learned", "classical", "single-trip"), default="classical",
                        help="how a tile's window is fused (egcvmap demo runs its workers with learned)")
    parser.add_argument("--checkpoint", default=None, metavar="FILE.pt",
                        help="weights for --fuser learned: a file, or package:NAME for a shipped one "
                             f"(default: {PACKAGE_PREFIX}{DEFAULT_CHECKPOINT}, trained on the mixture of "
                             f"noise models; {PACKAGE_PREFIX}{SIMULATOR_NOISE_CHECKPOINT}: the standard "
                             f"model only; {PACKAGE_PREFIX}{SMALL_CHECKPOINT}: a smaller, faster network "
                             "trained on the mixture)")
    parser.add_argument("--worker-id", default=None, help="liveliness/metrics id (default host-pid)")
    parser.add_argument("--window-trips", type=int, default=10, help="trips per tile window")
    parser.add_argument("--debounce-ms", type=float, default=500.0, help="quiet period before fusing")
    parser.add_argument("--max-pending-trips", type=int, default=5, help="fuse at once after this many")
    add_bound_flags(parser)
    parser.add_argument("--fusion-threads", type=positive_int, default=1, help="tiles fused at once")
    parser.add_argument("--metrics-interval", type=float, default=10.0, metavar="S",
                        help="print a metrics line every S seconds when the figures changed (0: never)")
    parser.add_argument("--state-dir", default=None, metavar="DIR",
                        help="persist tile state in DIR/state.sqlite3: trips are stored before they are "
                        "acknowledged, and a restart resumes from it (refused if the state is damaged)")
    parser.add_argument("--reset-state", action="store_true",
                        help="with --state-dir: move damaged state aside (state.sqlite3.corrupt-N) and "
                        "start empty instead of refusing to start")
    parser.add_argument("--accept-state-rollback", action="store_true",
                        help="with --state-dir: start on a state that lost acknowledged commits (its "
                        "write-ahead log damaged or deleted, an older copy of the file) instead of "
                        "refusing; those trips are lost and their tiles' versions may be published "
                        "again with other content")
    parser.add_argument("--store", default=None, metavar="postgresql://...",
                        help="persist tile state in this PostgreSQL database instead of --state-dir, "
                        "holding a lease per --region with fencing (docs/DURABILITY.md)")
    parser.add_argument("--lease-timeout", type=float, default=5.0, metavar="S",
                        help="with --store: a holder silent this long has been replaced by a standby (its "
                        "lease row expires after four fifths of it, the rest is the standby's to serve)")
    parser.add_argument("--standby", action="store_true",
                        help="with --state-dir: wait until the worker holding that state dies, then "
                        "take over its tiles (failover on a shared state directory); with --store: wait "
                        "for the leases of the regions, from any machine")
    parser.add_argument("--rate-limit", type=int, default=60, metavar="N",
                        help="trip batches per tile per hour per vehicle (0: no limit)")
    parser.add_argument("--rate-burst", type=int, default=10, metavar="N",
                        help="batches a vehicle may send to one tile at once before the rate applies")
    parser.add_argument("--record", default=None, metavar="FILE.mcap",
                        help="record the worker's inputs and outputs to MCAP")
    parser.set_defaults(func=run)


def add_bound_flags(parser: argparse.ArgumentParser) -> None:
    """What the worker holds for senders at most (``WorkerConfig``; docs/SECURITY.md): the
    defaults keep one worker under 1 GiB resident whatever senders send."""
    bounds = parser.add_argument_group("bounds (beyond one: refused as overloaded or payload_too_large)")
    bounds.add_argument("--queue-capacity", type=positive_int, default=10_000, metavar="N",
                        help="unacknowledged trip payloads queued at most (a tile at most its fair share)")
    bounds.add_argument("--queue-max-bytes", type=byte_size, default=64 << 20, metavar="BYTES",
                        help="bytes of those payloads queued at most (e.g. 64MiB)")
    bounds.add_argument("--ingest-queue-capacity", type=positive_int, default=1_000, metavar="N",
                        help="acknowledged batches queued at most (their own lane, taken first)")
    bounds.add_argument("--ingest-queue-max-bytes", type=byte_size, default=16 << 20, metavar="BYTES",
                        help="bytes of acknowledged batches queued at most")
    bounds.add_argument("--max-tiles", type=positive_int, default=10_000, metavar="N",
                        help="tiles held at most (a batch for one more is refused)")
    bounds.add_argument("--max-stored-batch-bytes", type=byte_size, default=256 << 10, metavar="BYTES",
                        help="one batch's stored (canonical) encoding at most, unknown fields left out")
    bounds.add_argument("--max-held-bytes", type=byte_size, default=128 << 20, metavar="BYTES",
                        help="stored bytes of every window's trips together at most")
    bounds.add_argument("--max-history-bytes", type=byte_size, default=64 << 20, metavar="BYTES",
                        help="diffs held for planners' resyncs, all tiles together, at most (the "
                        "oldest go first)")
    bounds.add_argument("--max-refusal-reports", type=positive_int, default=100_000, metavar="N",
                        help="keys and senders whose overload refusals are reported each apart per "
                        "worker turn (the rest: on one report)")


def default_worker_id() -> str:
    host = re.sub(r"[^A-Za-z0-9_.-]", "-", socket.gethostname())[:40] or "host"
    return f"{host}-{os.getpid()}"


#: Configuration fields as the worker's options name them.
_OPTION_OF_FIELD = {"regions[]": "--region", "worker_id": "--worker-id"}


def _option_message(exc: BaseException) -> str:
    from egcvmap_stream.errors import InvalidMessage

    if isinstance(exc, InvalidMessage) and exc.field in _OPTION_OF_FIELD:
        return f"{_OPTION_OF_FIELD[exc.field]}: {exc.detail}"
    return str(exc)


def run(args: argparse.Namespace) -> int:
    import contextlib

    from egcvmap_stream.errors import EgcvmapError, ModelError, StateError
    from egcvmap_stream.fusers import make_fuser
    from egcvmap_stream.ratelimit import RateLimitConfig
    from egcvmap_stream.store import StateRolledBack, TileStore
    from egcvmap_stream.store.database import StateLocked
    from egcvmap_stream.transport.lifecycle import stop_event_on_signals
    from egcvmap_stream.transport.session import (
        DEFAULT_ROUTER_ENDPOINT,
        SessionConfig,
    )
    from egcvmap_stream.updater import TriggerConfig, WindowConfig
    from egcvmap_stream.updater.config import SECOND_NS
    from egcvmap_stream.updater.tile_updater import UpdaterConfig
    from egcvmap_stream.worker.config import WorkerConfig

    try:
        config = WorkerConfig(
            worker_id=args.worker_id or default_worker_id(),
            regions=tuple(args.region),
            queue_capacity=args.queue_capacity,
            queue_max_bytes=args.queue_max_bytes,
            ingest_queue_capacity=args.ingest_queue_capacity,
            ingest_queue_max_bytes=args.ingest_queue_max_bytes,
            max_tiles=args.max_tiles,
            max_stored_batch_bytes=args.max_stored_batch_bytes,
            max_held_bytes=args.max_held_bytes,
            max_history_bytes=args.max_history_bytes,
            max_refusal_reports=args.max_refusal_reports,
            fusion_threads=args.fusion_threads,
            metrics_interval_s=0.0,
        )
        updater_config = UpdaterConfig(
            window=WindowConfig(max_trips=args.window_trips),
            triggers=TriggerConfig(debounce_ns=int(args.debounce_ms * 1e6),
                                   max_pending_trips=args.max_pending_trips,
                                   max_staleness_ns=max(5 * SECOND_NS, int(args.debounce_ms * 1e6))),
        )
        if args.checkpoint is not None and args.fuser != "learned":
            raise ValueError("--checkpoint is for --fuser learned")
        fuser_options: dict[str, object] = {}
        if args.fuser == "learned":  # named even when defaulted, so a recording names its weights
            fuser_options["checkpoint_path"] = args.checkpoint or PACKAGE_PREFIX + DEFAULT_CHECKPOINT
        try:
            fuser = make_fuser(args.fuser, **fuser_options)
        except ModelError as exc:
            where = f"--checkpoint {args.checkpoint}" if args.checkpoint else f"--fuser {args.fuser}"
            raise ModelError(f"{where}: {exc}") from exc
        rate_limit = RateLimitConfig(args.rate_limit, args.rate_burst) if args.rate_limit > 0 else None
        rate_limiter = rate_limit.build() if rate_limit is not None else None
    except (EgcvmapError, ValueError, ImportError) as exc:
        print(f"egcvmap worker: {_option_message(exc)}", file=sys.stderr)
        return 2
    stop: threading.Event = stop_event_on_signals()
    store: TileStore | None = None
    leases = None
    take_over = False  # a warm standby: the leases are taken once it is ready to serve
    if args.store is not None:
        opened = _open_postgres(args, config, updater_config, stop)
        if isinstance(opened, int):
            return opened
        store, leases, take_over = opened
    elif args.state_dir is not None:
        if args.standby:
            print(f"egcvmap worker {config.worker_id} standby: waiting for the state in {args.state_dir}",
                  flush=True)
        try:
            store = TileStore.in_dir(args.state_dir, reset=args.reset_state,
                                     accept_rollback=args.accept_state_rollback,
                                     max_diffs=config.history_diffs, restorable=True,
                                     lock_timeout_s=float("inf") if args.standby else 0.0)
        except StateLocked as exc:
            print(f"egcvmap worker: --state-dir {args.state_dir}: {exc} (locked, not damaged: stop that "
                  "worker first, or start this one with --standby to take over when it ends)",
                  file=sys.stderr)
            return 3
        except StateRolledBack as exc:
            print(f"egcvmap worker: refusing to start on state that lost acknowledged commits: {exc} "
                  "(--accept-state-rollback starts on it anyway, --reset-state moves it aside and "
                  "starts empty)", file=sys.stderr)
            return 3
        except StateError as exc:
            print(f"egcvmap worker: refusing to start on damaged state: {exc} "
                  "(--reset-state moves it aside and starts empty)", file=sys.stderr)
            return 3
        if store.moved_aside is not None:
            print(f"egcvmap worker: damaged state moved aside to {store.moved_aside}", file=sys.stderr)
    elif args.reset_state or args.standby or args.accept_state_rollback:
        print("egcvmap worker: --reset-state, --accept-state-rollback and --standby need --state-dir",
              file=sys.stderr)
        return 2
    if args.connect and not args.listen:
        session_config = SessionConfig.client(args.connect)
    else:
        session_config = SessionConfig.router(listen=args.listen or [DEFAULT_ROUTER_ENDPOINT],
                                              connect=args.connect)
    recording = None
    if args.record is not None:
        from egcvmap_stream.clock import SystemClock
        from egcvmap_stream.recording import RecordingWriter
        from egcvmap_stream.replay.recorder import WorkerRecording, run_metadata

        metadata = run_metadata(config.to_metadata(), updater_config, args.fuser, fuser_options, fuser,
                                rate_limit)
        try:
            writer = RecordingWriter(args.record, metadata=metadata, flush_clock=SystemClock())
        except OSError as exc:
            print(f"egcvmap worker: cannot record to {args.record}: {exc}", file=sys.stderr)
            return 2
        recording = WorkerRecording(writer)
    with contextlib.closing(recording) if recording is not None else contextlib.nullcontext():
        while True:
            worker = _serve(args, config, updater_config, fuser, session_config, store, leases,
                            rate_limiter, recording, stop, take_over)
            if isinstance(worker, int):
                return worker
            if leases is None or not leases.lost.is_set() or stop.is_set():
                break
            said = f"egcvmap worker {config.worker_id}: lost the lease: {leases.lost_reason}; stopped serving"
            if recording is not None:  # a recording holds one tenure of the shard
                print(f"{said} (restart it with --standby to wait for the shard again)", file=sys.stderr,
                      flush=True)
                return 4
            print(f"{said}, waiting for it again as a standby", file=sys.stderr, flush=True)
            opened = _open_postgres(args, config, updater_config, stop, standby=True)
            if isinstance(opened, int):
                return opened
            store, leases, take_over = opened
    if worker.failure is not None:
        print(f"egcvmap worker: stopped because the worker loop failed: {worker.failure}", file=sys.stderr)
        return 4
    return 0


def _serve(args: argparse.Namespace, config: WorkerConfig, updater_config: UpdaterConfig, fuser: Fuser,
           session_config: SessionConfig, store: TileStore | None, leases: ShardLeases | None,
           rate_limiter: RateLimiter | None, recording: WorkerRecording | None,
           stop: threading.Event, take_over: bool = False) -> TileWorker | int:
    """Serve until ``stop``, the worker's death or the loss of its lease; returns the stopped worker
    (or the exit status of a standby that could not take over). ``take_over``: take the leases
    first, keeping the prepared worker up to date with the store while waiting."""
    import contextlib

    from egcvmap_stream.transport.session import listen_endpoints
    from egcvmap_stream.worker.service import TileWorker

    with contextlib.closing(leases) if leases is not None else contextlib.nullcontext(), \
            contextlib.closing(store) if store is not None else contextlib.nullcontext(), \
            open_flagged_session(args, lambda: session_config) as session, \
            contextlib.closing(TileWorker(session, config, updater_config, fuser, store=store,
                                          rate_limiter=rate_limiter, recorder=recording, on_death=stop.set,
                                          publish_guard=None if leases is None else leases.valid,
                                          lease_epoch=None if leases is None else leases.epoch_of)) as worker:
        if take_over:
            assert leases is not None
            status = _take_over(config, worker, cast("PostgresTileStore", store), leases, stop)
            if status is not None:
                return status if not stop.is_set() else worker
        worker.start()
        if recording is not None:
            if worker.loop.tiles():  # resumed from stored state the recording does not hold
                import json

                from egcvmap_stream.replay.recorder import RESUMED

                recording.writer.add_metadata(RESUMED, {"tiles": json.dumps(worker.loop.tiles())})
            print(f"egcvmap worker recording to {args.record}", flush=True)
        if session_config.mode == "router" and args.zenoh_config is None:
            print(f"egcvmap worker router listening on {' '.join(listen_endpoints(session))}", flush=True)
        regions = " ".join(config.regions) if config.regions else "every region"
        print(f"egcvmap worker {config.worker_id} ({fuser.name}) serving {regions}", flush=True)
        interval = args.metrics_interval if args.metrics_interval > 0 else None
        next_metrics = time.monotonic() + (interval or 0.0)
        last_line = None
        # With leases, look often: a lost lease stops the worker within one look.
        while not stop.wait(0.05 if leases is not None else interval or 1.0):
            if leases is not None and not leases.valid():
                break
            if interval is not None and time.monotonic() >= next_metrics:
                next_metrics += interval
                line = worker.metrics.log_line()
                if line != last_line:  # an idle worker says it once
                    print(f"metrics {config.worker_id}: {line}", flush=True)
                    last_line = line
        print(f"metrics {config.worker_id} final: {worker.metrics.log_line()}", flush=True)
    return worker


def _take_over(config: WorkerConfig, worker: TileWorker, store: PostgresTileStore, leases: ShardLeases,
               stop: threading.Event) -> int | None:
    """A warm standby: prepare ``worker``, take the leases while following the holder's writes,
    then catch up with the last of them; None when it holds them, else the exit status."""
    from egcvmap_stream.errors import StateError

    worker.prepare()
    due = [time.monotonic()]

    def follow() -> None:
        """At most once per renewal interval: the tiles written since, restored anew."""
        if time.monotonic() < due[0]:
            return
        due[0] = time.monotonic() + leases.renewal_interval_s
        try:
            worker.catch_up(store.refresh())
        except StateError as exc:  # the store may come back before the lease is free
            print(f"egcvmap worker {config.worker_id} standby: {exc}", file=sys.stderr, flush=True)

    try:
        epochs = leases.acquire(float("inf"), stop=stop, while_waiting=follow)
        started = time.monotonic()
        written = store.refresh()
        worker.catch_up(written)
    except StateError as exc:
        if not stop.is_set():
            print(f"egcvmap worker: cannot serve from {store.where}: {exc}", file=sys.stderr)
        return 3
    print(f"egcvmap worker {config.worker_id} caught up with {len(written)} tiles written since its "
          f"last look in {time.monotonic() - started:.3f} s", flush=True)
    _say_held(config, epochs)
    return None


def _ready_to_serve() -> None:
    """Load what serving needs (the worker's modules, the compiled kernels) before a standby
    waits, so that a takeover does not wait for it (seconds on a loaded machine)."""
    import egcvmap_stream.worker.service  # noqa: F401  (imported for its loading time)
    from egcvmap_stream.worker.compiled import load_compiled_code

    load_compiled_code()


def _open_postgres(args: argparse.Namespace, config: WorkerConfig, updater_config: UpdaterConfig,
                   stop: threading.Event, standby: bool = False
                   ) -> tuple[PostgresTileStore, ShardLeases, bool] | int:
    """The store and the leases of the served regions, and whether they are still to be taken:
    without --standby (or ``standby``) they are taken first; a standby opens the store warm
    and takes them in ``_serve``."""
    from egcvmap_stream.errors import StateError

    try:
        from egcvmap_stream.store.lease import ShardLeases
        from egcvmap_stream.store.postgres import PostgresTileStore
        from egcvmap_stream.store.postgres_database import display_dsn, is_dsn
    except ImportError as exc:
        print(f"egcvmap worker: --store needs the PostgreSQL driver (pip install "
              f"'egcvmap-stream[postgresql]'): {exc}", file=sys.stderr)
        return 2

    if args.state_dir is not None or args.reset_state:
        print("egcvmap worker: --store replaces --state-dir and --reset-state", file=sys.stderr)
        return 2
    if not is_dsn(args.store):
        print("egcvmap worker: --store must be a postgresql:// connection URI", file=sys.stderr)
        return 2
    if not args.lease_timeout > 0:
        print("egcvmap worker: --lease-timeout must be > 0", file=sys.stderr)
        return 2
    where = display_dsn(args.store)
    leases = store = None
    try:
        leases = ShardLeases(args.store, config.regions, config.worker_id, timeout_s=args.lease_timeout)
        standby = standby or args.standby

        def open_store() -> PostgresTileStore:
            return PostgresTileStore(args.store, shards=config.regions, fence=leases,
                                     max_diffs=config.history_diffs, restorable=True)

        if standby:
            _ready_to_serve()
            # Warm: decode the shard now, acquire in ``_serve`` (following the holder's writes).
            store = open_store()
            print(f"egcvmap worker {config.worker_id} standby: waiting for the state in {where} "
                  f"(shards {' '.join(leases.shards)}, {len(store.tiles())} tiles kept warm)", flush=True)
            return store, leases, True
        # Wait out one lease: the holder may be this worker's own dead predecessor.
        epochs = leases.acquire(2 * args.lease_timeout, stop=stop)
        store = open_store()
    except StateError as exc:
        if store is not None:
            store.close()
        if leases is not None:
            leases.close()
        if stop.is_set():
            return 0
        print(f"egcvmap worker: cannot serve from {where}: {exc}", file=sys.stderr)
        return 3
    _say_held(config, epochs)
    return store, leases, False


def _say_held(config: WorkerConfig, epochs: dict[str, int]) -> None:
    print(f"egcvmap worker {config.worker_id} holds "
          + ", ".join(f"{shard} at epoch {epoch}" for shard, epoch in epochs.items()), flush=True)
