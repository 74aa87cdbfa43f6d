"""Replay a recording: ``check_recording`` (offline, exact), ``republish`` (live, timed).

Both read many files in log-time order with topic and time filters
(``recording.read_messages``); a ``Progress`` prints a ``\\r`` counter to a stream.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.fusion.base import Fuser
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.recording import (
    RecordedMessage,
    RecordingError,
    expand_paths,
    read_messages,
    read_metadata,
)
from egcvmap_stream.recording.completeness import CORRUPT, Completeness, assess
from egcvmap_stream.replay.check import CheckResult, Replayer
from egcvmap_stream.replay.recorder import RecordedRun

log = logging.getLogger(__name__)


class Progress:
    """``\\r<n> messages, <s> s recorded, <rate> msg/s`` on ``stream``, at most every ``every_s``."""

    def __init__(self, stream: IO[str] | None, every_s: float = 0.5) -> None:
        self._stream = stream
        self._every_s = every_s
        self._started = time.monotonic()
        self._last = 0.0
        self._count = 0
        self._first_ns: int | None = None
        self._last_ns: int | None = None

    def wrap(self, messages: Iterable[RecordedMessage]) -> Iterator[RecordedMessage]:
        for message in messages:
            self._count += 1
            self._first_ns = message.log_time_ns if self._first_ns is None else self._first_ns
            self._last_ns = message.log_time_ns
            now = time.monotonic()
            if self._stream is not None and now - self._last >= self._every_s:
                self._last = now
                self._show(now)
            yield message

    @property
    def recorded_s(self) -> float:
        if self._first_ns is None or self._last_ns is None:
            return 0.0
        return (self._last_ns - self._first_ns) / 1e9

    @property
    def wall_s(self) -> float:
        return time.monotonic() - self._started

    def _show(self, now: float) -> None:
        assert self._stream is not None
        wall = max(now - self._started, 1e-9)
        self._stream.write(f"\r{self._count} messages, {self.recorded_s:.1f} s recorded, "
                           f"{self._count / wall:.0f} msg/s, {self.recorded_s / wall:.1f}x")
        self._stream.flush()

    def done(self) -> None:
        if self._stream is not None:
            self._show(time.monotonic())
            self._stream.write("\n")
            self._stream.flush()


def build_fuser(run: RecordedRun) -> Fuser:
    """The fuser the recording names, with its recorded options.

    A learned run recorded without a checkpoint ran the default of its day: the shipped
    checkpoint with the recorded weights is the one it ran, whichever is the default now.
    """
    from egcvmap_stream.fusers import make_fuser

    options = dict(run.fuser_options)
    if run.fuser_name == "learned" and "checkpoint_path" not in options:
        from egcvmap_stream.weights import shipped_checkpoint_with_weights

        shipped = shipped_checkpoint_with_weights(run.weights_sha256)
        if shipped is not None:
            options["checkpoint_path"] = shipped
    return make_fuser(run.fuser_name, **options)


@dataclass(frozen=True, slots=True)
class CheckRun:
    result: CheckResult
    run: RecordedRun
    wall_s: float
    completeness: Completeness


class NotReplayable(RecordingError):
    """A recording with a damaged record, or none at all: not replayed (``completeness`` says why)."""

    def __init__(self, completeness: Completeness) -> None:
        super().__init__("; ".join(completeness.problems))
        self.completeness = completeness


def check_recording(
    paths: Sequence[str | Path],
    *,
    topics: Sequence[str] | None = None,
    end_ns: int | None = None,
    overrides: Mapping[str, Any] | None = None,
    progress: IO[str] | None = None,
    make_fuser: Callable[[RecordedRun], Fuser] = build_fuser,
    allow_uncounted: bool = False,
) -> CheckRun:
    """Replay ``paths`` through the updater core and compare with what they recorded.

    ``topics``: key expressions; select whole tiles (all of a tile's keys and its fusion
    decisions), since tiles replay independently. ``end_ns``: stop before this log time.
    Several workers' recordings (disjoint regions, one configuration) replay together.
    ``overrides``: configuration fields to change (``{"tolerance.tolerance_floor_m": 0.3}``),
    to see what a change would do to the recorded run (it diverges). Raises
    ``InvalidMessage`` when the recording cannot be replayed here (no worker metadata, a
    resumed worker, another model id). First the files are held against their counts
    (``recording.completeness``; ``allow_uncounted`` for recordings made before files were
    counted): a damaged one, or one without any message, raises ``NotReplayable``; an
    incomplete one is replayed as far as it goes, and ``completeness`` says what is missing.
    """
    files = expand_paths(paths)
    if not files:
        raise InvalidMessage("files", "no recording given")
    completeness = assess(files, allow_uncounted=allow_uncounted)
    if completeness.status == CORRUPT or completeness.messages == 0:
        raise NotReplayable(completeness)
    run = RecordedRun.combined([RecordedRun.from_metadata(read_metadata([f]), overrides) for f in files])
    replayer = Replayer(run, make_fuser(run))
    meter = Progress(progress)
    started = time.perf_counter()
    result = replayer.feed_all(meter.wrap(read_messages(paths, topics=topics, end_ns=end_ns)))
    wall_s = time.perf_counter() - started
    if progress is not None:
        meter.done()
    return CheckRun(result, run, wall_s, completeness)


def _trips_key_of(topic: str) -> str | None:
    """The trips key a recorded batch is put on again: its own, or for an acknowledged batch
    (recorded on its tile's ingest key) that tile's trips key; None for any other topic."""
    from egcvmap_stream.keyexpr import KeyKind, parse_tile_from_key, trips_key

    if "/trips/" in topic:
        return topic
    try:
        return trips_key(parse_tile_from_key(topic, KeyKind.INGEST))
    except InvalidMessage:
        return None


def republish(
    paths: Sequence[str | Path],
    connect: Sequence[str],
    *,
    topics: Sequence[str] | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
    speed: float | None = 1.0,
    match_timeout_s: float = 5.0,
    progress: IO[str] | None = None,
    linger_s: float = 1.0,
) -> int:
    """Put the recorded trip payloads again, on their trips keys, with their relative timing.

    ``speed``: recorded seconds per wall second (``None``: as fast as possible). Each key's
    publisher uses BLOCK congestion control and waits up to ``match_timeout_s`` for a
    subscriber before its first put. The session stays open ``linger_s`` after the last
    put (``KeyedPublisher``: closing at once may lose what zenoh still holds queued).
    Returns how many payloads were put.
    """
    from egcvmap_stream.transport.publishers import KeyedPublisher
    from egcvmap_stream.transport.session import SessionConfig, open_session

    messages = read_messages(paths, topics=topics, kinds=(MessageKind.TRIP_BATCH,), start_ns=start_ns,
                             end_ns=end_ns)
    meter = Progress(progress)
    sent = 0
    with open_session(SessionConfig.client(list(connect))) as session:
        publisher = KeyedPublisher(session, match_timeout_s=match_timeout_s, linger_s=linger_s)
        try:
            first_ns: int | None = None
            started = time.monotonic()
            for message in meter.wrap(messages):
                key = _trips_key_of(message.topic)
                if key is None:
                    continue
                first_ns = message.log_time_ns if first_ns is None else first_ns
                if speed is not None:
                    delay = started + (message.log_time_ns - first_ns) / 1e9 / speed - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                publisher.put(key, message.payload, attachment=MessageKind.TRIP_BATCH.encode())
                sent += 1
        finally:
            publisher.close()
    if progress is not None:
        meter.done()
    return sent
