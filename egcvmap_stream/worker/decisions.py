"""The worker loop writes its decisions to its recorder, as ``decision_records`` events.

A failing recording never stops the worker's decisions: it is logged and the loop goes on.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

from egcvmap_stream.decision_records import (
    FUSION_KIND,
    QUERY_KIND,
    completion_record,
    fusion_topic,
    poll_record,
    queries_topic,
    state_query_record,
)
from egcvmap_stream.updater.tile_updater import FusionRequest
from egcvmap_stream.worker.hooks import WireRecorder

log = logging.getLogger(__name__)


def _record(recorder: WireRecorder, key: str, kind: str, payload: bytes, now_ns: int) -> None:
    try:
        recorder.record(key, kind, payload, now_ns, now_ns)
    except Exception:  # a failing recording must not stop the worker's decisions
        log.exception("recording %s on %s failed", kind, key)


def record_poll(recorder: WireRecorder, worker_id: str, tile: str, now_ns: int,
                request: FusionRequest | None) -> None:
    """The loop called ``poll(now_ns)`` on ``tile``'s updater and got ``request``."""
    _record(recorder, fusion_topic(worker_id, tile), FUSION_KIND, poll_record(tile, now_ns, request), now_ns)


def record_completion(recorder: WireRecorder, worker_id: str, tile: str, request_id: int, now_ns: int,
                      version: int | None, error: str | None, fusion_ms: float) -> None:
    """The loop handed a fusion result (``error`` None) or failure back to the updater at ``now_ns``."""
    _record(recorder, fusion_topic(worker_id, tile), FUSION_KIND,
            completion_record(tile, request_id, now_ns, version, error, fusion_ms), now_ns)


def record_state_query(recorder: WireRecorder, worker_id: str, key: str, parameters: str, now_ns: int,
                       replies: Sequence[tuple[str, str, bytes]], error: str | None = None) -> None:
    """A state query on ``key`` answered with ``replies`` (``(kind, reply_key, payload)``) or ``error``.

    The replies themselves are recorded on their keys, with their kinds, after the query.
    """
    event = state_query_record(key, parameters, now_ns, [(kind, reply_key) for kind, reply_key, _ in replies],
                               error)
    _record(recorder, queries_topic(worker_id), QUERY_KIND, event, now_ns)
    for kind, reply_key, payload in replies:
        _record(recorder, reply_key, kind, payload, now_ns)
