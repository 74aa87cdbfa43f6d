"""Make the golden recordings: a real ``egcvmap worker --record`` fed over real zenoh.

    .venv/bin/python -m replay.make_golden [--out replay/golden] [--only NAME ...]

Per case: a zenoh router on loopback (this process), a worker child process connected to
it and recording to ``<out>/<name>.mcap``, simulated vehicles putting a district's trips
(capture times moved to the present), then the worker is stopped (SIGTERM finishes the
file). Every case also sends one trip twice (a duplicate), one malformed payload, one
payload whose key names another tile, one trip by acknowledged ingestion and one ingest
query on a key naming no tile, and starts a second planner halfway through (a late planner:
its state query and the replies are in the recording). The district's final
ground truth goes to ``<name>.truth.tsv`` (for ``egcvmap replay --report --ground-truth``).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from egcvmap_stream import codec
from egcvmap_stream.datasets import write_element_file
from egcvmap_stream.keyexpr import trips_key
from egcvmap_stream.planner import TileSubscriber
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.sim import DistrictConfig, simulate_district
from egcvmap_stream.transport.publishers import declare_reliable_publisher
from egcvmap_stream.transport.queries import get_replies
from egcvmap_stream.transport.session import (
    ANY_LOOPBACK_PORT,
    SessionConfig,
    listen_port,
    loopback_endpoint,
    open_session,
)
from egcvmap_stream.vehicle import VehiclePublisher

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = ROOT / "replay" / "golden"


@dataclass(frozen=True, slots=True)
class Case:
    """One golden recording: a district and the worker's settings."""

    name: str
    seed: int
    tiles: tuple[int, int]
    trips: int
    fuser: str
    window_trips: int = 6
    debounce_ms: float = 150.0
    max_pending_trips: int = 3
    trip_interval_s: float = 0.12


CASES: tuple[Case, ...] = (
    Case("district_classical", seed=101, tiles=(2, 1), trips=18, fuser="classical"),
    Case("corridor_single_trip", seed=202, tiles=(3, 1), trips=12, fuser="single-trip"),
    Case("corridor_learned", seed=303, tiles=(2, 1), trips=12, fuser="learned", trip_interval_s=0.3),
)


class Child:
    """A child process whose output lines are collected; ``wait_line`` waits for one."""

    def __init__(self, argv: Sequence[str]) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     cwd=ROOT, env=env)
        self.lines: list[str] = []
        self._changed = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._changed:
                self.lines.append(line.rstrip("\n"))
                self._changed.notify_all()
        with self._changed:
            self._changed.notify_all()

    def wait_line(self, text: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while not any(text in line for line in self.lines):
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    raise RuntimeError(f"worker: no line with {text!r}: {self.lines[-20:]}")
                self._changed.wait(min(left, 0.5))

    def stop(self) -> int:
        self.proc.send_signal(signal.SIGTERM)
        code = self.proc.wait(timeout=60)
        self._reader.join(timeout=5)
        return code


def _wait_quiet(planner: TileSubscriber, quiet_s: float, timeout_s: float) -> None:
    """Until no tile's version changed for ``quiet_s`` (the worker has fused everything)."""
    deadline = time.monotonic() + timeout_s
    last = planner.versions()
    changed = time.monotonic()
    while time.monotonic() < deadline:
        time.sleep(0.05)
        now = planner.versions()
        if now != last:
            last, changed = now, time.monotonic()
        elif time.monotonic() - changed >= quiet_s:
            return
    raise RuntimeError(f"versions still changing after {timeout_s} s: {last}")


def record_case(case: Case, out_dir: Path) -> Path:
    config = DistrictConfig(tiles_x=case.tiles[0], tiles_y=case.tiles[1], n_trips=case.trips,
                            n_vehicles=max(3, case.trips // 4), change_at_fraction=0.5)
    district = simulate_district(case.seed, config)
    out = out_dir / f"{case.name}.mcap"
    out.unlink(missing_ok=True)
    write_element_file(out_dir / f"{case.name}.truth.tsv", district.ground_truth_lonlat())
    with open_session(SessionConfig.router(listen=[ANY_LOOPBACK_PORT])) as router:
        endpoint = loopback_endpoint(listen_port(router))
        worker = Child([sys.executable, "-m", "egcvmap_stream.cli", "worker", "--connect", endpoint,
                        "--worker-id", f"golden-{case.name.replace('_', '-')}", "--fuser", case.fuser,
                        "--window-trips", str(case.window_trips), "--debounce-ms", str(case.debounce_ms),
                        "--max-pending-trips", str(case.max_pending_trips), "--metrics-interval", "0",
                        "--record", str(out)])
        try:
            worker.wait_line("serving", 120.0)
            _drive(case, district, endpoint)
        finally:
            code = worker.stop()
    if code != 0:
        raise RuntimeError(f"worker exited {code}: {worker.lines[-20:]}")
    return out


def _drive(case: Case, district: object, endpoint: str) -> None:
    trips = list(district.trips)  # type: ignore[attr-defined]
    tiles = list(district.tiles)  # type: ignore[attr-defined]
    with open_session(SessionConfig.client([endpoint])) as vehicles_session, \
            open_session(SessionConfig.client([endpoint])) as planner_session, \
            VehiclePublisher(vehicles_session, match_timeout_s=5.0) as vehicles, \
            TileSubscriber(planner_session, tiles=tiles) as early:
        late: TileSubscriber | None = None
        late_session = None
        sent = []
        try:
            for k, trip in enumerate(trips):
                trip = dataclasses.replace(trip, captured_at_ns=time.time_ns())
                if k == 5:  # acknowledged ingestion, and a query on an ingest key naming no tile
                    acks = vehicles.publish_trip(trip, ack=True)
                    batches = [ack.batch for ack in acks]
                    region = batches[0].tile[:12] if batches else tiles[0][:12]
                    get_replies(vehicles_session, f"egcvmap/v1/ingest/{region}/not-a-tile", 5.0,
                                payload=b"\x80")
                else:
                    batches = vehicles.publish_trip(trip)
                sent.append((trip, batches))
                if k == 2:
                    vehicles.publish_trip(trip)  # the same trip again: a duplicate
                if k == 3 and batches:
                    _put_raw(vehicles_session, trips_key(batches[0].tile), b"\x92\x01not a trip batch")
                    if len(tiles) > 1 and len(batches) > 0:  # a valid batch on another tile's key
                        other = next(t for t in tiles if t != batches[0].tile)
                        _put_raw(vehicles_session, trips_key(other), codec.encode_trip_batch(batches[0]))
                if k == len(trips) // 2:
                    _wait_quiet(early, quiet_s=0.6, timeout_s=60.0)
                    late_session = open_session(SessionConfig.client([endpoint]))
                    late = TileSubscriber(late_session, tiles=tiles).start()
                time.sleep(case.trip_interval_s)
            _wait_quiet(early, quiet_s=1.5, timeout_s=120.0)
        finally:
            if late is not None:
                late.close()
            if late_session is not None:
                late_session.close()


def _put_raw(session: object, key: str, payload: bytes) -> None:
    publisher = declare_reliable_publisher(session, key)  # type: ignore[arg-type]
    try:
        from egcvmap_stream.transport.publishers import wait_matching

        wait_matching(publisher, 5.0)
        publisher.put(payload, attachment=MessageKind.TRIP_BATCH.encode())
    finally:
        publisher.undeclare()


def _learned_available() -> bool:
    from egcvmap_stream.errors import ModelError
    from egcvmap_stream.fusers import make_fuser

    try:
        make_fuser("learned")
    except ModelError:
        return False
    return True


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m replay.make_golden", description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=GOLDEN, help="directory for the recordings")
    parser.add_argument("--only", nargs="+", default=None, metavar="NAME", help="record only these cases")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for case in CASES:
        if args.only and case.name not in args.only:
            continue
        if case.fuser == "learned" and not _learned_available():
            print(f"{case.name}: skipped, no trained checkpoint is installed", flush=True)
            continue
        started = time.monotonic()
        path = record_case(case, args.out)
        print(f"{path}: {path.stat().st_size} bytes in {time.monotonic() - started:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
