"""Record a worker loop run on a virtual clock: recordings without zenoh or waiting.

The real ``WorkerLoop`` (inline fusion, a ``FakeClock``) takes timed trip payloads and
records exactly what a live worker records; between inputs the clock moves in steps of
``tick_ns`` while the loop has work. Benchmarks use it for long recordings, tests for
recordings with chosen timing (fusion at the poll's time: ``fused`` events carry the poll's
``now_ns``).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

from egcvmap_stream.fusion.base import Fuser
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.ratelimit import RateLimitConfig
from egcvmap_stream.recording import RecordingWriter
from egcvmap_stream.replay.recorder import WorkerRecording, run_metadata
from egcvmap_stream.testing import FakeClock
from egcvmap_stream.transport.subscribers import Received
from egcvmap_stream.updater.tile_updater import UpdaterConfig
from egcvmap_stream.worker.config import WorkerConfig
from egcvmap_stream.worker.loop import WorkerLoop
from egcvmap_stream.worker.outbox import list_outbox


def record_virtual_run(
    path: str | Path,
    inputs: Iterable[tuple[int, str, bytes]],
    *,
    updater_config: UpdaterConfig,
    fuser: Fuser,
    fuser_name: str,
    fuser_options: dict[str, Any] | None = None,
    worker_id: str = "virtual",
    rate_limit: RateLimitConfig | None = None,
    tick_ns: int = 50_000_000,
    drain_ns: int = 10_000_000_000,
) -> int:
    """Feed ``(time_ns, key, payload)`` (time-ordered) to a worker loop; returns versions published.

    After the last input the clock runs on for at most ``drain_ns`` while fusions are due.
    """
    config = WorkerConfig(worker_id=worker_id, metrics_interval_s=0.0)
    metadata = run_metadata(config.to_metadata(), updater_config, fuser_name, fuser_options or {}, fuser,
                            rate_limit)
    outbox, sent = list_outbox()
    clock: FakeClock | None = None
    with RecordingWriter(path, metadata=metadata, fsync=False) as writer:
        recording = WorkerRecording(writer)
        loop: WorkerLoop | None = None
        for t, key, payload in inputs:
            if loop is None or clock is None:
                clock = FakeClock(t)
                loop = WorkerLoop(config, updater_config, fuser, outbox, clock=clock, recorder=recording,
                                  inline_fusion=True,
                                  rate_limiter=rate_limit.build() if rate_limit is not None else None)
            while not loop.idle() and clock.now_ns() + tick_ns < t:
                clock.advance(tick_ns)
                loop.step()
            clock.set(max(t, clock.now_ns()))
            loop.offer(Received(key, payload, None, clock.now_ns()))
            loop.step()
        if loop is not None and clock is not None:
            end_ns = clock.now_ns() + drain_ns
            while not loop.idle() and clock.now_ns() < end_ns:
                clock.advance(tick_ns)
                loop.step()
            loop.close()
    return sum(1 for _, _, kind in sent if kind == MessageKind.TILE_UPDATE)
