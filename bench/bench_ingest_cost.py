"""CPU cost of ingesting one trip batch in the worker, by stage, without zenoh or fusion.

The simulator's districts (their batches as vehicles send them, interleaved) go through
the worker's own steps in this process, one batch at a time, with the tile windows full
(10 trips) for most of the run and fusion kept out (a long debounce):

* ``decode``: ``codec.decode_trip_batch_plain`` (decoding and full validation);
* ``admit``: the rest of ``admission.step.admit`` (key, region, tile, the cut to the tile
  and margin, the stored bytes, the rate limit), measured as ``admit`` minus ``decode``;
* ``window``: ``into_window`` (the updater's ``on_batch``: duplicates, the window, evictions);
* ``snapshot``: ``TileUpdater.snapshot()``, what the store saves;
* ``save``: ``TileStore.save`` of that snapshot with the batch's bytes (SQLite only),
  inside one transaction per batch, its commit included;
* ``request``: once per tile with a full window after the run, ``TileUpdater.poll`` making
  a fusion request (with the window's tile-local trips for the fuser): a cost per fusion,
  not per batch, and not in the sum of the stages;
* ``loop/1``, ``loop/16``: whole ``WorkerLoop`` turns (``offer`` + ``step``) of 1 and of 16
  batches, per batch: the real code path with its metrics, recorder port, held-bytes
  accounting and one commit per turn (a busy worker takes its queue in turns like the
  second), each on a fresh loop over the same stream.

Each is CPU time of this thread (``time.thread_time_ns``), in microseconds per batch,
median and mean; with no store (the worker's in-memory state) and with the SQLite store
(``synchronous=FULL``; the fsync's wait is not CPU time). Run:
``.venv/bin/python bench/bench_ingest_cost.py [--districts 4] [--trips 30]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from smoke import add_smoke_flag, parse_args

from egcvmap_stream import codec
from egcvmap_stream.admission.step import AdmissionRules, Admitted, admit, into_window
from egcvmap_stream.domain import Trip
from egcvmap_stream.fusers import make_fuser
from egcvmap_stream.keyexpr import trips_key
from egcvmap_stream.sim import DistrictConfig, simulate_district
from egcvmap_stream.store import TileStore
from egcvmap_stream.tiles import TileFrame, split_trip, tile_xy_to_quadkey
from egcvmap_stream.transport.subscribers import Received
from egcvmap_stream.updater import TriggerConfig, UpdaterConfig, WindowConfig
from egcvmap_stream.updater.tile_updater import TileUpdater
from egcvmap_stream.worker.config import WorkerConfig
from egcvmap_stream.worker.loop import WorkerLoop
from egcvmap_stream.worker.outbox import list_outbox

T = TypeVar("T")
#: A z19 tile column far from the others' benchmarks; district ``i`` is 4 tiles further east.
BASE_X, BASE_Y = 279_040 + 64, 181_600
#: Fusion kept out: no trigger fires during the run.
NO_FUSION = TriggerConfig(debounce_ns=3_600 * 10**9, max_pending_trips=10**6, max_staleness_ns=3_600 * 10**9)


def stream(n_districts: int, n_trips: int) -> list[tuple[str, bytes]]:
    """``(key, payload)`` of every batch of ``n_districts`` districts, interleaved trip by trip."""
    now = time.time_ns() - 3_600 * 10**9
    groups: list[list[Trip]] = []
    for i in range(n_districts):
        frame = TileFrame(tile_xy_to_quadkey(BASE_X + 4 * i, BASE_Y)).frame
        district = simulate_district(200 + i, DistrictConfig(centre_lon=frame.lon0, centre_lat=frame.lat0,
                                                             n_trips=n_trips, change_at_fraction=None))
        groups.append([dataclasses.replace(t, captured_at_ns=now + k * 10**6)
                       for k, t in enumerate(district.trips)])
    trips = [t for row in zip(*groups, strict=False) for t in row]
    return [(trips_key(b.tile), codec.encode_trip_batch(b)) for t in trips for b in split_trip(t)]


def _timed(costs: list[int], fn: Callable[[], T]) -> T:
    start = time.thread_time_ns()
    out = fn()
    costs.append(time.thread_time_ns() - start)
    return out


def by_stage(batches: list[tuple[str, bytes]], config: UpdaterConfig, store: TileStore | None
             ) -> dict[str, list[int]]:
    """Each stage's CPU ns per batch, the steps ``WorkerLoop._admit`` takes, one by one."""
    rules = AdmissionRules((), config.window.margin_m)
    updaters: dict[str, TileUpdater] = {}
    costs: dict[str, list[int]] = defaultdict(list)
    for key, payload in batches:
        now_ns = time.time_ns()
        _timed(costs["decode"], lambda payload=payload: codec.decode_trip_batch_plain(payload))
        admitted = _timed(costs["admit"], lambda key=key, payload=payload, now_ns=now_ns:
                          admit(key, payload, now_ns, rules))
        if not isinstance(admitted, Admitted):
            continue
        updater = updaters.get(admitted.tile)
        if updater is None:
            updater = updaters[admitted.tile] = config.build(admitted.tile)
        outcome = _timed(costs["window"],
                         lambda u=updater, a=admitted, now_ns=now_ns: into_window(u, a, now_ns))
        if getattr(outcome, "reason", None) is not None:
            continue
        snapshot = _timed(costs["snapshot"], updater.snapshot)
        if store is not None:
            a = admitted

            def save(a: Admitted = a, snapshot: object = snapshot, now_ns: int = now_ns) -> None:
                with store.transaction():
                    store.save(a.tile, snapshot, now_ns,  # type: ignore[arg-type]
                               payloads={a.batch.key: (a.stored, now_ns)})

            _timed(costs["save"], save)
    costs["admit"] = [a - d for a, d in zip(costs["admit"], costs["decode"], strict=True)]
    due_ns = time.time_ns() + NO_FUSION.debounce_ns + 1
    for updater in updaters.values():
        if len(updater.window_keys) == config.window.max_trips:
            _timed(costs["request"], lambda u=updater: u.poll(due_ns))
    return costs


def whole_loop(batches: list[tuple[str, bytes]], config: UpdaterConfig, store: TileStore | None,
               per_turn: int) -> list[int]:
    """CPU ns per batch of ``WorkerLoop`` turns (``offer`` of ``per_turn`` batches + ``step``:
    one commit per turn, as a busy worker takes its queue)."""
    outbox, _ = list_outbox()
    loop = WorkerLoop(WorkerConfig("cost", metrics_interval_s=0.0, queue_capacity=10**6), config,
                      make_fuser("classical"), outbox, store=store, inline_fusion=True)
    costs = []
    for at in range(0, len(batches), per_turn):
        turn = batches[at : at + per_turn]
        start = time.thread_time_ns()
        for key, payload in turn:
            loop.offer(Received(key, payload, None, time.time_ns()))
        loop.step(0.0)
        costs.append((time.thread_time_ns() - start) // len(turn))
    loop.close()
    return costs


def _row(name: str, ns: list[int]) -> str:
    median, mean = statistics.median(ns) / 1e3, statistics.mean(ns) / 1e3
    return f"  {name:9s} median {median:7.1f} us   mean {mean:7.1f} us"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--districts", type=int, default=4, help="3x3-tile districts, one after another")
    parser.add_argument("--trips", type=int, default=30, help="trips per district")
    add_smoke_flag(parser, districts=1, trips=3)
    args = parse_args(parser)
    batches = stream(args.districts, args.trips)
    config = UpdaterConfig(window=WindowConfig(max_trips=10), triggers=NO_FUSION)
    codec.decode_trip_batch(batches[0][1])  # compiled decoding loaded before timing
    print(f"{len(batches)} batches ({statistics.mean(len(p) for _, p in batches):,.0f} bytes mean) of "
          f"{args.districts} districts x {args.trips} trips; 10-trip windows, no fusion; CPU per batch")
    for label in ("no store (in memory)", "SQLite store (synchronous=FULL)"):
        with tempfile.TemporaryDirectory() as tmp:
            store = TileStore.in_dir(Path(tmp) / "stages") if "SQLite" in label else None
            costs = by_stage(batches, config, store)
            loop_costs = {}
            for per_turn in (1, 16):
                loop_store = TileStore.in_dir(Path(tmp) / f"loop{per_turn}") if store is not None else None
                loop_costs[per_turn] = whole_loop(batches, config, loop_store, per_turn)
                if loop_store is not None:
                    loop_store.close()
            if store is not None:
                store.close()
        print(label)
        request = costs.pop("request", [])
        for name, ns in costs.items():
            print(_row(name, ns))
        print(f"  {'stages':9s} median {sum(statistics.median(ns) for ns in costs.values()) / 1e3:7.1f} us   "
              f"mean {sum(statistics.mean(ns) for ns in costs.values()) / 1e3:7.1f} us (sums)")
        if request:
            print(_row("request", request) + f"  (per fusion request, {len(request)} full windows)")
        for per_turn, ns in loop_costs.items():
            print(_row(f"loop/{per_turn}", ns) + f"  (whole loop turns of {per_turn} batch(es))")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
