"""Takeover time on the PostgreSQL store: stop the lease holder, time a standby elsewhere.

For an empty store and for ``--tiles`` tiles with full windows (10 realistic batches
each, saved through the updater), starts ``egcvmap worker --store ... --region R`` and a
standby (``--standby``) in another working directory behind an in-process router, stops
the holder and prints the seconds until the standby prints that it serves. Two ways to
stop it:

* ``kill``: SIGKILL, a crashed process. Its kernel closes its connections, the server
  drops the holder's session lock, and the standby takes over at its next poll.
* ``pause``: SIGSTOP, standing for a machine that went silent (power, network): its
  connection stays open as far as the server knows, so the standby waits for the rest of
  the lease row (``--lease-timeout`` less its takeover share, default 5 s less 1 s).

The holder is stopped at a random point of its renewal cycle (seeded). The standby kept
the shard's tiles decoded while it waited (a warm standby), so after taking the lease it
reads only what changed since its last look, then restores the worker loop. Best, median
and worst of ``--repeats``.
Before the takeovers, the restore on its own, in this process (best of ``--repeats``): the
store's open (every row read and its checksum verified, every tile decoded) and the worker
loop's restore (updaters rebuilt from the decoded tiles, history, held sizes).

The server is ``--dsn`` or a scratch cluster started for the run (``tests/postgres_cluster.py``).

Run: ``.venv/bin/python bench/bench_takeover_postgres.py [--tiles 50] [--repeats 3] [--lease-timeout 5]
[--stop kill|pause]``.
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from smoke import add_smoke_flag, parse_args

from egcvmap_stream.fusers import make_fuser
from egcvmap_stream.services import ChildService
from egcvmap_stream.store.lease import renewal_interval_s
from egcvmap_stream.store.postgres import PostgresTileStore
from egcvmap_stream.tiles import quadkey_to_tile_xy, region_of, tile_xy_to_quadkey
from egcvmap_stream.transport.session import (
    ANY_LOOPBACK_PORT,
    SessionConfig,
    listen_port,
    loopback_endpoint,
    open_session,
)
from egcvmap_stream.updater import UpdaterConfig, WindowConfig
from egcvmap_stream.worker.config import WorkerConfig
from egcvmap_stream.worker.loop import WorkerLoop
from egcvmap_stream.worker.outbox import list_outbox

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from bench_store import TILE, batch
from postgres_cluster import ScratchCluster

ROOT = Path(__file__).resolve().parents[1]


def tiles_of(n: int) -> list[str]:
    x, y, _ = quadkey_to_tile_xy(TILE)
    return [tile_xy_to_quadkey(x + t, y) for t in range(n)]


def fill(dsn: str, tiles: list[str]) -> None:
    rng = np.random.default_rng(0)
    config = UpdaterConfig(window=WindowConfig(max_trips=10))
    with PostgresTileStore(dsn) as store:
        for tile in tiles:
            updater = config.build(tile)
            for i in range(10):
                b = batch(tile, i, rng)
                updater.on_batch(b, b.captured_at_ns + 1)
            store.save(tile, updater.snapshot(), 0)


def restore_s(dsn: str, regions: list[str]) -> tuple[float, float]:
    """Seconds to open the store for ``regions`` (verify, decode) and to restore a worker loop from it."""
    start = time.perf_counter()
    with PostgresTileStore(dsn, shards=regions, restorable=True) as store:
        opened = time.perf_counter()
        loop = WorkerLoop(WorkerConfig(worker_id="restore", regions=tuple(regions)),
                          UpdaterConfig(window=WindowConfig(max_trips=10)), make_fuser("classical"),
                          list_outbox()[0], store=store, inline_fusion=True)
        loop.restore()
        restored = time.perf_counter()
        loop.close()
    return opened - start, restored - opened


def takeover_s(endpoint: str, dsn: str, regions: list[str], lease_timeout_s: float, work: Path,
               stop_signal: signal.Signals, phase_s: float) -> tuple[float, float]:
    """Seconds from stopping the holder until the standby holds the lease, and until it serves."""
    paths = (str(ROOT), os.environ.get("PYTHONPATH", ""))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in paths if p))

    def start(worker_id: str, *extra: str) -> ChildService:
        cwd = work / worker_id
        cwd.mkdir(exist_ok=True)
        region_args = [arg for region in regions for arg in ("--region", region)]
        return ChildService(["worker", "--connect", endpoint, "--store", dsn, *region_args, "--worker-id",
                             worker_id, "--lease-timeout", str(lease_timeout_s), "--metrics-interval", "0",
                             *extra], cwd=cwd, env=env)

    holder = start("holder")
    standby = None
    try:
        holder.wait_line(r"egcvmap worker holder .* serving", 120.0)
        standby = start("standby", "--standby")
        standby.wait_line(r"standby: waiting", 120.0)
        time.sleep(lease_timeout_s / 2 + phase_s)  # the caller's point of the renewal cycle
        start_s = time.monotonic()
        os.kill(holder.proc.pid, stop_signal)
        standby.wait_line(r"egcvmap worker standby holds ", 120.0)
        taken_s = time.monotonic() - start_s
        standby.wait_line(r"egcvmap worker standby .* serving", 120.0)
        return taken_s, time.monotonic() - start_s
    finally:
        holder.proc.kill()
        holder.stop()
        if standby is not None:
            standby.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tiles", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--lease-timeout", type=float, default=5.0)
    parser.add_argument("--stop", choices=("kill", "pause"), action="append", default=None,
                        help="how the holder stops (repeatable; default both)")
    parser.add_argument("--dsn", default=None,
                        help="a PostgreSQL server's database (default: a scratch cluster)")
    add_smoke_flag(parser, tiles=2, repeats=1, stop=["kill"])
    args = parse_args(parser)
    cluster = None if args.dsn is not None else ScratchCluster.start()
    renewal_s = renewal_interval_s(args.lease_timeout)
    rng = np.random.default_rng(0)
    try:
        with open_session(SessionConfig.router(listen=[ANY_LOOPBACK_PORT])) as router, \
                tempfile.TemporaryDirectory() as tmp:
            endpoint = loopback_endpoint(listen_port(router))
            if args.tiles:
                tiles = tiles_of(args.tiles)
                dsn = args.dsn if cluster is None else cluster.create_database()
                fill(dsn, tiles)
                opens, restores = zip(*(restore_s(dsn, sorted({region_of(t) for t in tiles}))
                                        for _ in range(args.repeats)), strict=True)
                print(f"{args.tiles:4d} stored tiles, in process: open (read, verify, decode) "
                      f"{min(opens):.2f} s, worker loop restore {min(restores):.2f} s", flush=True)
            for stop in args.stop or ["kill", "pause"]:
                stop_signal = signal.SIGKILL if stop == "kill" else signal.SIGSTOP
                for n_tiles in (0, args.tiles):
                    tiles = tiles_of(max(n_tiles, 1))
                    regions = sorted({region_of(t) for t in tiles})
                    times, after_taken = [], []
                    for repeat in range(args.repeats):
                        dsn = args.dsn if cluster is None else cluster.create_database()
                        if n_tiles:
                            fill(dsn, tiles)
                        work = Path(tmp) / f"{stop}-{n_tiles}-{repeat}"
                        work.mkdir()
                        taken, serving = takeover_s(endpoint, dsn, regions, args.lease_timeout, work,
                                                    stop_signal, float(rng.uniform(0, renewal_s)))
                        times.append(serving)
                        after_taken.append(serving - taken)
                    print(f"{n_tiles:4d} stored tiles, lease timeout {args.lease_timeout:g} s: "
                          f"{stop_signal.name} -> standby serving in best {min(times):.2f} s, "
                          f"median {statistics.median(times):.2f} s, worst {max(times):.2f} s "
                          f"(n={len(times)}); of which after taking the lease: median "
                          f"{statistics.median(after_taken):.2f} s, worst {max(after_taken):.2f} s",
                          flush=True)
    finally:
        if cluster is not None:
            cluster.stop()


if __name__ == "__main__":
    main()
