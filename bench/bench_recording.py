"""Recording overhead and size.

Prints:
1. RecordingWriter CPU per message and the CPU it needs at 1,000 msgs/s, writing realistic
   trip batches (about 2.4 KB of msgpack each) with log times 1 ms apart (flushing and
   fsyncing once per second of log time, as live).
2. Compressed bytes per message on disk for trip batches, tile updates and tile diffs.
3. The CPU of a live ``egcvmap record`` process while a publisher sends trip batches through
   a loopback router at a fixed rate (read from /proc, idle baseline subtracted).
4. File size per hour of a 100-vehicle fleet over 100 tiles, from (2) and stated
   assumptions, with the arithmetic.

    .venv/bin/python bench/bench_recording.py [--messages N] [--live-seconds S] [--rate R]
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from smoke import add_smoke_flag, parse_args

from egcvmap_stream import codec
from egcvmap_stream.domain import Condition, ElementClass, MapElement, TileDiff, TileUpdate, TripBatch
from egcvmap_stream.keyexpr import diff_key, trips_key, update_key
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.recording import RecordingWriter, read_messages
from egcvmap_stream.tiles import TileFrame, quadkey_to_tile_xy, tile_of, tile_xy_to_quadkey

MS = 1_000_000


def tiles_grid(n_side: int = 10) -> list[str]:
    """``n_side`` x ``n_side`` neighbouring z19 tiles (a city block area)."""
    x0, y0, zoom = quadkey_to_tile_xy(tile_of(11.5761, 48.1374))
    return [tile_xy_to_quadkey(x0 + dx, y0 + dy, zoom) for dy in range(n_side) for dx in range(n_side)]


def _elements(
    rng: np.random.Generator, frame: TileFrame, count: int, ids: bool, first_id: int = 0
) -> tuple[MapElement, ...]:
    out = []
    for k in range(count):
        classes = [ElementClass.LANE_DIVIDER] * 6 + [ElementClass.STOP_LINE, ElementClass.CROSSWALK]
        cls = classes[int(rng.integers(len(classes)))]
        n = int(rng.integers(8, 14)) if cls is ElementClass.LANE_DIVIDER else 4
        start = rng.uniform(-28, 28, size=2)
        if cls is ElementClass.CROSSWALK:
            w, h = rng.uniform(3, 6), rng.uniform(6, 12)
            local = start + np.array([[0, 0], [w, 0], [w, h], [0, h]])
        else:
            heading = rng.uniform(0, 2 * np.pi)
            steps = np.cumsum(np.full(n, 3.0 if n > 4 else 1.2))[:, None]
            local = start + steps * np.array([np.cos(heading), np.sin(heading)])
        local = local + rng.normal(0, 0.05, size=local.shape)
        element_id = f"e{first_id + k:04d}" if ids else None
        out.append(MapElement(cls, frame.to_lonlat(local), round(float(rng.uniform(0.5, 1)), 3), element_id,
                              int(rng.integers(1, 11)) if ids else None))
    return tuple(out)


def trip_batch(rng: np.random.Generator, tile: str, i: int) -> bytes:
    batch = TripBatch(
        vehicle_id=f"veh-{i % 100:03d}",
        trip_id=f"trip-{i:08d}",
        tile=tile,
        captured_at_ns=1_700_000_000 * 10**9 + i * MS,
        elements=_elements(rng, TileFrame(tile), int(rng.integers(9, 13)), ids=False),
        condition=Condition.NORMAL,
        sent_at_ns=1_700_000_000 * 10**9 + i * MS + 5 * MS,
    )
    return codec.encode_trip_batch(batch)


def tile_update(rng: np.random.Generator, tile: str, i: int) -> bytes:
    update = TileUpdate(
        tile=tile,
        version=i + 1,
        parent_version=i or None,
        created_at_ns=1_700_000_000 * 10**9 + i * MS,
        trip_ids=tuple(f"trip-{i - k:08d}" for k in range(10)),
        fuser="classical",
        model_id="classical-v1",
        content_hash=f"{rng.integers(0, 2**63):016x}" * 4,
        elements=_elements(rng, TileFrame(tile), int(rng.integers(18, 26)), ids=True),
    )
    return codec.encode_tile_update(update)


def tile_diff(rng: np.random.Generator, tile: str, i: int) -> bytes:
    diff = TileDiff(
        tile=tile,
        from_version=i,
        to_version=i + 1,
        created_at_ns=1_700_000_000 * 10**9 + i * MS,
        added=_elements(rng, TileFrame(tile), int(rng.integers(0, 2)), ids=True, first_id=1000),
        removed=tuple(f"e{500 + int(k):04d}" for k in rng.integers(0, 30, size=int(rng.integers(0, 2)))),
        modified=_elements(rng, TileFrame(tile), int(rng.integers(1, 3)), ids=True),
        content_hash=f"{rng.integers(0, 2**63):016x}" * 4,
        trip_ids=(f"trip-{i:08d}",),
    )
    return codec.encode_tile_diff(diff)


def measure_writer(
    kind: str, make: Callable[[np.random.Generator, str, int], bytes], key: Callable[[str], str], n: int,
    workdir: Path,
) -> tuple[float, float, float]:
    """(CPU s per message, compressed bytes per message, payload bytes per message)."""
    rng = np.random.default_rng(1)
    tiles = tiles_grid()
    items = [(key(tiles[i % len(tiles)]), make(rng, tiles[i % len(tiles)], i)) for i in range(n)]
    path = workdir / f"{kind}.mcap"
    start_ns = 1_700_000_000 * 10**9
    cpu0 = time.process_time()
    with RecordingWriter(path) as writer:
        for i, (topic, data) in enumerate(items):
            t = start_ns + i * MS  # 1,000 msgs/s of log time: one flush per 1,000 messages
            writer.write(topic, data, t, t)
    cpu = time.process_time() - cpu0
    assert sum(1 for _ in read_messages([path])) == n
    return cpu / n, path.stat().st_size / n, sum(len(d) for _, d in items) / n


def _cpu_ticks(pid: int) -> int:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])  # utime + stime, in clock ticks


def measure_live(seconds: float, rate: float, workdir: Path) -> tuple[float, float, int]:
    """(recorder cores while idle, recorder cores at ``rate`` msgs/s, messages recorded)."""
    from egcvmap_stream.recording.recovery import scan_file
    from egcvmap_stream.transport.publishers import declare_reliable_publisher, wait_matching
    from egcvmap_stream.transport.session import (
        ANY_LOOPBACK_PORT,
        SessionConfig,
        listen_port,
        loopback_endpoint,
        open_session,
    )

    tick = os.sysconf("SC_CLK_TCK")
    rng = np.random.default_rng(2)
    tiles = tiles_grid()
    n = int(seconds * rate)
    payloads = [trip_batch(rng, tiles[i % len(tiles)], i) for i in range(min(n, 2000))]
    out = workdir / "live.mcap"
    with open_session(SessionConfig.router(listen=[ANY_LOOPBACK_PORT])) as router:
        endpoint = loopback_endpoint(listen_port(router))
        recorder = subprocess.Popen(
            [sys.executable, "-m", "egcvmap_stream.cli", "record", "--connect", endpoint, "--out", str(out),
             "--stats-every", "0"],
            stderr=subprocess.DEVNULL,
        )
        try:
            with open_session(SessionConfig.client(connect=[endpoint])) as vehicle:
                publisher = declare_reliable_publisher(vehicle, trips_key(tiles[0]))
                if not wait_matching(publisher, 60):
                    raise RuntimeError("the recorder never subscribed")
                idle0, t0 = _cpu_ticks(recorder.pid), time.monotonic()
                time.sleep(2.0)
                idle = (_cpu_ticks(recorder.pid) - idle0) / tick / (time.monotonic() - t0)
                busy0, t0 = _cpu_ticks(recorder.pid), time.monotonic()
                for i in range(n):
                    delay = t0 + i / rate - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    publisher.put(payloads[i % len(payloads)])
                busy = (_cpu_ticks(recorder.pid) - busy0) / tick / (time.monotonic() - t0)
                deadline = time.monotonic() + 60
                while len(scan_file(out).messages) < n and time.monotonic() < deadline:
                    time.sleep(0.2)
            recorder.send_signal(signal.SIGINT)
            recorder.wait(timeout=60)
        finally:
            if recorder.poll() is None:
                recorder.kill()
                recorder.wait()
    return idle, busy, sum(1 for _ in read_messages([out]))


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--messages", type=int, default=20_000, help="trip batches through the writer")
    parser.add_argument("--live-seconds", type=float, default=10.0, help="live recorder run (0: skip)")
    parser.add_argument("--rate", type=float, default=1000.0, help="live publish rate, msgs/s")
    add_smoke_flag(parser, messages=200, live_seconds=1.0, rate=100.0)
    args = parse_args(parser)
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        n = args.messages
        cpu, trip_bytes, trip_raw = measure_writer(MessageKind.TRIP_BATCH, trip_batch, trips_key, n, workdir)
        print(f"writer: {args.messages} trip batches, payload {trip_raw:.0f} B each")
        print(f"  CPU {cpu * 1e6:.1f} us/msg -> {cpu * 1000 * 100:.1f} % of one core at 1,000 msgs/s")
        print(f"  on disk {trip_bytes:.0f} B/msg (zstd chunks, {trip_bytes / trip_raw:.2f} of payload)")
        n_small = max(args.messages // 10, 500)
        _, update_bytes, update_raw = measure_writer(MessageKind.TILE_UPDATE, tile_update, update_key,
                                                     n_small, workdir)
        _, diff_bytes, diff_raw = measure_writer(MessageKind.TILE_DIFF, tile_diff, diff_key, n_small, workdir)
        print(f"  tile updates: payload {update_raw:.0f} B, on disk {update_bytes:.0f} B/msg")
        print(f"  tile diffs:   payload {diff_raw:.0f} B, on disk {diff_bytes:.0f} B/msg")

        if args.live_seconds > 0:
            idle, busy, recorded = measure_live(args.live_seconds, args.rate, workdir)
            print(f"live egcvmap record, {args.rate:.0f} msgs/s for {args.live_seconds:.0f} s through a "
                  f"loopback router: {recorded} recorded")
            print(f"  recorder CPU {busy * 100:.1f} % of one core (idle {idle * 100:.1f} %) -> "
                  f"{(busy - idle) * 100 * 1000 / args.rate:.1f} % of one core per 1,000 msgs/s")

    vehicles, trips_per_hour, tiles_per_trip, tiles = 100, 4, 10, 100
    batches = vehicles * trips_per_hour * tiles_per_trip
    updates = diffs = batches  # one re-fusion per arriving batch (debounced arrivals rarely coalesce)
    metrics = 3600 // 5  # one worker publishing metrics every 5 s
    size = batches * trip_bytes + updates * update_bytes + diffs * diff_bytes + metrics * 200
    print("fleet-hour extrapolation (assumptions: 100 vehicles, 4 trips per vehicle per hour through the "
          "area, 10 of the 100 tiles per trip, one update and one diff per trip batch, metrics every 5 s "
          "at about 200 B):")
    print(f"  trip batches {vehicles} x {trips_per_hour} x {tiles_per_trip} = {batches}/h "
          f"({batches / tiles:.0f} per tile), updates {updates}/h, diffs {diffs}/h, metrics {metrics}/h")
    print(f"  {batches} x {trip_bytes:.0f} B + {updates} x {update_bytes:.0f} B "
          f"+ {diffs} x {diff_bytes:.0f} B + {metrics} x 200 B = {size / 1e6:.1f} MB per hour "
          f"({size * 24 / 1e9:.2f} GB per day), "
          f"{(batches + updates + diffs + metrics) / 3600:.1f} msgs/s on average")
    return 0


if __name__ == "__main__":
    sys.exit(main())
