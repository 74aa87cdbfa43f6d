"""Per-vehicle, per-tile admission rate limit: pure, clock injected, bounded memory.

Rule: a vehicle may deliver at most ``max_trips_per_tile_per_hour_per_vehicle`` trip
batches to one tile per hour on average, with bursts of up to ``burst`` batches. It is
the generic cell rate algorithm (a token bucket kept as one integer per key): each key
holds its *theoretical arrival time* ``tat_ns``; with the emission interval
``T = 3600 s / rate`` and the burst tolerance ``tau = (burst - 1) * T``, a batch at
``now_ns`` is allowed when ``max(tat_ns, now_ns) - now_ns <= tau``, and then
``tat_ns = max(tat_ns, now_ns) + T``. Integer nanoseconds only, so decisions are exact
and replay gives the same answers.

Memory: a key whose ``tat_ns <= now_ns`` has a full bucket, the same as a key never
seen, so it is forgotten without changing any decision; keys are kept in order of last
use and the idle ones at the front are swept on every call. Should more than ``max_keys``
keys all be active at once, the least recently used is forgotten (that key is then
treated leniently, as new): the table never grows beyond ``max_keys``.

A clock that steps backwards is harmless: ``max(tat_ns, now_ns)`` never lowers a
key's debt, so going back in time grants no extra batches.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

HOUR_NS = 3_600 * 1_000_000_000

@dataclass(frozen=True, slots=True)
class RateLimitConfig:
    """Rate limit of trip batches per ``(vehicle_id, tile)``.

    ``max_trips_per_tile_per_hour_per_vehicle``: the sustained rate. ``burst``: how many
    batches a vehicle with a full bucket may deliver at once (>= 1). ``max_keys``: the most
    ``(vehicle, tile)`` pairs remembered.
    """

    max_trips_per_tile_per_hour_per_vehicle: int = 60
    burst: int = 10
    max_keys: int = 100_000

    def __post_init__(self) -> None:
        if self.max_trips_per_tile_per_hour_per_vehicle < 1:
            raise ValueError("max_trips_per_tile_per_hour_per_vehicle must be >= 1")
        if self.burst < 1:
            raise ValueError("burst must be >= 1")
        if self.max_keys < 1:
            raise ValueError("max_keys must be >= 1")

    @property
    def interval_ns(self) -> int:
        """Nanoseconds one batch costs (the emission interval ``T``), at least 1."""
        return max(1, HOUR_NS // self.max_trips_per_tile_per_hour_per_vehicle)

    @property
    def tolerance_ns(self) -> int:
        """The burst tolerance ``tau = (burst - 1) * T``."""
        return (self.burst - 1) * self.interval_ns

    def build(self) -> RateLimiter:
        return RateLimiter(self)


class RateLimiter:
    """Decides, per ``(vehicle_id, tile)``, whether one more batch is admitted now."""

    def __init__(self, config: RateLimitConfig | None = None) -> None:
        self.config = config or RateLimitConfig()
        self._tat_ns: OrderedDict[tuple[str, str], int] = OrderedDict()
        self.allowed = 0
        self.limited = 0
        self.forgotten_active = 0

    def __len__(self) -> int:
        return len(self._tat_ns)

    def allow(self, vehicle_id: str, tile: str, now_ns: int) -> bool:
        """Admit one batch of ``vehicle_id`` for ``tile`` at ``now_ns`` (and charge it), or refuse."""
        self._sweep(now_ns)
        key = (vehicle_id, tile)
        interval = self.config.interval_ns
        start = max(self._tat_ns.get(key, now_ns), now_ns)
        if start - now_ns > self.config.tolerance_ns:
            self.limited += 1
            self._tat_ns.move_to_end(key)
            return False
        self._tat_ns[key] = start + interval
        self._tat_ns.move_to_end(key)
        while len(self._tat_ns) > self.config.max_keys:
            self._tat_ns.popitem(last=False)
            self.forgotten_active += 1
        self.allowed += 1
        return True

    def wait_ns(self, vehicle_id: str, tile: str, now_ns: int) -> int:
        """How long until ``allow`` would admit this key (0: now); does not charge."""
        tat = self._tat_ns.get((vehicle_id, tile))
        if tat is None:
            return 0
        return max(0, max(tat, now_ns) - now_ns - self.config.tolerance_ns)

    def _sweep(self, now_ns: int) -> None:
        # Keys are in order of last use, and a key's tat only grows when it is used, so
        # the idle ones sit mostly at the front; stop at the first still-active key.
        while self._tat_ns:
            key, tat = next(iter(self._tat_ns.items()))
            if tat > now_ns:
                break
            del self._tat_ns[key]
