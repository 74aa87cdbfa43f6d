"""Acknowledged ingestion: the ``egcvmap/v1/ingest/<region>/<tile>`` queryable.

A vehicle sends a trip batch as a query's payload; the worker answers with an
``ingest_reply`` (msgpack ``{"status", "reason", "detail"}``):

* ``accepted``: the batch joined the tile's window, and with a state store it is
  committed (fsynced) before the reply leaves: an accepted trip survives a crash;
* ``duplicate`` (reason ``duplicate_trip``): the trip was already received; the vehicle
  may forget it, so retrying until an answer comes is safe (exactly-once effect);
* ``rejected``: any other reason code (``invalid_message``, ``rate_limited``,
  ``overloaded``...); retrying the same payload will not help.

The zenoh callback only enqueues an ``IngestRequest`` into the worker loop's inbox, in a
lane of its own (``WorkerConfig.ingest_queue_capacity``) that the loop takes before the
subscribed trip batches: a flood of unacknowledged puts does not shut acknowledged
vehicles out. The loop handles it like any trip batch (a refusal is also an error
report), then answers (after the commit that made it durable) and finalises the query; a
full lane answers ``rejected``/``overloaded`` at once.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from egcvmap_stream import codec
from egcvmap_stream.admission.reasons import OVERLOADED
from egcvmap_stream.codec import IngestReply, IngestStatus
from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.keyexpr import KeyKind, parse_tile_from_key, trips_key
from egcvmap_stream.limits import printable
from egcvmap_stream.transport.subscribers import Received
from egcvmap_stream.updater.window import DUPLICATE

log = logging.getLogger(__name__)

INGEST_REPLY_KIND = "ingest_reply"


#: What the loop decided about one batch: exactly the ingest reply it sends.
Verdict = IngestReply


def accepted_verdict() -> Verdict:
    return IngestReply(IngestStatus.ACCEPTED, None, "")


def refused_verdict(reason: str, detail: str) -> Verdict:
    status = IngestStatus.DUPLICATE if reason == DUPLICATE else IngestStatus.REJECTED
    return IngestReply(status, reason, detail)


@dataclass(frozen=True, slots=True)
class IngestRequest(Received):
    """A trip batch that came as an ingest query; ``key`` is the tile's trips key.

    ``respond(verdict)`` answers the query once and finalises it (any thread).
    """

    respond: Callable[[Verdict], None] = lambda verdict: None


def responder(query: zenoh.Query, reply_key: str) -> Callable[[Verdict], None]:
    """Answer ``query`` on ``reply_key`` exactly once, then drop it so the querier finishes."""
    lock = threading.Lock()
    pending = [query]

    def respond(verdict: Verdict) -> None:
        with lock:
            if not pending:
                return
            q = pending.pop()
        try:
            payload = codec.encode_ingest_reply(verdict.status, verdict.reason, verdict.detail)
            q.reply(reply_key, payload, attachment=INGEST_REPLY_KIND.encode())
        except zenoh.ZError as exc:  # the querier is gone; nothing to tell it
            log.debug("ingest reply on %s not sent: %s", printable(reply_key), exc)
        finally:
            q.drop()

    return respond


def ingest_callback(offer: Callable[[Received], bool], now_ns: Callable[[], int]
                    ) -> Callable[[zenoh.Query], None]:
    """The queryable callback: validate the key, enqueue the request, never block long."""

    def on_query(query: zenoh.Query) -> None:
        key = str(query.key_expr)
        respond = responder(query, key)
        try:
            # The loop sees the tile's trips key, as for a subscribed batch (and a recording
            # of it replays the same way); a bad key goes as it is, to be refused and reported.
            loop_key = trips_key(parse_tile_from_key(key, KeyKind.INGEST))
        except InvalidMessage:
            loop_key = key
        payload = query.payload
        attachment = query.attachment
        request = IngestRequest(
            key=loop_key,
            payload=payload.to_bytes() if payload is not None else b"",
            attachment=attachment.to_bytes() if attachment is not None else None,
            received_at_ns=now_ns(),
            respond=respond,
        )
        if not offer(request):
            respond(refused_verdict(OVERLOADED, "the worker's queue stayed full; retry later"))

    return on_query
