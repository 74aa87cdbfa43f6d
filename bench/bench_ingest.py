"""Acknowledged ingestion round trips on loopback: vehicle -> router -> worker (+ tile store) -> reply.

One process: a zenoh router, a ``TileWorker`` (classical fuser) and vehicles as client
sessions. Prints the acknowledgement latency (p50/p90/max) and acknowledged batches per
second for one vehicle sending one batch at a time and for ``--vehicles`` sending at once
(their batches share the worker's group commits), with the durable store
(``synchronous=FULL``) and without a store (in-memory acknowledgement).

Run: ``.venv/bin/python bench/bench_ingest.py [--batches 200] [--vehicles 8]``.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from smoke import add_smoke_flag, parse_args

from egcvmap_stream.domain import ElementClass, MapElement, TripBatch
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.keyexpr import ingest_key
from egcvmap_stream.store import TileStore
from egcvmap_stream.tiles import TileFrame, tile_of
from egcvmap_stream.transport.queries import wait_queryable
from egcvmap_stream.transport.session import (
    ANY_LOOPBACK_PORT,
    SessionConfig,
    listen_port,
    loopback_endpoint,
    open_session,
)
from egcvmap_stream.updater import TriggerConfig, UpdaterConfig, WindowConfig
from egcvmap_stream.vehicle import VehiclePublisher
from egcvmap_stream.worker.config import WorkerConfig
from egcvmap_stream.worker.service import TileWorker

TILE = tile_of(11.5755, 48.1372)


def make_batch(i: int, vehicle: str, rng: np.random.Generator) -> TripBatch:
    """Three dividers of 20 points, captured an hour ago (newer than the window's oldest)."""
    frame = TileFrame(TILE)
    elements = []
    for y in (-3.5, 0.0, 3.5):
        pts = np.column_stack([np.linspace(-28, 28, 20), np.full(20, y)]) + rng.normal(0, 0.05, (20, 2))
        elements.append(MapElement(ElementClass.LANE_DIVIDER, frame.to_lonlat(pts), 0.9))
    return TripBatch(vehicle, f"t{i:06d}", TILE, time.time_ns() - 3_600_000_000_000, tuple(elements))


def run(endpoint: str, store: TileStore | None, batches: int, vehicles: int) -> list[str]:
    # A long debounce keeps fusion out of the measurement: this times ingestion only.
    config = UpdaterConfig(window=WindowConfig(max_trips=10, seen_capacity=100_000),
                           triggers=TriggerConfig(debounce_ns=60 * 10**9, max_pending_trips=10**6,
                                                  max_staleness_ns=60 * 10**9))
    lines = []
    with open_session(SessionConfig.client([endpoint])) as worker_session, \
            TileWorker(worker_session, WorkerConfig("bench", metrics_interval_s=0.0), config,
                       ClassicalFuser(), store=store):
        sessions = [open_session(SessionConfig.client([endpoint])) for _ in range(vehicles)]
        try:
            assert wait_queryable(sessions[0], ingest_key(TILE), 10.0)
            for n_vehicles in (1, vehicles):
                latencies: list[float] = []
                lock = threading.Lock()

                def send(index: int, n_vehicles: int = n_vehicles, out: list[float] = latencies,
                         lock: threading.Lock = lock) -> None:
                    rng = np.random.default_rng(index)
                    with VehiclePublisher(sessions[index]) as vehicle:
                        for i in range(batches // n_vehicles):
                            batch = make_batch(i, f"v{n_vehicles}-{index}", rng)
                            start = time.perf_counter()
                            ack = vehicle.publish_batch_acked(batch, retries=0, timeout_s=10.0)
                            elapsed = time.perf_counter() - start
                            assert ack.delivered, ack
                            with lock:
                                out.append(elapsed)

                threads = [threading.Thread(target=send, args=(i,)) for i in range(n_vehicles)]
                start = time.perf_counter()
                for t in threads:
                    t.start()
                for t in threads:
                    t.join()
                wall = time.perf_counter() - start
                ms = sorted(x * 1e3 for x in latencies)
                lines.append(f"{n_vehicles:2d} vehicle(s): ack p50 {statistics.median(ms):6.2f} ms, "
                             f"p90 {ms[int(0.9 * len(ms))]:6.2f} ms, max {ms[-1]:7.2f} ms, "
                             f"{len(ms) / wall:6.0f} acks/s (n={len(ms)})")
        finally:
            for s in sessions:
                s.close()
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, default=200)
    parser.add_argument("--vehicles", type=int, default=8)
    add_smoke_flag(parser, batches=10, vehicles=2)
    args = parse_args(parser)
    with open_session(SessionConfig.router(listen=[ANY_LOOPBACK_PORT])) as router:
        endpoint = loopback_endpoint(listen_port(router))
        with tempfile.TemporaryDirectory() as tmp, TileStore.in_dir(Path(tmp)) as store:
            for line in run(endpoint, store, args.batches, args.vehicles):
                print(f"durable store (synchronous=FULL), {line}")
        for line in run(endpoint, None, args.batches, args.vehicles):
            print(f"no store (in memory),              {line}")


if __name__ == "__main__":
    main()
