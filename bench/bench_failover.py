"""Failover time: SIGKILL a worker process and time its standby until it serves the same state.

For an empty state and for ``--tiles`` tiles with full windows (10 realistic batches each,
stored through the updater), starts ``egcvmap worker --state-dir`` and a standby
(``--standby``) on the same directory behind an in-process router, kills the first with
SIGKILL and prints the seconds until the standby prints that it serves (its checks at
open and the restore of every tile included), best and median of ``--repeats``.

Run: ``.venv/bin/python bench/bench_failover.py [--tiles 50] [--repeats 3]``.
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

from egcvmap_stream.store import TileStore
from egcvmap_stream.tiles import quadkey_to_tile_xy, tile_xy_to_quadkey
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
from integration.processes import Service


def fill(state_dir: Path, n_tiles: int) -> None:
    rng = np.random.default_rng(0)
    x, y, _ = quadkey_to_tile_xy(TILE)
    config = UpdaterConfig(window=WindowConfig(max_trips=10))
    with TileStore.in_dir(state_dir) as store:
        for t in range(n_tiles):
            tile = tile_xy_to_quadkey(x + t, y)
            updater = config.build(tile)
            for i in range(10):
                b = batch(tile, i, rng)
                updater.on_batch(b, b.captured_at_ns + 1)
            store.save(tile, updater.snapshot(), 0)


def takeover_s(endpoint: str, state_dir: Path) -> float:
    def args(worker_id: str, *extra: str) -> list[str]:
        return ["worker", "--connect", endpoint, "--state-dir", str(state_dir), "--worker-id", worker_id,
                "--metrics-interval", "0", *extra]

    primary = Service(args("primary"))
    standby = None
    try:
        primary.wait_line(r"egcvmap worker primary .* serving", 120.0)
        standby = Service(args("standby", "--standby"))
        standby.wait_line(r"standby: waiting", 120.0)
        time.sleep(1.0)  # the standby is blocked on the lock by now
        start = time.monotonic()
        os.kill(primary.proc.pid, signal.SIGKILL)
        standby.wait_line(r"egcvmap worker standby .* serving", 120.0)
        return time.monotonic() - start
    finally:
        primary.stop()
        if standby is not None:
            standby.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tiles", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=3)
    add_smoke_flag(parser, tiles=2, repeats=1)
    args = parse_args(parser)
    with open_session(SessionConfig.router(listen=[ANY_LOOPBACK_PORT])) as router:
        endpoint = loopback_endpoint(listen_port(router))
        for n_tiles in (0, args.tiles):
            times = []
            for _ in range(args.repeats):
                with tempfile.TemporaryDirectory() as tmp:
                    state_dir = Path(tmp) / "state"
                    if n_tiles:
                        fill(state_dir, n_tiles)
                    times.append(takeover_s(endpoint, state_dir))
            print(f"{n_tiles:4d} stored tiles: SIGKILL -> standby serving in best {min(times):.2f} s, "
                  f"median {statistics.median(times):.2f} s (n={len(times)})")


if __name__ == "__main__":
    main()
