"""The wire protocol's vocabulary: message kinds, ingest statuses and rejection reasons.

``str`` enums, so each member is its wire string (``MessageKind.TILE_UPDATE == "tile_update"``)
and encodes to the same bytes in msgpack, JSON, zenoh attachments and MCAP channels. Pure:
the core (the updater's window admission) and the edge (codec, worker, replay) share it.
"""

from __future__ import annotations

import enum
from typing import Final


class MessageKind(enum.StrEnum):
    """What a payload is: the attachment of a put or reply.

    The first five have a JSON Schema in ``schemas/`` (``codec.SCHEMA_NAMES``) and name the
    recorded channels of those messages (``recording.channels``; a recording calls the
    metrics channel ``metrics`` instead).
    """

    TRIP_BATCH = "trip_batch"
    TILE_UPDATE = "tile_update"
    TILE_DIFF = "tile_diff"
    ERROR_REPORT = "error_report"
    INGEST_REPLY = "ingest_reply"
    WORKER_METRICS = "worker_metrics"


class IngestStatus(enum.StrEnum):
    """Outcome of an acknowledged ingest (``schemas/README.md``, Ingest reply)."""

    ACCEPTED = "accepted"
    DUPLICATE = "duplicate"
    REJECTED = "rejected"


class Reason(enum.StrEnum):
    """Stable rejection codes of error reports and ingest replies, in the schemas' order."""

    INVALID_MESSAGE = "invalid_message"
    INVALID_TILE = "invalid_tile"
    INVALID_KEY = "invalid_key"
    WRONG_TILE = "wrong_tile"
    NOT_SERVED = "not_served"
    DUPLICATE_TRIP = "duplicate_trip"
    STALE_TRIP = "stale_trip"
    OUTSIDE_TILE = "outside_tile"
    FUTURE_TRIP = "future_trip"
    RATE_LIMITED = "rate_limited"
    PAYLOAD_TOO_LARGE = "payload_too_large"
    OVERLOADED = "overloaded"
    INTERNAL_ERROR = "internal_error"
    UNFUSABLE_TRIP = "unfusable_trip"


#: Rejections that may succeed when the same batch is sent again (the worker was busy or failed).
TRANSIENT_REASONS: Final = frozenset({Reason.OVERLOADED, Reason.INTERNAL_ERROR})
