"""Worker metrics: counters, gauges and fixed-bucket latency histograms.

Bounded memory whatever the traffic: a histogram is a fixed array of log-spaced buckets
(10 % wide, 1 µs to about 20 min), so quantiles are exact to within one bucket. Thread
safe: the loop updates, the metrics queryable and the periodic log read.
"""

from __future__ import annotations

import math
import threading
from collections import Counter
from typing import Any

#: Bucket ``i`` holds values in ``[_LOW_MS * _GROWTH**i, _LOW_MS * _GROWTH**(i+1))``.
_LOW_MS = 0.001
_GROWTH = 1.1
_BUCKETS = 220


class Histogram:
    """Latencies in milliseconds; quantiles report the upper edge of the bucket."""

    def __init__(self) -> None:
        self._counts = [0] * (_BUCKETS + 1)
        self.count = 0
        self.total_ms = 0.0
        self.max_ms = 0.0

    def record(self, value_ms: float) -> None:
        value_ms = max(value_ms, 0.0)
        index = 0 if value_ms <= _LOW_MS else int(math.log(value_ms / _LOW_MS, _GROWTH)) + 1
        self._counts[min(index, _BUCKETS)] += 1
        self.count += 1
        self.total_ms += value_ms
        self.max_ms = max(self.max_ms, value_ms)

    def quantile(self, q: float) -> float:
        if self.count == 0:
            return 0.0
        rank = q * self.count
        seen = 0
        for index, n in enumerate(self._counts):
            seen += n
            if seen >= rank and n:
                return min(_LOW_MS * _GROWTH**index, self.max_ms)
        return self.max_ms

    def summary(self) -> dict[str, float]:
        return {
            "count": self.count,
            "mean_ms": self.total_ms / self.count if self.count else 0.0,
            "p50_ms": self.quantile(0.50),
            "p90_ms": self.quantile(0.90),
            "p99_ms": self.quantile(0.99),
            "max_ms": self.max_ms,
        }


class WorkerMetrics:
    """What a worker counts and times.

    Counters: ``received``, ``accepted``, ``rejected.<reason>``, ``fused``, ``published``,
    ``fusion_failed``, ``error_reports``. Gauges: ``queue_depth``, ``tiles``,
    ``fusions_in_flight``, ``pending_tiles`` (accepted trips not yet fused), ``last_publish_ns``.
    Histograms: ``fusion_ms``, ``trip_to_update_ms`` (receive -> publish of the first
    version containing the trip), ``queue_wait_ms``.
    """

    HISTOGRAMS = ("fusion_ms", "trip_to_update_ms", "queue_wait_ms")

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counters: Counter[str] = Counter()
        self._gauges: dict[str, float] = {}
        self._histograms = {name: Histogram() for name in self.HISTOGRAMS}

    def count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._counters[name] += n

    def reject(self, reason: str) -> None:
        self.count(f"rejected.{reason}")

    def gauge(self, name: str, value: float) -> None:
        with self._lock:
            self._gauges[name] = value

    def observe(self, name: str, value_ms: float) -> None:
        with self._lock:
            self._histograms[name].record(value_ms)

    def counter(self, name: str) -> int:
        with self._lock:
            return self._counters[name]

    def rejected_total(self) -> int:
        with self._lock:
            return sum(n for k, n in self._counters.items() if k.startswith("rejected."))

    def snapshot(self) -> dict[str, Any]:
        """Plain values (msgpack-ready): counters, gauges, histogram summaries."""
        with self._lock:
            return {
                "counters": dict(sorted(self._counters.items())),
                "gauges": dict(sorted(self._gauges.items())),
                "histograms": {name: h.summary() for name, h in self._histograms.items()},
            }

    def log_line(self) -> str:
        snap = self.snapshot()
        c, g, h = snap["counters"], snap["gauges"], snap["histograms"]
        rejected = sum(n for k, n in c.items() if k.startswith("rejected."))
        return (
            f"received={c.get('received', 0)} accepted={c.get('accepted', 0)} rejected={rejected} "
            f"fused={c.get('fused', 0)} published={c.get('published', 0)} "
            f"queue={int(g.get('queue_depth', 0))} tiles={int(g.get('tiles', 0))} "
            f"fusion_ms p50={h['fusion_ms']['p50_ms']:.1f} p99={h['fusion_ms']['p99_ms']:.1f} "
            f"trip_to_update_ms p50={h['trip_to_update_ms']['p50_ms']:.1f} "
            f"p99={h['trip_to_update_ms']['p99_ms']:.1f}"
        )
