"""Re-fusion triggers as a pure value: what changed since the last fusion request, and when to fuse.

A fusion is due at the earliest of (all in ``now_ns`` nanoseconds):

* ``debounce``: ``last_arrival_ns + debounce_ns`` (a quiet period after the last new trip);
* ``count``: ``last_arrival_ns`` once ``new_trips >= max_pending_trips``;
* ``staleness``: ``dirty_since_ns + max_staleness_ns`` (the first unfused change waits no
  longer, however many trips keep arriving);
* ``expiry``: ``urgent_at_ns``, the moment trips left the window by age (fuse at once);

but never before ``not_before_ns`` (set after a failed fusion: ``retry``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from egcvmap_stream.updater.config import SECOND_NS, require


@dataclass(frozen=True, slots=True)
class TriggerConfig:
    """When a changed window is fused (the rules: module docstring).

    ``debounce_ns``: the quiet period after the last new trip. ``max_pending_trips``: fuse
    at once when this many new trips accumulated. ``max_staleness_ns``: the longest the
    first unfused change waits. ``retry_backoff_ns``: the wait after a failed fusion.
    """

    debounce_ns: int = SECOND_NS // 2
    max_pending_trips: int = 5
    max_staleness_ns: int = 5 * SECOND_NS
    retry_backoff_ns: int = SECOND_NS

    def __post_init__(self) -> None:
        require(self, "triggers", "debounce_ns", self.debounce_ns >= 0, "must be >= 0")
        require(self, "triggers", "max_pending_trips", self.max_pending_trips >= 1, "must be >= 1")
        require(self, "triggers", "max_staleness_ns", self.max_staleness_ns >= 0, "must be >= 0")
        require(self, "triggers", "retry_backoff_ns", self.retry_backoff_ns >= 0, "must be >= 0")


@dataclass(frozen=True, slots=True)
class Pending:
    """Changes to the window not yet handed to a fusion. ``Pending()`` is "nothing to do"."""

    dirty: bool = False
    dirty_since_ns: int | None = None
    last_arrival_ns: int | None = None
    new_trips: int = 0
    urgent_at_ns: int | None = None
    not_before_ns: int | None = None

    def with_arrival(self, now_ns: int) -> Pending:
        """A new trip was admitted at ``now_ns``."""
        return replace(
            self,
            dirty=True,
            dirty_since_ns=_min(self.dirty_since_ns, now_ns),
            last_arrival_ns=now_ns,
            new_trips=self.new_trips + 1,
        )

    def with_expiry(self, now_ns: int) -> Pending:
        """Trips left the window by age at ``now_ns``."""
        return replace(
            self,
            dirty=True,
            dirty_since_ns=_min(self.dirty_since_ns, now_ns),
            urgent_at_ns=_min(self.urgent_at_ns, now_ns),
        )

    def merged(self, other: Pending) -> Pending:
        """Both sets of changes together (a failed or interrupted fusion's, and newer ones)."""
        if not other.dirty:
            return self
        if not self.dirty:
            return other
        return Pending(
            dirty=True,
            dirty_since_ns=_min(self.dirty_since_ns, other.dirty_since_ns),
            last_arrival_ns=_max(self.last_arrival_ns, other.last_arrival_ns),
            new_trips=self.new_trips + other.new_trips,
            urgent_at_ns=_min(self.urgent_at_ns, other.urgent_at_ns),
            not_before_ns=_max(self.not_before_ns, other.not_before_ns),
        )

    def due(self, config: TriggerConfig) -> tuple[int, str] | None:
        """``(due_ns, trigger)`` of the next fusion, or None when nothing changed.

        ``due_ns`` may lie in the past: the fusion is overdue and should start now.
        """
        if not self.dirty:
            return None
        candidates: list[tuple[int, int, str]] = []  # (due_ns, priority, trigger)
        if self.urgent_at_ns is not None:
            candidates.append((self.urgent_at_ns, 0, "expiry"))
        if self.last_arrival_ns is not None:
            if self.new_trips >= config.max_pending_trips:
                candidates.append((self.last_arrival_ns, 1, "count"))
            candidates.append((self.last_arrival_ns + config.debounce_ns, 2, "debounce"))
        if self.dirty_since_ns is not None:
            candidates.append((self.dirty_since_ns + config.max_staleness_ns, 3, "staleness"))
        assert candidates, "a dirty window always has a time"
        due_ns, _, trigger = min(candidates)
        if self.not_before_ns is not None and self.not_before_ns > due_ns:
            return self.not_before_ns, "retry"
        return due_ns, trigger


def _min(a: int | None, b: int | None) -> int | None:
    if a is None:
        return b
    if b is None:
        return a
    return min(a, b)


def _max(a: int | None, b: int | None) -> int | None:
    if a is None:
        return b
    if b is None:
        return a
    return max(a, b)
