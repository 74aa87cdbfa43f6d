"""Takeover time on the PostgreSQL store: SIGKILL the lease holder, time a standby elsewhere.

For an empty store and for ``--tiles`` tiles with full windows (10 realistic batches
each, saved through the updater), starts ``egcvmap worker --store ... --region R`` and a
standby (``--standby``) in another working directory behind an in-process router, kills
the holder with SIGKILL and prints the seconds until the standby prints that it serves:
the rest of the dead holder's lease (``--lease-timeout``, default the worker's 5 s), the
standby's next poll, and the restore of every tile from the store. Best, median and worst
of ``--repeats``.

The server is ``--dsn`` or a scratch cluster started for the run (``tests/postgres_cluster.py``).

Run: ``.venv/bin/python bench/bench_takeover_postgres.py [--tiles 50] [--repeats 3] [--lease-timeout 5]``.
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

from egcvmap_stream.services import ChildService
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


def takeover_s(endpoint: str, dsn: str, regions: list[str], lease_timeout_s: float, work: Path) -> float:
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
        time.sleep(lease_timeout_s / 2)  # a random point of the holder's renewal cycle
        start_s = time.monotonic()
        os.kill(holder.proc.pid, signal.SIGKILL)
        standby.wait_line(r"egcvmap worker standby .* serving", 120.0)
        return time.monotonic() - start_s
    finally:
        holder.stop()
        if standby is not None:
            standby.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tiles", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--lease-timeout", type=float, default=5.0)
    parser.add_argument("--dsn", default=None,
                        help="a PostgreSQL server's database (default: a scratch cluster)")
    args = parser.parse_args()
    cluster = None if args.dsn is not None else ScratchCluster.start()
    try:
        with open_session(SessionConfig.router(listen=[ANY_LOOPBACK_PORT])) as router, \
                tempfile.TemporaryDirectory() as tmp:
            endpoint = loopback_endpoint(listen_port(router))
            for n_tiles in (0, args.tiles):
                tiles = tiles_of(max(n_tiles, 1))
                regions = sorted({region_of(t) for t in tiles})
                times = []
                for repeat in range(args.repeats):
                    dsn = args.dsn if cluster is None else cluster.create_database()
                    if n_tiles:
                        fill(dsn, tiles)
                    work = Path(tmp) / f"{n_tiles}-{repeat}"
                    work.mkdir()
                    times.append(takeover_s(endpoint, dsn, regions, args.lease_timeout, work))
                print(f"{n_tiles:4d} stored tiles, lease timeout {args.lease_timeout:g} s: "
                      f"SIGKILL -> standby serving in best {min(times):.2f} s, "
                      f"median {statistics.median(times):.2f} s, worst {max(times):.2f} s (n={len(times)})")
    finally:
        if cluster is not None:
            cluster.stop()


if __name__ == "__main__":
    main()
