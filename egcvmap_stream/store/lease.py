"""Shard ownership by lease, with fencing, in the PostgreSQL state store.

One row of ``leases`` per shard (a z12 region or a finer quadkey prefix; ``*`` for a
worker serving every region): ``epoch``, ``holder``, ``expires_at``. Expiry is judged by
the database server's clock only, so the machines' clocks need not agree.

* **Epochs** come from one count for the whole database (the highest epoch of any shard,
  plus one), so a later take always has a higher epoch than every earlier one, on any
  shard: a planner that saw epoch E for a tile may ignore anything older, even across a
  change of sharding (a region split into finer prefixes).
* **Acquire**: ``INSERT ... ON CONFLICT DO UPDATE ... WHERE`` the row is free or *dead*
  sets a new epoch and holder, unless a live lease of another worker covers an
  overlapping shard (a region and a prefix inside it, or ``*``). Takes queue on one
  advisory lock, so of several standbys exactly one gets the row back; the others see a
  live lease and keep waiting.
* **Dead**: expired (``expires_at <= clock_timestamp()``), or its holder's session gone.
  A holder keeps a session-level advisory lock on its epoch on the lease connection; the
  server drops it the moment that connection ends, which a crashed or killed process's
  kernel tells it at once. A standby that can take the lock knows the holder is gone and
  takes over without waiting out the lease. A machine that goes silent (power, network,
  SIGSTOP) keeps its connection open as far as the server knows: then the lease runs out.
  A holder whose lease connection broke while it lives is taken over the same way; its
  commits are refused by the fence from then on, and its next renewal finds the newer
  epoch (at most ``expiry_s / 4`` later).
* **Deadline**: ``timeout_s`` is the promise to the shard's users: a holder silent that
  long has been replaced. So the row lives ``expiry_s`` (``timeout_s`` less a fifth, the
  share left to a warm standby to take over and serve) past each renewal.
* **Renew**: a thread extends ``expires_at`` every ``expiry_s / 4`` while the epoch is
  still the holder's. A renewal that finds another epoch, or none that succeeds before
  the local deadline, marks the lease lost (``lost``, an event).
* **Local validity**: ``valid()`` is true until ``expiry_s`` after the *start* of the last
  successful renewal, measured on the local monotonic clock, which keeps running through
  SIGSTOP and GC pauses. The server extended the lease from a later instant, so the
  local deadline always falls before the server's: a holder that stalls past it knows
  before anyone can have taken over by expiry, and publishes nothing (``worker.fencing``).
  (A takeover because its session ended may come sooner: see *Dead* above.)
* **Fence**: every commit of the store checks the claimed epochs in its own transaction
  (``PostgresTileStore``), so a holder that has not noticed yet still writes nothing.
* **Release** on a clean stop expires the row at once: a standby takes over without
  waiting out the timeout.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
import uuid
from collections.abc import Callable, Sequence

import psycopg

from egcvmap_stream.errors import LeaseLost, StateError
from egcvmap_stream.store import postgres_database

log = logging.getLogger(__name__)

#: A shard whose holder went silent this long is served again (the default of ``egcvmap worker
#: --lease-timeout``).
DEFAULT_TIMEOUT_S = 5.0
#: The share of the timeout left to a standby between the lease's expiry and serving (taking
#: the lease, catching up with the store, restoring, declaring): measured in docs/RESULTS.md.
TAKEOVER_SHARE = 0.2
#: Renewals per life of a lease row (so one or two failed renewals do not lose it).
RENEWALS_PER_LIFE = 4


def row_life_s(timeout_s: float) -> float:
    """How long a lease row lives past each renewal: the timeout less the standby's share."""
    return timeout_s * (1.0 - TAKEOVER_SHARE)


def renewal_interval_s(timeout_s: float) -> float:
    """How often a holder renews its lease rows (and a warm standby looks at the store)."""
    return row_life_s(timeout_s) / RENEWALS_PER_LIFE
ALL_REGIONS = "*"
__all__ = ["ALL_REGIONS", "DEFAULT_TIMEOUT_S", "LeaseHeld", "LeaseLost", "ShardLeases"]
#: Any constant: the advisory lock that serialises takes.
_TAKE_LOCK = 0x6567_6376_6C65_6173
#: Any constant: the first key of the holders' session locks (the second is the epoch's low 31 bits;
#: two-key locks never meet one-key ones such as the take lock).
_HOLDER_LOCKS = 0x6567_6376
_EPOCH_KEY = "(%s::bigint & 2147483647)::int4"


def _dead(row: str) -> str:
    """SQL: the lease ``row`` may be taken: expired, or nobody holds its holder lock (the test
    keeps the lock until the end of the taker's transaction)."""
    return (f"({row}.expires_at <= clock_timestamp() "
            f"OR pg_try_advisory_xact_lock({_HOLDER_LOCKS}, ({row}.epoch & 2147483647)::int4))")


class LeaseHeld(StateError):
    """Another live worker holds the lease on a shard."""


class ShardLeases:
    """The leases of one worker on ``shards``, on a connection of their own.

    ``acquire(wait_s)`` takes every lease (waiting for live holders up to ``wait_s``), then
    a thread renews them until ``release()``; ``claims()``/``fenced()`` make it the store's
    ``Fence``; ``valid()`` is the publication guard.
    """

    def __init__(self, dsn: str, shards: Sequence[str], holder: str, timeout_s: float = DEFAULT_TIMEOUT_S,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        if timeout_s <= 0:
            raise ValueError("lease timeout must be > 0")
        self.dsn = dsn
        self.shards = tuple(shards) or (ALL_REGIONS,)
        self.holder = f"{holder}/{uuid.uuid4().hex[:8]}"
        self.timeout_s = timeout_s
        self.expiry_s = row_life_s(timeout_s)
        self.renewal_interval_s = renewal_interval_s(timeout_s)
        self.lost = threading.Event()
        self.lost_reason = ""
        self._monotonic = monotonic
        self._epochs: dict[str, int] = {}
        self._session_locked: set[int] = set()  # epochs whose holder lock this connection has
        self._valid_until = float("-inf")
        self._state = threading.Lock()
        self._stop = threading.Event()
        self._renewer: threading.Thread | None = None
        self._blocker = "nobody"  # who kept the last take from succeeding, in words
        # One connection for takes, renewals and release, used by one thread at a time (a
        # renewal must not land inside a take's transaction).
        self._db_lock = threading.RLock()
        postgres_database.ensure_schema(dsn)
        self._db = postgres_database.connect(dsn, "lease store")

    # -- acquiring -----------------------------------------------------------------------------

    def acquire(self, wait_s: float, poll_s: float | None = None, stop: threading.Event | None = None,
                while_waiting: Callable[[], None] | None = None) -> dict[str, int]:
        """Take every shard's lease; returns shard -> epoch.

        Waits (polling every ``poll_s``, default a fortieth of the timeout, at most 0.1 s)
        while a live worker holds one, calling ``while_waiting`` between polls; raises
        ``LeaseHeld`` after ``wait_s``, or ``LeaseLost`` if ``stop`` is set.
        """
        poll = poll_s if poll_s is not None else min(0.1, self.timeout_s / 40)
        deadline = self._monotonic() + wait_s
        if self._renewer is None:  # renews the leases already taken while waiting for the others
            self._renewer = threading.Thread(target=self._renew_loop, name="lease-renewal", daemon=True)
            self._renewer.start()
        for shard in self.shards:
            while True:
                started = self._monotonic()
                epoch = self._try_take(shard)
                if epoch is not None:
                    with self._state:
                        until = started + self.expiry_s
                        self._valid_until = min(self._valid_until, until) if self._epochs else until
                        self._epochs[shard] = epoch
                    log.info("lease on shard %s taken at epoch %d by %s", shard, epoch, self.holder)
                    break
                if self._monotonic() >= deadline:
                    raise LeaseHeld(f"shard {shard} is held by {self._blocker}; "
                                    "start with --standby to wait for it")
                if while_waiting is not None:
                    while_waiting()
                if stop is not None and stop.wait(poll):
                    raise LeaseLost(f"stopped while waiting for the lease on shard {shard}")
                if stop is None:
                    time.sleep(poll)
        return self.epochs()

    def _try_take(self, shard: str) -> int | None:
        try:
            with self._db_lock, self._db.transaction():
                # Takers queue on one lock, so two overlapping shards (a region and a prefix
                # inside it) cannot both be taken by racing standbys.
                self._db.execute("SELECT pg_advisory_xact_lock(%s)", (_TAKE_LOCK,))
                overlapping = self._db.execute(
                    "SELECT shard, holder FROM leases WHERE shard <> %s AND holder <> %s "
                    f"AND NOT {_dead('leases')} AND (shard = %s OR %s = %s "
                    "OR starts_with(%s, shard) OR starts_with(shard, %s)) LIMIT 1",
                    (shard, self.holder, ALL_REGIONS, shard, ALL_REGIONS, shard, shard)).fetchone()
                if overlapping is not None:
                    self._blocker = f"{overlapping[1]} (on the overlapping shard {overlapping[0]})"
                    return None
                before = self._db.execute(
                    "SELECT holder, expires_at <= clock_timestamp() FROM leases WHERE shard = %s",
                    (shard,)).fetchone()
                row = self._db.execute(
                    "INSERT INTO leases (shard, epoch, holder, expires_at) "
                    "VALUES (%s, (SELECT COALESCE(MAX(epoch), 0) + 1 FROM leases), %s, "
                    "clock_timestamp() + %s * interval '1 second') "
                    "ON CONFLICT (shard) DO UPDATE SET epoch = EXCLUDED.epoch, holder = EXCLUDED.holder, "
                    f"expires_at = EXCLUDED.expires_at WHERE {_dead('leases')} "
                    "RETURNING epoch", (shard, self.holder, self.expiry_s)).fetchone()
                if row is not None:
                    self._lock_holder(int(row[0]))
        except psycopg.Error as exc:
            log.warning("lease on shard %s: %s", shard, exc)
            self._reconnect()
            return None
        if row is None:
            self._blocker = self.current(shard)
            return None
        if before is not None:
            log.info("shard %s taken over from %s (%s)", shard, before[0],
                     "its lease expired" if before[1] else "its session with the store ended")
        return int(row[0])

    def _lock_holder(self, epoch: int) -> None:
        """Hold the session lock that tells standbys this holder of ``epoch`` is alive."""
        locked = self._db.execute(f"SELECT pg_try_advisory_lock(%s, {_EPOCH_KEY})",
                                  (_HOLDER_LOCKS, epoch)).fetchone()
        if locked is not None and locked[0]:
            self._session_locked.add(epoch)

    def current(self, shard: str) -> str:
        """Who holds ``shard`` now, in words (for messages)."""
        with self._db_lock, contextlib.suppress(psycopg.Error):
            row = self._db.execute(
                "SELECT holder, epoch, expires_at - clock_timestamp() FROM leases WHERE shard = %s",
                (shard,)).fetchone()
            if row is not None:
                return f"{row[0]} (epoch {row[1]}, expires in {row[2].total_seconds():.1f} s)"
        return "nobody"

    # -- holding -------------------------------------------------------------------------------

    def claims(self) -> list[tuple[str, int]]:
        if self.lost.is_set():
            raise LeaseLost(self.lost_reason or "the lease is lost")
        with self._state:
            return list(self._epochs.items())

    def fenced(self, reason: str) -> None:
        self._lose(reason)

    def valid(self) -> bool:
        """Still certainly held: not lost, and the local deadline not passed."""
        if self.lost.is_set():
            return False
        with self._state:
            held = bool(self._epochs) and self._monotonic() < self._valid_until
        if not held and self._epochs:
            self._lose(f"lease not renewed within {self.expiry_s:g} s")
        return held

    def epochs(self) -> dict[str, int]:
        with self._state:
            return dict(self._epochs)

    def epoch_of(self, tile: str) -> int | None:
        """The epoch of the held lease whose shard covers ``tile`` (None: none does)."""
        with self._state:
            return next((epoch for shard, epoch in self._epochs.items()
                         if shard == ALL_REGIONS or tile.startswith(shard)), None)

    def _lose(self, reason: str) -> None:
        if not self.lost.is_set():
            self.lost_reason = reason
            log.info("lease lost: %s", reason)  # the worker says so, and what it does next
            self.lost.set()

    def _renew_loop(self) -> None:
        while not self._stop.wait(self.renewal_interval_s):
            if self.lost.is_set():
                return
            self.renew()

    def renew(self) -> bool:
        """Extend every lease once; False (and ``lost`` set where it is gone) if any was not extended."""
        started = self._monotonic()
        if not self.epochs():
            return True
        if not self.valid():
            return False
        extended = 0
        for shard, epoch in self.epochs().items():
            try:
                with self._db_lock:
                    row = self._db.execute(
                        "UPDATE leases SET expires_at = clock_timestamp() + %s * interval '1 second' "
                        "WHERE shard = %s AND epoch = %s AND holder = %s RETURNING epoch",
                        (self.expiry_s, shard, epoch, self.holder)).fetchone()
            except psycopg.Error as exc:
                log.warning("lease renewal on shard %s failed: %s", shard, exc)
                self._reconnect()
                continue  # retried next round; valid() ends the lease at the local deadline
            if row is None:
                self._lose(f"shard {shard}: lease epoch {epoch} taken over by {self.current(shard)}")
                return False
            if epoch not in self._session_locked:  # a new connection: its lock went with the old one
                with self._db_lock, contextlib.suppress(psycopg.Error):
                    self._lock_holder(epoch)
            extended += 1
        if extended < len(self._epochs):
            return False
        with self._state:
            self._valid_until = started + self.expiry_s
        return True

    def _reconnect(self) -> None:
        with self._db_lock:
            if self._db.closed or self._db.broken:
                self._session_locked.clear()
                with contextlib.suppress(StateError):
                    self._db = postgres_database.connect(self.dsn, "lease store")

    # -- letting go ----------------------------------------------------------------------------

    def release(self) -> None:
        """Stop renewing and, if still held, expire the leases now (a standby takes over at once)."""
        self._stop.set()
        if self._renewer is not None:
            self._renewer.join(timeout=10.0)
            self._renewer = None
        if not self.lost.is_set():
            for shard, epoch in self.epochs().items():
                with self._db_lock, contextlib.suppress(psycopg.Error):
                    self._db.execute("UPDATE leases SET expires_at = '-infinity' "
                                     "WHERE shard = %s AND epoch = %s AND holder = %s",
                                     (shard, epoch, self.holder))
        with self._db_lock, contextlib.suppress(psycopg.Error):
            for epoch in self._session_locked:
                self._db.execute(f"SELECT pg_advisory_unlock(%s, {_EPOCH_KEY})", (_HOLDER_LOCKS, epoch))
        self._session_locked.clear()
        with self._state:
            self._epochs.clear()

    def close(self) -> None:
        self.release()
        with self._db_lock, contextlib.suppress(psycopg.Error):
            self._db.close()
