"""Convert a recording to a Rerun ``.rrd`` file: ``egcvmap replay FILE.mcap --rerun OUT.rrd``.

Reads the recording in log-time order (``recording.read_messages``, with its topic and time
filters) and logs every tile update, tile diff and trip batch at its MCAP log time through
``viewer.rerun_log.RerunMapLogger`` (entity paths and frames are documented there). Trip
batches are drawn as received on the trips and ingest keys, whether the worker accepted
them or not; payloads that do not decode are counted and left out. ``tile_update``
payloads on ``state`` keys are query replies repeating an update already recorded on its
``update`` key, so only the latter are drawn. Needs the ``rerun`` extra.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from egcvmap_stream import codec
from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.recording import read_messages
from egcvmap_stream.replay.runner import Progress
from egcvmap_stream.viewer.rerun_log import Frame, RerunMapLogger

_KINDS = (MessageKind.TRIP_BATCH, MessageKind.TILE_UPDATE, MessageKind.TILE_DIFF)


@dataclass(frozen=True, slots=True)
class RerunConversion:
    """What a conversion logged: counts per kind, undecodable payloads, and its wall time."""

    out: Path
    updates: int
    diffs: int
    trip_batches: int
    undecodable: int
    recorded_s: float
    wall_s: float

    @property
    def logged(self) -> int:
        return self.updates + self.diffs + self.trip_batches

    @property
    def messages_per_s(self) -> float:
        return self.logged / self.wall_s if self.wall_s > 0 else float("inf")


def convert_to_rerun(
    paths: Sequence[str | Path],
    out: str | Path,
    *,
    frame: Frame = "region",
    topics: Sequence[str] | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
    progress: IO[str] | None = None,
) -> RerunConversion:
    """Write the updates, diffs and trip batches of ``paths`` into the ``.rrd`` file ``out``."""
    out = Path(out)
    names = ", ".join(Path(p).name for p in paths)
    meter = Progress(progress)
    undecodable = 0
    started = time.perf_counter()
    with RerunMapLogger(out, frame=frame, recording_name=names) as logger:
        messages = read_messages(paths, topics=topics, kinds=_KINDS, start_ns=start_ns, end_ns=end_ns)
        for message in meter.wrap(messages):
            try:
                if message.kind == MessageKind.TILE_UPDATE:
                    if message.topic.endswith("/update"):
                        logger.log_update(codec.decode_tile_update(message.payload), message.log_time_ns)
                elif message.kind == MessageKind.TILE_DIFF:
                    logger.log_diff(codec.decode_tile_diff(message.payload), message.log_time_ns)
                else:
                    logger.log_trip_batch(codec.decode_trip_batch(message.payload), message.log_time_ns)
            except InvalidMessage:
                undecodable += 1
    wall_s = time.perf_counter() - started
    if progress is not None:
        meter.done()
    stats = logger.stats
    return RerunConversion(out, stats.updates, stats.diffs, stats.trip_batches, undecodable,
                           meter.recorded_s, wall_s)
