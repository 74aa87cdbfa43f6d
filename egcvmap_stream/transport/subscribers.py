"""Subscribers whose callbacks only enqueue, and the bounded inbox they enqueue into.

zenoh runs callbacks on its own threads and forbids blocking or calling zenoh inside
them; exceptions there are printed and swallowed. So a callback here copies the sample
into plain Python values and hands them to a ``BoundedInbox``, which the owner's single
loop drains.

Overflow policy of the inbox (never silent, never waiting): a *bounded* item is refused
at once when ``capacity`` items or ``max_bytes`` bytes are queued, or when its key already
holds its fair share, and the caller learns it (``False``) so it can count and report it.
A zenoh callback must not block: a receiving thread that waits stalls the whole
transport, and zenoh then closes the senders' transports (their later puts vanish).
*Control* items (results the loop itself asked for) are never refused; their number is
bounded by their producers (one pending fusion per tile).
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


class _Lane(Generic[T]):
    """Bounded items in arrival order, with what each key holds (the fair share's ledger)."""

    def __init__(self, capacity: int, max_bytes: int) -> None:
        if capacity < 1 or max_bytes < 1:
            raise ValueError("capacity and max_bytes must be at least 1")
        self.capacity = capacity
        self.max_bytes = max_bytes
        self.queued_bytes = 0
        self.items: deque[tuple[T, int, str | None]] = deque()
        self._held: dict[str, list[int]] = {}  # key -> [items, bytes] queued

    def has_room(self, size: int, key: str | None) -> bool:
        if len(self.items) >= self.capacity or self.queued_bytes + size > self.max_bytes:
            return False
        held = self._held.get(key) if key is not None else None
        if held is None:  # no key, or a key with nothing queued: room is enough
            return True
        # A key holds at most the lane's bounds over one more than the keys queued: whatever
        # one key (or a flooder's few) sends, a key with nothing queued still finds room.
        shares = len(self._held) + 1
        return held[0] < max(1, self.capacity // shares) and held[1] + size <= self.max_bytes // shares

    def push(self, item: T, size: int, key: str | None) -> None:
        self.items.append((item, size, key))
        self.queued_bytes += size
        if key is not None:
            held = self._held.setdefault(key, [0, 0])
            held[0] += 1
            held[1] += size

    def take(self, n: int) -> list[T]:
        taken = []
        for _ in range(min(n, len(self.items))):
            item, size, key = self.items.popleft()
            self.queued_bytes -= size
            if key is not None:
                held = self._held[key]
                held[0] -= 1
                held[1] -= size
                if not held[0]:
                    del self._held[key]
            taken.append(item)
        return taken


class BoundedInbox(Generic[T, C]):
    """A queue of bounded items ``T`` (at most ``capacity`` of them and ``max_bytes`` bytes, each
    item's size given when offered) plus an unbounded control lane ``C``.

    Items offered with a ``key`` get a fair share: a key holds at most the bounds over one more
    than the keys queued (``_Lane.has_room``). With ``priority_capacity``, items offered with
    ``priority=True`` go to a lane of their own (``priority_capacity`` items,
    ``priority_max_bytes`` bytes) that ``drain`` empties first: a flood of ordinary items
    neither takes its room nor delays it.
    """

    def __init__(self, capacity: int, max_bytes: int = 1 << 62, priority_capacity: int = 0,
                 priority_max_bytes: int = 1 << 62) -> None:
        self._lane: _Lane[T] = _Lane(capacity, max_bytes)
        self._priority: _Lane[T] | None = (_Lane(priority_capacity, priority_max_bytes)
                                           if priority_capacity else None)
        self.capacity = capacity
        self.max_bytes = max_bytes
        self._control: deque[C] = deque()
        self._cond = threading.Condition()
        self._closed = False
        self.high_water = 0

    @property
    def queued_bytes(self) -> int:
        return self._lane.queued_bytes + (self._priority.queued_bytes if self._priority else 0)

    def offer(self, item: T, size: int = 0, wait_s: float = 0.0, key: str | None = None,
              priority: bool = False) -> bool:
        """Enqueue ``item`` of ``size`` bytes if there is room; ``False`` if refused.

        ``wait_s``: how long to wait for room first; the worker passes 0 (its zenoh callbacks
        never wait), the planner and the recorder wait briefly for their own consumers.
        ``key``: whose share it uses; ``priority``: the priority lane (if there is one).
        """
        lane = self._priority if priority and self._priority is not None else self._lane
        deadline = time.monotonic() + wait_s
        with self._cond:
            while not lane.has_room(size, key):
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._closed:
                    return False
                self._cond.wait(remaining)
            if self._closed:
                return False
            lane.push(item, size, key)
            self.high_water = max(self.high_water, len(lane.items))
            self._cond.notify_all()
            return True

    def put_control(self, item: C) -> None:
        with self._cond:
            self._control.append(item)
            self._cond.notify_all()

    def drain(self, timeout_s: float, max_items: int | None = None) -> tuple[list[C], list[T]]:
        """Wait up to ``timeout_s`` for anything, then take ``(control, items)``: the priority
        lane's items first, then the others, ``max_items`` at most."""
        deadline = time.monotonic() + max(timeout_s, 0.0)
        with self._cond:
            while not self._depth() and not self._control and not self._closed:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._cond.wait(remaining)
            control = list(self._control)
            self._control.clear()
            n = self._depth() if max_items is None else max_items
            taken = self._priority.take(n) if self._priority is not None else []
            taken += self._lane.take(n - len(taken))
            if taken:
                self._cond.notify_all()
            return control, taken

    def take_priority(self) -> list[T]:
        """The priority lane's items now (none without a lane); never waits."""
        if self._priority is None:
            return []
        with self._cond:
            taken = self._priority.take(len(self._priority.items))
            if taken:
                self._cond.notify_all()
            return taken

    def _depth(self) -> int:
        return len(self._lane.items) + (len(self._priority.items) if self._priority else 0)

    def depth(self) -> int:
        with self._cond:
            return self._depth()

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
