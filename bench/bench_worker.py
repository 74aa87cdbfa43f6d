"""Tile worker figures through real zenoh on loopback: latency, throughput, memory, scale-out.

Sections (``--only NAME`` runs one):

* ``latency``: one worker process (fusion at once: debounce 0), a vehicle and an update
  subscriber in this process. Each tile's window is filled with 10 trips first; then every
  further trip batch is put and timed until the update naming it arrives. p50/p99 per fuser.
* ``throughput``: one worker process (debounce 50 ms, fuse after 5 new trips), a burst of
  simulated districts' batches put as fast as possible; time from the first put to the
  worker's last publication (``last_publish_ns``), so fusion backlog counts.
* ``memory``: the worker loop in this process (inline fusion, no zenoh) fed the same
  districts; resident memory added per tile held (window + state), and the encoded state
  (measured from after the compiled kernels are loaded, as a worker does before serving).
* ``scaleout``: the same stream over 4 regions served by 1, 2 and 4 worker processes.
* ``sustained``: one worker process as in ``throughput`` (default trigger: debounce 50 ms,
  fuse after 5 new trips), its tiles' windows filled first with each district's first 10
  trips (not timed); then the remaining trips as one burst, so that every fusion is of a
  full window. Reports batches/s of wall clock and per second of the worker's CPU time (all
  its threads, from ``/proc``), the capacity of one core with full windows.

Run: ``.venv/bin/python bench/bench_worker.py`` (about 3-5 minutes on 2 busy cores).
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import os
import statistics
import subprocess
import sys
import threading
import time
from collections import defaultdict

import msgpack
from smoke import add_smoke_flag, parse_args

from egcvmap_stream import codec
from egcvmap_stream.domain import Trip, TripBatch
from egcvmap_stream.errors import EgcvmapError
from egcvmap_stream.fusers import make_fuser
from egcvmap_stream.keyexpr import metrics_key, trips_key, update_key
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.sim import DistrictConfig, simulate_district
from egcvmap_stream.tiles import TileFrame, region_of, split_trip, tile_xy_to_quadkey
from egcvmap_stream.transport.publishers import KeyedPublisher
from egcvmap_stream.transport.queries import get_replies
from egcvmap_stream.transport.session import (
    ANY_LOOPBACK_PORT,
    SessionConfig,
    listen_port,
    loopback_endpoint,
    open_session,
)
from egcvmap_stream.updater import TriggerConfig, WindowConfig
from egcvmap_stream.updater.tile_updater import UpdaterConfig
from egcvmap_stream.worker.config import WorkerConfig
from egcvmap_stream.worker.loop import WorkerLoop

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: Tile column 64 of a z12 region; region j is 128 tiles further east.
BASE_X, BASE_Y = 279_040 + 64, 181_600


def districts(n: int, regions: int, trips: int, seed0: int = 100) -> list[list[Trip]]:
    """``n`` 3x3 districts, spread round-robin over ``regions`` z12 regions; trips re-timed to now."""
    out = []
    now = time.time_ns() - 3_600 * 10**9
    for i in range(n):
        region, slot = i % regions, i // regions
        frame = TileFrame(tile_xy_to_quadkey(BASE_X + 128 * region + 4 * slot, BASE_Y)).frame
        d = simulate_district(seed0 + i, DistrictConfig(centre_lon=frame.lon0, centre_lat=frame.lat0,
                                                        n_trips=trips, change_at_fraction=None))
        out.append([dataclasses.replace(t, captured_at_ns=now + k * 10**6) for k, t in enumerate(d.trips)])
    return out


def interleave(groups: list[list[Trip]]) -> list[Trip]:
    return [t for batch in zip(*groups, strict=False) for t in batch]


def encoded_batches(trips: list[Trip]) -> list[tuple[str, bytes, TripBatch]]:
    return [(trips_key(b.tile), codec.encode_trip_batch(b), b) for t in trips for b in split_trip(t)]


class WorkerProcess:
    def __init__(self, endpoint: str, worker_id: str, regions: list[str], fuser: str, debounce_ms: float,
                 max_pending: int, checkpoint: str | None = None) -> None:
        args = [sys.executable, "-m", "egcvmap_stream.cli", "worker", "--connect", endpoint, "--worker-id",
                worker_id, "--fuser", fuser, "--debounce-ms", str(debounce_ms), "--max-pending-trips",
                str(max_pending), "--metrics-interval", "0", "--queue-capacity", "100000"]
        for r in regions:
            args += ["--region", r]
        if checkpoint is not None:
            args += ["--checkpoint", checkpoint]
        self.worker_id = worker_id
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     cwd=ROOT)
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            if "serving" in line:
                break
        else:
            raise RuntimeError(f"worker {worker_id} exited: {self.proc.wait()}")
        self.lines: list[str] = []
        threading.Thread(target=lambda: self.lines.extend(self.proc.stdout or ()), daemon=True).start()

    def check_alive(self) -> None:
        if self.proc.poll() is not None:
            raise RuntimeError(f"worker {self.worker_id} exited {self.proc.returncode}: {self.lines[-10:]}")

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=30)


def worker_metrics(session, worker_id: str) -> dict:
    replies = get_replies(session, metrics_key(worker_id), timeout_s=10.0).replies
    return msgpack.unpackb(replies[0].payload) if replies else {}


def wait_done(session, processes: list[WorkerProcess], expected: int, timeout_s: float = 300.0) -> list[dict]:
    """Poll until every batch is accepted and nothing is queued, fusing or pending."""
    workers = [p.worker_id for p in processes]
    deadline = time.monotonic() + timeout_s
    ms: list[dict] = []
    while time.monotonic() < deadline:
        for process in processes:
            process.check_alive()
        ms = [worker_metrics(session, w) for w in workers]
        if all(ms):
            accepted = sum(m["counters"].get("accepted", 0) + sum(
                v for k, v in m["counters"].items() if k.startswith("rejected.")) for m in ms)
            idle = all(m["gauges"].get(g, 1) == 0 for m in ms
                       for g in ("queue_depth", "fusions_in_flight", "pending_tiles"))
            if accepted >= expected and idle:
                return ms
        time.sleep(0.2)
    raise TimeoutError(f"workers did not finish: {ms}")


def bench_latency(endpoint: str, session, fusers: list[str], n_measured: int, checkpoint: str | None) -> None:
    trips = districts(1, 1, 10 + n_measured, seed0=7)[0]
    per_tile: dict[str, list[TripBatch]] = defaultdict(list)
    for t in trips:
        for b in split_trip(t):
            per_tile[b.tile].append(b)
    tile = max(per_tile, key=lambda q: (len(per_tile[q]), q))
    for fuser in fusers:
        weights = checkpoint if fuser == "learned" else None
        try:
            make_fuser(fuser, **({} if weights is None else {"checkpoint_path": weights}))
        except (ImportError, EgcvmapError) as exc:
            print(f"latency [{fuser}]: not available ({exc})")
            continue
        latency_for(endpoint, session, fuser, tile, per_tile[tile], weights)


def latency_for(endpoint: str, session, fuser: str, tile: str, batches: list[TripBatch],
                checkpoint: str | None) -> None:
    """Put batches one at a time; time each until the update naming its trip arrives."""
    worker = WorkerProcess(endpoint, f"lat-{fuser}", [region_of(tile)], fuser, debounce_ms=0,
                           max_pending=1, checkpoint=checkpoint)
    arrived: dict[str, float] = {}
    cond = threading.Condition()

    def on_update(sample) -> None:
        update = codec.decode_tile_update(sample.payload.to_bytes())
        t = time.perf_counter()
        with cond:
            for trip_id in update.trip_ids:
                arrived.setdefault(trip_id, t)
            cond.notify_all()

    sub = session.declare_subscriber(update_key(tile), on_update)
    pub = KeyedPublisher(session, match_timeout_s=5.0)
    latencies = []
    tag = f"{fuser}-{time.time_ns()}"
    for i, batch in enumerate(batches):
        trip_id = f"{batch.trip_id}-{tag}"
        payload = codec.encode_trip_batch(dataclasses.replace(batch, trip_id=trip_id))
        t0 = time.perf_counter()
        pub.put(trips_key(tile), payload)
        with cond:
            assert cond.wait_for(lambda t=trip_id: t in arrived, timeout=30.0), "no update"
        if i >= 10:
            latencies.append((arrived[trip_id] - t0) * 1e3)
    fusion = worker_metrics(session, worker.worker_id)["histograms"]["fusion_ms"]
    sub.undeclare()
    pub.close()
    worker.stop()
    latencies.sort()
    p99 = latencies[min(len(latencies) - 1, int(0.99 * len(latencies)))]
    print(f"latency [{fuser}] tile {tile}: {len(latencies)} trips after a full 10-trip window, "
          f"{statistics.mean(len(b.elements) for b in batches):.0f} elements/batch: trip-to-update "
          f"p50 {statistics.median(latencies):.1f} ms, p99 {p99:.1f} ms, max {latencies[-1]:.1f} ms; "
          f"worker fusion p50 {fusion['p50_ms']:.1f} ms p99 {fusion['p99_ms']:.1f} ms")


def run_stream(endpoint: str, session, n_workers: int, regions: list[str],
               stream: list[tuple[str, bytes, TripBatch]], label: str, fuser: str = "classical",
               checkpoint: str | None = None) -> float:
    assignment = {r: i % n_workers for i, r in enumerate(regions)}
    workers = [WorkerProcess(endpoint, f"{label}-{i}", [r for r, w in assignment.items() if w == i],
                             fuser, debounce_ms=50, max_pending=5, checkpoint=checkpoint)
               for i in range(n_workers)]
    pub = KeyedPublisher(session, match_timeout_s=5.0)
    for key in sorted({k for k, _, _ in stream}):
        pub.publisher(key)  # declared and matched up front: the timed part is the stream
    start_ns = time.time_ns()
    for key, payload, _ in stream:
        pub.put(key, payload)
    put_s = (time.time_ns() - start_ns) / 1e9
    ms = wait_done(session, workers, len(stream))
    end_ns = max(m["gauges"]["last_publish_ns"] for m in ms)
    seconds = (end_ns - start_ns) / 1e9
    fused = sum(m["counters"].get("fused", 0) for m in ms)
    t2u = [m["histograms"]["trip_to_update_ms"] for m in ms]
    pub.close()
    for w in workers:
        w.stop()
    trips = len({b.trip_id for _, _, b in stream})
    tiles = len({b.tile for _, _, b in stream})
    print(f"{label} [{n_workers} worker(s), {fuser}]: {len(stream)} batches ({trips} trips, {tiles} tiles) "
          f"put in {put_s:.2f} s, last update after {seconds:.2f} s: "
          f"{len(stream) / seconds:.0f} batches/s = {trips / seconds:.1f} trips/s; {fused} fusions "
          f"({len(stream) / max(fused, 1):.1f} batches each); trip-to-update p50 "
          f"{max(h['p50_ms'] for h in t2u):.0f} ms p99 {max(h['p99_ms'] for h in t2u):.0f} ms")
    return len(stream) / seconds


def process_cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process, all its threads (Linux ``/proc``)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_sustained(endpoint: str, session, groups: list[list[Trip]], fuser: str, checkpoint: str | None,
                  prefill_trips: int = 10) -> None:
    """Fill every window, then time a burst in which every fusion is of a full window."""
    if min(len(g) for g in groups) <= prefill_trips:
        raise SystemExit(f"error: --trips must exceed --fill-trips ({prefill_trips})")
    prefill = encoded_batches(interleave([g[:prefill_trips] for g in groups]))
    burst = encoded_batches(interleave([g[prefill_trips:] for g in groups]))
    regions = sorted({region_of(b.tile) for _, _, b in prefill + burst})
    worker = WorkerProcess(endpoint, "sustained", regions, fuser, debounce_ms=50, max_pending=5,
                           checkpoint=checkpoint)
    pub = KeyedPublisher(session, match_timeout_s=5.0)
    for key in sorted({k for k, _, _ in prefill + burst}):
        pub.publisher(key)
    for key, payload, _ in prefill:
        pub.put(key, payload)
    before = wait_done(session, [worker], len(prefill))[0]
    cpu0 = process_cpu_s(worker.proc.pid)
    start_ns = time.time_ns()
    for key, payload, _ in burst:
        pub.put(key, payload)
    after = wait_done(session, [worker], len(prefill) + len(burst))[0]
    cpu_s = process_cpu_s(worker.proc.pid) - cpu0
    seconds = (after["gauges"]["last_publish_ns"] - start_ns) / 1e9
    fused = after["counters"].get("fused", 0) - before["counters"].get("fused", 0)
    pub.close()
    worker.stop()
    print(f"sustained [{fuser}]: windows filled with {prefill_trips} trips per district "
          f"({len(prefill)} batches), then {len(burst)} batches in {seconds:.2f} s: "
          f"{len(burst) / seconds:.0f} batches/s of wall clock; worker CPU {cpu_s:.2f} s: "
          f"{len(burst) / cpu_s:.0f} batches per CPU second; {fused} fusions "
          f"({len(burst) / max(fused, 1):.1f} batches each, "
          f"{1e3 * cpu_s / max(fused, 1):.1f} ms of CPU per fusion including its batches' ingest)")


class DiffSizes:
    """An outbox that keeps the size of each published diff only: what was published is the
    network's, not the tiles' (holding every payload would count them against the tiles)."""

    def __init__(self) -> None:
        self.diff_bytes: list[int] = []

    def publish(self, key: str, payload: bytes, kind: str) -> None:
        if kind == MessageKind.TILE_DIFF:
            self.diff_bytes.append(len(payload))


def bench_memory(groups: list[list[Trip]]) -> None:
    outbox = DiffSizes()
    config = UpdaterConfig(window=WindowConfig(max_trips=10), triggers=TriggerConfig(debounce_ns=0))
    loop = WorkerLoop(WorkerConfig("mem", metrics_interval_s=0.0, queue_capacity=10**6), config,
                      make_fuser("classical"), outbox, inline_fusion=True)
    from egcvmap_stream.geometry.kernels import warm_up
    from egcvmap_stream.transport.subscribers import Received

    stream = encoded_batches(interleave(groups))
    # What a worker loads once before serving (compiled kernels and decoding) is not the tiles'.
    warm_up()
    codec.decode_trip_batch(stream[0][1])
    gc.collect()
    before = _rss_bytes()
    n = 0
    for key, payload, _ in stream:
        loop.offer(Received(key, payload, None, time.time_ns()))
        n += 1
        if n % 500 == 0:
            while loop.inbox.depth() or not loop.idle():
                loop.step(0.0)
    while loop.inbox.depth() or not loop.idle():
        loop.step(0.01)
    gc.collect()
    held = _rss_bytes() - before
    tiles = len(loop.tiles())
    states = [len(loop.history.answer(t, None)[0][1]) for t in loop.tiles()]
    diffs = outbox.diff_bytes
    per_tile = held / tiles
    print(f"memory: {tiles} tiles held ({n} batches, 10-trip windows): +{held / 2**20:.1f} MiB resident = "
          f"{per_tile / 2**10:.0f} KiB per tile -> {per_tile * 10_000 / 2**30:.2f} GiB for 10,000 tiles; "
          f"encoded state {statistics.mean(states) / 2**10:.1f} KiB/tile (max {max(states) / 2**10:.1f}), "
          f"diff {statistics.mean(diffs) / 2**10:.2f} KiB mean")
    loop.close()


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=("latency", "throughput", "memory", "scaleout", "sustained"),
                        default=None)
    parser.add_argument("--fusers", default="classical,learned")
    parser.add_argument("--checkpoint", default=None, help="weights for the learned fuser (default: shipped)")
    parser.add_argument("--stream-fuser", default="classical", help="fuser of the throughput/scale-out runs")
    parser.add_argument("--latency-trips", type=int, default=40)
    parser.add_argument("--districts", type=int, default=8, help="3x3 districts in the throughput streams")
    parser.add_argument("--trips", type=int, default=40, help="trips per district")
    parser.add_argument("--fill-trips", type=int, default=10,
                        help="trips per district that fill the windows before the sustained burst")
    add_smoke_flag(parser, fusers="classical", latency_trips=3, districts=1, trips=3, fill_trips=2)
    args = parse_args(parser)
    wanted = [args.only] if args.only else ["latency", "throughput", "memory", "scaleout", "sustained"]
    with open_session(SessionConfig.router(listen=[ANY_LOOPBACK_PORT])) as router:
        endpoint = loopback_endpoint(listen_port(router))
        with open_session(SessionConfig.client([endpoint])) as session:
            if "latency" in wanted:
                bench_latency(endpoint, session, args.fusers.split(","), args.latency_trips, args.checkpoint)
            if {"throughput", "memory", "scaleout", "sustained"} & set(wanted):
                groups = districts(args.districts, 4, args.trips)
                regions = sorted({region_of(b.tile) for t in interleave(groups) for b in split_trip(t)})
            if "memory" in wanted:
                bench_memory(groups)
            if "throughput" in wanted or "scaleout" in wanted:
                stream = encoded_batches(interleave(groups))
                rates = {}
                for n in ([1] if "scaleout" not in wanted else [1, 2, 4]):
                    weights = args.checkpoint if args.stream_fuser == "learned" else None
                    rates[n] = run_stream(endpoint, session, n, regions, stream, f"stream-{n}",
                                          args.stream_fuser, weights)
                if len(rates) > 1:
                    print("scale-out throughput ratio vs 1 worker: "
                          + ", ".join(f"{n} workers {r / rates[1]:.2f}x" for n, r in rates.items()))
            if "sustained" in wanted:
                run_sustained(endpoint, session, groups, args.stream_fuser,
                              args.checkpoint if args.stream_fuser == "learned" else None, args.fill_trips)
    return 0


if __name__ == "__main__":
    sys.exit(main())
