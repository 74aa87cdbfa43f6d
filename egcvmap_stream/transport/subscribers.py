"""Subscribers whose callbacks only enqueue, and the bounded inbox they enqueue into.

zenoh runs callbacks on its own threads and forbids blocking or calling zenoh inside
them; exceptions there are printed and swallowed. So a callback here copies the sample
into plain Python values and hands them to a ``BoundedInbox``, which the owner's single
loop drains.

Overflow policy of the inbox (never silent, never waiting): a *bounded* item is refused
at once when ``capacity`` items or ``max_bytes`` bytes are queued, and the caller learns it
(``False``) so it can count and report it. A zenoh callback must not block: a receiving
thread that waits stalls the whole transport, and zenoh then closes the senders'
transports (their later puts vanish). *Control* items (results the loop itself asked
for) are never refused; their number is bounded by their producers (one pending fusion
per tile).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, TypeVar

import zenoh

T = TypeVar("T")
C = TypeVar("C")


@dataclass(frozen=True, slots=True)
class Received:
    """One sample as plain values: its key, payload bytes, attachment, and receive time."""

    key: str
    payload: bytes
    attachment: bytes | None
    received_at_ns: int


def received_from(sample: zenoh.Sample, received_at_ns: int) -> Received:
    attachment = sample.attachment
    return Received(
        key=str(sample.key_expr),
        payload=sample.payload.to_bytes(),
        attachment=attachment.to_bytes() if attachment is not None else None,
        received_at_ns=received_at_ns,
    )


class BoundedInbox(Generic[T, C]):
    """A queue of bounded items ``T`` (at most ``capacity`` of them and ``max_bytes`` bytes, each
    item's size given when offered) plus an unbounded control lane ``C``."""

    def __init__(self, capacity: int, max_bytes: int = 1 << 62) -> None:
        if capacity < 1 or max_bytes < 1:
            raise ValueError("capacity and max_bytes must be at least 1")
        self.capacity = capacity
        self.max_bytes = max_bytes
        self.queued_bytes = 0
        self._items: deque[tuple[T, int]] = deque()
        self._control: deque[C] = deque()
        self._cond = threading.Condition()
        self._closed = False
        self.high_water = 0

    def offer(self, item: T, size: int = 0, wait_s: float = 0.0) -> bool:
        """Enqueue ``item`` of ``size`` bytes if there is room; ``False`` if refused.

        ``wait_s``: how long to wait for room first; the worker passes 0 (its zenoh callbacks
        never wait), the planner and the recorder wait briefly for their own consumers.
        """
        deadline = time.monotonic() + wait_s
        with self._cond:
            while len(self._items) >= self.capacity or self.queued_bytes + size > self.max_bytes:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._closed:
                    return False
                self._cond.wait(remaining)
            if self._closed:
                return False
            self._items.append((item, size))
            self.queued_bytes += size
            self.high_water = max(self.high_water, len(self._items))
            self._cond.notify_all()
            return True

    def put_control(self, item: C) -> None:
        with self._cond:
            self._control.append(item)
            self._cond.notify_all()

    def drain(self, timeout_s: float, max_items: int | None = None) -> tuple[list[C], list[T]]:
        """Wait up to ``timeout_s`` for anything, then take ``(control, items)``."""
        deadline = time.monotonic() + max(timeout_s, 0.0)
        with self._cond:
            while not self._items and not self._control and not self._closed:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._cond.wait(remaining)
            control = list(self._control)
            self._control.clear()
            n = len(self._items) if max_items is None else min(max_items, len(self._items))
            taken = [self._items.popleft() for _ in range(n)]
            if taken:
                self.queued_bytes -= sum(size for _, size in taken)
                self._cond.notify_all()
            return control, [item for item, _ in taken]

    def depth(self) -> int:
        with self._cond:
            return len(self._items)

    def close(self) -> None:
        """Wake every waiter; later offers are refused."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed


def subscribe(session: zenoh.Session, key: str, on_received: Callable[[Received], object],
              now_ns: Callable[[], int]) -> zenoh.Subscriber[None]:
    """Declare a subscriber on ``key`` whose callback turns samples into ``Received`` values.

    ``on_received`` runs on a zenoh thread: it must only enqueue.
    """

    def callback(sample: zenoh.Sample) -> None:
        on_received(received_from(sample, now_ns()))

    return session.declare_subscriber(key, callback)
