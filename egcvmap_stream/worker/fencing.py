"""Publication fencing: a worker that may have lost its shard publishes nothing.

``FencedOutbox`` asks its guard (``store.lease.ShardLeases.valid``: the lease is held and
its local deadline has not passed) before every output it passes on; once the guard
says no, every later output is dropped and counted. The store's commits are fenced by
epoch on their own; this covers what a worker would publish from memory between losing
its lease and noticing (a version it stored before a pause, an error report).
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from egcvmap_stream.worker.outbox import Outbox

log = logging.getLogger(__name__)


class FencedOutbox:
    """``outbox`` while ``guard()`` is true; afterwards a sink that counts what it dropped."""

    def __init__(self, outbox: Outbox, guard: Callable[[], bool]) -> None:
        self._outbox = outbox
        self._guard = guard
        self.dropped = 0

    def publish(self, key: str, payload: bytes, kind: str) -> None:
        if not self._guard():
            self.dropped += 1
            if self.dropped == 1:  # said once; the worker is stopping
                log.info("fenced: the shard lease is lost; dropped %s on %s and everything after it",
                            kind, key)
            return
        self._outbox.publish(key, payload, kind)
