"""Time as a port: the core takes a ``Clock``; only the edge builds the real one."""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    """Source of time in integer nanoseconds since the Unix epoch."""

    def now_ns(self) -> int: ...


class SystemClock:
    """Wall-clock time; used by workers and clients at the edge, never in the core."""

    def now_ns(self) -> int:
        return time.time_ns()
