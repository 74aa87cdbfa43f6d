"""``egcvmap record``: record the live wire (``egcvmap/v1/**`` by default) to MCAP.

A client session subscribes; its callbacks only copy each sample (key, payload, sender
timestamp, receive time) into a bounded inbox; the main loop writes them. ``log_time`` is
the receive time (wall clock, ns), ``publish_time`` the sender's zenoh timestamp when the
sample has one, else the message's own ``sent_at_ns``/``created_at_ns``/``received_at_ns``,
else the receive time. Acknowledged batches (queries to ingest keys) are taken in by a
queryable that never answers and recorded as ``trip_batch`` on their ingest key. SIGINT,
SIGTERM or ``--duration`` stop it cleanly: subscribers undeclared, session closed, queued
samples written, the file finished.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

from egcvmap_stream.commands.session_flags import add_session_flags, open_flagged_session

if TYPE_CHECKING:
    import zenoh

    from egcvmap_stream.recording.writer import RecordingWriter

logger = logging.getLogger(__name__)

DEFAULT_KEYS = ("egcvmap/v1/**",)
#: Every tile's acknowledged-ingest key.
INGEST_ALL = "egcvmap/v1/ingest/**"
#: Samples the inbox holds before a callback waits; after ``_OFFER_TIMEOUT_S`` it gives up
#: on the sample and counts it as dropped.
_INBOX_CAPACITY = 100_000
_OFFER_TIMEOUT_S = 1.0
_DRAIN_TIMEOUT_S = 0.1


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "record",
        help="record live traffic to an MCAP file",
        description="Subscribe to egcvmap key expressions through a zenoh router and write every "
        "sample to MCAP (zstd chunks, flushed every second, summary on exit).",
    )
    add_session_flags(parser, connect_help="router endpoint to connect to as a client (repeatable)",
                      required=True)
    parser.add_argument("--out", required=True, metavar="FILE.mcap", help="recording file")
    parser.add_argument("--keys", nargs="+", default=list(DEFAULT_KEYS), metavar="EXPR",
                        help="key expressions to record (default: egcvmap/v1/**)")
    parser.add_argument("--rotate-mb", type=float, default=None, metavar="N",
                        help="start a new file <stem>-NNNN.mcap every N MB")
    parser.add_argument("--rotate-minutes", type=float, default=None, metavar="M",
                        help="start a new file <stem>-NNNN.mcap every M minutes")
    parser.add_argument("--foxglove", action="store_true",
                        help="also write a foxglove.GeoJSON channel per tile from tile updates")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="stop after S seconds")
    parser.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd",
                        help="chunk compression")
    parser.add_argument("--stats-every", type=float, default=5.0, metavar="S",
                        help="seconds between progress lines on stderr (0: none)")
    parser.set_defaults(func=run)


@dataclass(frozen=True, slots=True)
class _Sample:
    key: str
    payload: bytes
    sender_time_ns: int | None
    received_at_ns: int


class _Intake:
    """The subscribers' callback: copy the sample, stamp its receive time, enqueue; count drops."""

    def __init__(self) -> None:
        from egcvmap_stream.transport.subscribers import BoundedInbox

        self.inbox: BoundedInbox[_Sample, None] = BoundedInbox(_INBOX_CAPACITY)
        self._lock = threading.Lock()
        self.dropped = 0
        #: The recorded key expressions that take in ingest queries.
        self.ingest_keys: list[zenoh.KeyExpr] = []

    def on_sample(self, sample: zenoh.Sample) -> None:
        received_at_ns = time.time_ns()
        stamp = sample.timestamp
        item = _Sample(
            key=str(sample.key_expr),
            payload=sample.payload.to_bytes(),
            sender_time_ns=stamp.get_time_as_ntp64().as_nanos() if stamp is not None else None,
            received_at_ns=received_at_ns,
        )
        self._enqueue(item)

    def on_ingest_query(self, query: zenoh.Query) -> None:
        """An acknowledged batch (a query to a tile's ingest key): its payload is the trip
        batch. The recorder never answers; dropping the query at once tells the querier so."""
        received_at_ns = time.time_ns()
        try:
            key = str(query.key_expr)
            if any(recorded.intersects(query.key_expr) for recorded in self.ingest_keys):
                payload = query.payload
                self._enqueue(_Sample(key=key, payload=payload.to_bytes() if payload is not None else b"",
                                      sender_time_ns=None, received_at_ns=received_at_ns))
        finally:
            query.drop()

    def _enqueue(self, item: _Sample) -> None:
        if not self.inbox.offer(item, wait_s=_OFFER_TIMEOUT_S):
            with self._lock:
                self.dropped += 1


def _write(writer: RecordingWriter, items: list[_Sample]) -> None:
    from egcvmap_stream.recording.channels import kind_of_topic

    for item in items:
        kind = kind_of_topic(item.key)
        writer.record(item.key, kind, item.payload, item.received_at_ns, item.sender_time_ns)


def _progress(writer: RecordingWriter, intake: _Intake, rate: float) -> str:
    stats = writer.stats
    return (
        f"egcvmap record: {stats.messages} messages ({rate:.0f}/s), {stats.bytes / 1e6:.2f} MB in "
        f"{stats.files} file(s), queue {intake.inbox.depth()}, dropped {intake.dropped}"
    )


def _record_until_stopped(
    writer: RecordingWriter, intake: _Intake, stop: threading.Event, duration_s: float | None,
    stats_every_s: float,
) -> None:
    deadline = None if duration_s is None else time.monotonic() + duration_s
    last_at, last_count = time.monotonic(), 0
    while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
        _, items = intake.inbox.drain(_DRAIN_TIMEOUT_S)
        _write(writer, items)
        writer.poll(time.time_ns())
        now = time.monotonic()
        if stats_every_s > 0 and now - last_at >= stats_every_s:
            count = writer.stats.messages
            line = _progress(writer, intake, (count - last_count) / (now - last_at))
            print(line, file=sys.stderr, flush=True)
            last_at, last_count = now, count


def run(args: argparse.Namespace) -> int:
    import zenoh

    from egcvmap_stream.recording.writer import RecordingWriter
    from egcvmap_stream.transport.lifecycle import stop_event_on_signals
    from egcvmap_stream.transport.session import SessionConfig, TransportError

    for key in args.keys:
        try:
            zenoh.KeyExpr(key)
        except zenoh.ZError as error:
            print(f"egcvmap record: invalid key expression {key!r}: {error}", file=sys.stderr)
            return 2
    stop = stop_event_on_signals()
    try:
        session = open_flagged_session(args, lambda: SessionConfig.client(connect=args.connect))
    except TransportError as error:
        print(f"egcvmap record: {error}", file=sys.stderr)
        return 1
    intake = _Intake()
    writer: RecordingWriter | None = None
    try:
        writer = RecordingWriter(
            args.out,
            metadata={"egcvmap.recorder": {"connect": " ".join(args.connect), "keys": " ".join(args.keys)}},
            compression=args.compression,
            rotate_bytes=None if args.rotate_mb is None else int(args.rotate_mb * 1_000_000),
            rotate_ns=None if args.rotate_minutes is None else int(args.rotate_minutes * 60e9),
            foxglove=args.foxglove,
        )
        subscribers: list[zenoh.Subscriber[None] | zenoh.Queryable[None]] = [
            session.declare_subscriber(key, intake.on_sample) for key in args.keys]
        # Acknowledged batches travel as queries, which no subscriber sees: a queryable that
        # never answers (not complete, so queriers still wait for the workers') records them.
        recorded = [zenoh.KeyExpr(key) for key in args.keys]
        intake.ingest_keys = [key for key in recorded if key.intersects(INGEST_ALL)]
        if intake.ingest_keys:
            subscribers.append(session.declare_queryable(INGEST_ALL, intake.on_ingest_query, complete=False))
        print(f"egcvmap record: recording {' '.join(args.keys)} to {args.out}", file=sys.stderr, flush=True)
        _record_until_stopped(writer, intake, stop, args.duration, args.stats_every)
        for subscriber in subscribers:
            subscriber.undeclare()
    finally:
        session.close()  # no more callbacks after this
        if writer is not None:
            intake.inbox.close()
            _write(writer, intake.inbox.drain(0.0)[1])
            writer.close()
    print(
        f"egcvmap record: wrote {writer.stats.messages} messages, {writer.stats.bytes / 1e6:.2f} MB, "
        f"{writer.stats.files} file(s): {' '.join(str(p) for p in writer.paths)}; dropped {intake.dropped}",
        file=sys.stderr,
        flush=True,
    )
    if intake.dropped:
        logger.warning("%d samples dropped: the recorder could not keep up", intake.dropped)
    return 0
