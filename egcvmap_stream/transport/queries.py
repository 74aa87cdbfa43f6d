"""Queries, queryables and liveliness, as small typed helpers around zenoh.

Replies carry a ``kind`` in their attachment (``b"tile_update"``, ``b"tile_diff"``...) so
one query can answer with messages of several kinds; ``get_replies`` turns off zenoh's
reply consolidation (which would keep only one reply per key) and returns replies in
arrival order.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from egcvmap_stream.limits import printable
from egcvmap_stream.transport.publishers import is_matching

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class ReplyMessage:
    """One successful reply: its key, payload, and the kind named in its attachment."""

    key: str
    payload: bytes
    kind: str | None


@dataclass(frozen=True, slots=True)
class QueryResult:
    replies: tuple[ReplyMessage, ...]
    errors: tuple[str, ...]


#: The priority of queries that must get through while data floods the same links
#: (acknowledged ingestion, worker metrics): zenoh sends higher priorities first on every
#: hop, and a reply travels at its query's priority.
URGENT = zenoh.Priority.DATA_HIGH


def get_replies(session: zenoh.Session, selector: str, timeout_s: float,
                payload: bytes | None = None, priority: zenoh.Priority | None = None) -> QueryResult:
    """Query ``selector`` and collect every reply until all answered or ``timeout_s``
    (``priority``: zenoh's, ``zenoh.Priority.DATA`` by default)."""
    replies: list[ReplyMessage] = []
    errors: list[str] = []
    handler = session.get(
        selector,
        timeout=timeout_s,
        consolidation=zenoh.ConsolidationMode.NONE,
        target=zenoh.QueryTarget.ALL,
        congestion_control=zenoh.CongestionControl.BLOCK,
        payload=payload,
        priority=priority if priority is not None else zenoh.Priority.DATA,
    )
    for reply in handler:
        if reply.ok is not None:
            sample = reply.ok
            attachment = sample.attachment
            replies.append(ReplyMessage(
                key=str(sample.key_expr),
                payload=sample.payload.to_bytes(),
                kind=attachment.to_bytes().decode("utf-8", "replace") if attachment is not None else None,
            ))
        elif reply.err is not None:
            errors.append(reply.err.payload.to_string())
    return QueryResult(tuple(replies), tuple(errors))


def wait_queryable(session: zenoh.Session, key_expr: str, timeout_s: float) -> bool:
    """Wait until some queryable matching ``key_expr`` is known to ``session``."""
    querier = session.declare_querier(key_expr)
    try:
        deadline = time.monotonic() + timeout_s
        while not is_matching(querier.matching_status):
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.005)
        return True
    finally:
        querier.undeclare()


def reply(query: zenoh.Query, key: str, payload: bytes, kind: str) -> None:
    """Answer ``query`` on the concrete ``key`` with a message of ``kind``."""
    query.reply(key, payload, attachment=kind.encode())


def declare_queryable(session: zenoh.Session, key: str,
                      on_query: Callable[[zenoh.Query], None]) -> zenoh.Queryable[None]:
    """A queryable on ``key``; ``on_query`` must answer quickly from ready data (no work)."""

    def callback(query: zenoh.Query) -> None:
        try:
            on_query(query)
        except Exception:  # a zenoh thread swallows exceptions; log ours with the selector
            log.exception("queryable %s failed on %s", key, printable(str(query.selector)))
            query.reply_err(b"internal error")

    return session.declare_queryable(key, callback, complete=True)


def declare_liveliness(session: zenoh.Session, key: str) -> zenoh.LivelinessToken:
    """Announce ``key`` as alive until the token is undeclared or the session ends."""
    return session.liveliness().declare_token(key)


def on_liveliness_appearing(session: zenoh.Session, key_expr: str,
                            on_appeared: Callable[[str], object]) -> zenoh.Subscriber[None]:
    """Call ``on_appeared(key)`` on a zenoh thread whenever a token under ``key_expr`` appears
    to this session: newly declared, or announced again once the session has reconnected."""

    def callback(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            on_appeared(str(sample.key_expr))

    return session.liveliness().declare_subscriber(key_expr, callback)


def alive_keys(session: zenoh.Session, key_expr: str, timeout_s: float = 2.0) -> list[str]:
    """The liveliness tokens currently declared under ``key_expr``."""
    keys = [str(reply.ok.key_expr) for reply in session.liveliness().get(key_expr, timeout=timeout_s)
            if reply.ok is not None]
    return sorted(keys)
