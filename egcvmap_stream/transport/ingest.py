"""The client side of acknowledged ingestion: query ``egcvmap/v1/ingest/<region>/<tile>`` until answered.

At-least-once delivery: the batch (the same bytes every time) is sent as a query's
payload; without an answer in ``timeout_s`` (no worker yet, a worker restarting, a lost
reply), or with a transient refusal (``overloaded``, ``internal_error``), it is sent again
after a growing pause, up to ``retries`` more times. The query goes at zenoh priority
``URGENT``, ahead of the unacknowledged trip batches on the same links, and the worker
queues it in its own lane (``worker.ingest``). The worker remembers every trip it
accepted, so a repeat is answered ``duplicate``: the effect is exactly once.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import zenoh

from egcvmap_stream import codec
from egcvmap_stream.domain import TripBatch
from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.keyexpr import ingest_key
from egcvmap_stream.protocol import TRANSIENT_REASONS, IngestStatus
from egcvmap_stream.transport.queries import URGENT, get_replies

log = logging.getLogger(__name__)

#: Refusals worth retrying: the worker may take the batch later.
NO_REPLY = "no_reply"


@dataclass(frozen=True, slots=True)
class IngestAck:
    """The outcome of one acknowledged batch.

    ``status`` is the worker's answer, or None when none came after every attempt (then
    ``reason`` is ``no_reply``). ``delivered``: the worker holds the trip (accepted now or
    before).
    """

    batch: TripBatch
    status: IngestStatus | None
    reason: str | None
    detail: str
    attempts: int

    @property
    def delivered(self) -> bool:
        return self.status in (IngestStatus.ACCEPTED, IngestStatus.DUPLICATE)


def ingest_batch(session: zenoh.Session, batch: TripBatch, payload: bytes, retries: int = 3,
                 timeout_s: float = 2.0, backoff_s: float = 0.2, max_backoff_s: float = 2.0) -> IngestAck:
    """Send ``payload`` (the encoded ``batch``) to its tile's ingest queryable until answered."""
    if retries < 0 or timeout_s <= 0:
        raise ValueError("retries must be >= 0 and timeout_s > 0")
    key = ingest_key(batch.tile)
    reason: str | None = NO_REPLY
    detail = "no worker answered"
    status: IngestStatus | None = None
    pause = backoff_s
    for attempt in range(1, retries + 2):
        result = get_replies(session, key, timeout_s, payload=payload, priority=URGENT)
        status, reason, detail = None, NO_REPLY, "; ".join(result.errors) or "no worker answered"
        for reply in result.replies:
            try:
                answer = codec.decode_ingest_reply(reply.payload)
            except InvalidMessage as exc:
                detail = f"unreadable ingest reply: {exc}"
                continue
            status, reason, detail = answer.status, answer.reason, answer.detail
            break
        final = status is not None and not (status is IngestStatus.REJECTED and reason in TRANSIENT_REASONS)
        if final or attempt > retries:
            return IngestAck(batch, status, reason, detail, attempt)
        log.debug("ingest of %s/%s on %s: %s (%s), retry %d", batch.vehicle_id, batch.trip_id, batch.tile,
                  reason, detail, attempt)
        time.sleep(pause)
        pause = min(pause * 2, max_backoff_s)
    raise AssertionError("unreachable")
