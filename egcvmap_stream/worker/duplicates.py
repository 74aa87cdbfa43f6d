"""Re-sent trips, logged as one WARNING per interval with a count instead of one per batch.

A vehicle that re-sends (a lost acknowledgement, a retry after a worker restart, a replayed
recording) repeats every batch of its trips; each is refused as a duplicate and reported on
the error channel, which is where a vehicle learns it. The log only needs to say that it
happens and how often.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

log = logging.getLogger(__name__)

#: One summary line at most this often (ns).
DUPLICATE_LOG_INTERVAL_NS = 10_000_000_000


@dataclass(slots=True)
class _Example:
    key: str
    vehicle_id: str | None
    trip_id: str | None


class DuplicateDigest:
    """Counts duplicates; :meth:`flush` logs the count once ``interval_ns`` has passed since
    the first one counted (or at once with ``force``). Time comes from the caller."""

    def __init__(self, interval_ns: int = DUPLICATE_LOG_INTERVAL_NS) -> None:
        self.interval_ns = interval_ns
        self.count = 0
        self._since_ns = 0
        self._example: _Example | None = None

    def note(self, key: str, vehicle_id: str | None, trip_id: str | None, now_ns: int) -> None:
        if self.count == 0:
            self._since_ns = now_ns
            self._example = _Example(key, vehicle_id, trip_id)
        self.count += 1
        log.debug("duplicate %s [vehicle %s trip %s]", key, vehicle_id, trip_id)
        self.flush(now_ns)

    def flush(self, now_ns: int, force: bool = False) -> None:
        if not self.count or (not force and now_ns - self._since_ns < self.interval_ns):
            return
        example = self._example
        assert example is not None
        log.warning("refused %d re-sent trip batch(es) as duplicates in %.1f s "
                    "(first: %s, vehicle %s trip %s)", self.count, max(0, now_ns - self._since_ns) / 1e9,
                    example.key, example.vehicle_id, example.trip_id)
        self.count = 0
        self._example = None
