"""Publishers for messages that must arrive: BLOCK congestion control, reliable, matched.

zenoh's default congestion control (DROP) silently loses samples under bursts; every
trip batch, tile update, tile diff and error report goes out with ``BLOCK`` instead, so a
slow receiver slows the sender rather than losing data. A freshly declared publisher
may not yet know its subscribers; ``wait_matching`` waits (bounded) until it does, so
the first put is not lost.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict

import zenoh

log = logging.getLogger(__name__)

#: Poll period while waiting on a matching status (the status object is polled, not awaited).
_MATCH_POLL_S = 0.005


def declare_reliable_publisher(session: zenoh.Session, key: str,
                               priority: zenoh.Priority | None = None) -> zenoh.Publisher:
    """A publisher on ``key`` with BLOCK congestion control and reliable delivery."""
    return session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
        priority=priority if priority is not None else zenoh.Priority.DATA,
    )


def is_matching(status: object) -> bool:
    """The ``matching`` flag of a zenoh matching status (typed ``bool`` in the stubs, an object)."""
    return bool(getattr(status, "matching", status))


def wait_matching(publisher: zenoh.Publisher, timeout_s: float) -> bool:
    """Wait until ``publisher`` has at least one matching subscriber; ``False`` on timeout.

    ``matching_status`` is an object (always truthy): its ``.matching`` is what counts.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        if is_matching(publisher.matching_status):
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(_MATCH_POLL_S)


class KeyedPublisher:
    """Puts payloads on many keys, keeping up to ``max_publishers`` declared publishers.

    Each new key's publisher waits up to ``match_timeout_s`` for a subscriber before its
    first put (0 skips the wait: for outputs nobody may be listening to yet). Safe to call
    from several threads. ``unmatched`` counts first puts that found no subscriber.

    ``linger_s``: ``close`` first waits until this long has passed since the last put. A
    put returns once zenoh has queued the payload; a session closed right after a burst
    may lose what is still queued (a fast replay on a loaded machine once arrived 12
    payloads short), so a sender that closes once done lingers.
    """

    def __init__(self, session: zenoh.Session, match_timeout_s: float = 0.0,
                 max_publishers: int = 4096, linger_s: float = 0.0) -> None:
        if max_publishers < 1:
            raise ValueError("max_publishers must be at least 1")
        if linger_s < 0:
            raise ValueError("linger_s must be >= 0")
        self._session = session
        self._match_timeout_s = match_timeout_s
        self._max = max_publishers
        self._linger_s = linger_s
        self._last_put: float | None = None
        self._publishers: OrderedDict[str, zenoh.Publisher] = OrderedDict()
        self._lock = threading.Lock()
        self.unmatched = 0

    def publisher(self, key: str) -> zenoh.Publisher:
        with self._lock:
            found = self._publishers.get(key)
            if found is not None:
                self._publishers.move_to_end(key)
                return found
        publisher = declare_reliable_publisher(self._session, key)
        if self._match_timeout_s > 0 and not wait_matching(publisher, self._match_timeout_s):
            self.unmatched += 1
            log.debug("no subscriber matched %s within %.2f s; putting anyway", key, self._match_timeout_s)
        evicted: list[zenoh.Publisher] = []
        with self._lock:
            existing = self._publishers.get(key)
            if existing is not None:
                evicted.append(publisher)
                publisher = existing
            else:
                self._publishers[key] = publisher
            while len(self._publishers) > self._max:
                evicted.append(self._publishers.popitem(last=False)[1])
        for old in evicted:
            old.undeclare()
        return publisher

    def put(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        self.publisher(key).put(payload, attachment=attachment)
        self._last_put = time.monotonic()

    def close(self) -> None:
        """Linger (``linger_s`` after the last put), then undeclare every publisher."""
        if self._last_put is not None:
            remaining = self._last_put + self._linger_s - time.monotonic()
            if remaining > 0:
                time.sleep(remaining)
        with self._lock:
            publishers = list(self._publishers.values())
            self._publishers.clear()
        for publisher in publishers:
            publisher.undeclare()
