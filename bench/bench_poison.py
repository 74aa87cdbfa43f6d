"""Peak memory and time of one tile fusion whose window holds hostile (valid-looking) elements.

A window of honest simulated trips on a real z19 tile, admitted as a worker admits them
(``admission.cut.cut_to_tile``, then the window's local frame), plus one of these
cases in two trips (two trips agreeing make a line cluster the fuser densifies):

* ``honest``: nothing added (the baseline);
* ``antimeridian``: a lane divider from lon -179.9 to 179.9 through the tile, cut on arrival;
* ``antimeridian-uncut``: the same line as a worker before the cut admitted it (what a
  store written then still holds): only the fusion's densification cap bounds it;
* ``zigzag``: the most a 1 MiB batch can carry inside the tile: 55 lane dividers of 1000
  points zigzagging across it (about 60 km each), nothing to cut.

Each case runs in a fresh process: the peak of Python-tracked allocations during the fusion
(``tracemalloc``: numpy's arrays, not torch's) and the growth of the process's peak resident
memory over its resident memory before the fusion (``ru_maxrss``; torch included), and the
fusion's wall time.

    .venv/bin/python bench/bench_poison.py [--fuser classical|learned] [--checkpoint PATH] [--trips 10] \
        [--seed 1000000]
"""

from __future__ import annotations

import os

from smoke import add_smoke_flag, parse_args

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import multiprocessing  # noqa: E402
import resource  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402

import numpy as np  # noqa: E402

from egcvmap_stream.admission.cut import cut_to_tile  # noqa: E402
from egcvmap_stream.domain import ElementClass, LocalTrip, MapElement, TripBatch  # noqa: E402
from egcvmap_stream.fusers import make_fuser  # noqa: E402
from egcvmap_stream.sim.config import SimConfig  # noqa: E402
from egcvmap_stream.sim.scene import simulate_scene  # noqa: E402
from egcvmap_stream.tiles import TileFrame  # noqa: E402
from egcvmap_stream.updater.window import to_local_trip  # noqa: E402

TILE = "1202300022131233223"
MARGIN_M = 5.0
CASES = ("honest", "antimeridian", "antimeridian-uncut", "zigzag")


def _rss_kib() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") // 1024


def _hostile(case: str, frame: TileFrame) -> tuple[MapElement, ...]:
    if case in ("antimeridian", "antimeridian-uncut"):
        lat = float(frame.to_lonlat(np.zeros((1, 2)))[0, 1])
        return (MapElement(ElementClass.LANE_DIVIDER, np.array([[-179.9, lat], [179.9, lat]])),)
    if case == "zigzag":
        h = frame.extent(MARGIN_M).size_m / 2.0
        x = np.linspace(-h, h, 1000)
        y = np.where(np.arange(1000) % 2 == 0, -h, h)
        return tuple(MapElement(ElementClass.LANE_DIVIDER, frame.to_lonlat(np.c_[x, y + 0.05 * k]))
                     for k in range(55))
    return ()


def _window(case: str, trips: int, seed: int) -> list[LocalTrip]:
    frame = TileFrame(TILE)
    scene = simulate_scene(seed, SimConfig(n_trips=trips))
    hostile = _hostile(case, frame)
    window = []
    for k, trip in enumerate(scene.trips):
        elements = tuple(e.with_points(frame.to_lonlat(e.points)) for e in trip.elements)
        if k < 2:
            elements += hostile
        batch = TripBatch(trip.vehicle_id, trip.trip_id, TILE, trip.captured_at_ns, elements)
        admitted = batch if case == "antimeridian-uncut" else cut_to_tile(batch, MARGIN_M)
        window.append(to_local_trip(admitted, frame))
    return window


def _measure(fuser_name: str, checkpoint: str | None, case: str, trips: int, seed: int,
             out: multiprocessing.Queue) -> None:  # type: ignore[type-arg]
    fuser = make_fuser(fuser_name, **({} if checkpoint is None else {"checkpoint_path": checkpoint}))
    window = _window(case, trips, seed)
    extent = TileFrame(TILE).extent(MARGIN_M)
    fuser.fuse(window[2:], extent)  # warm up on the honest trips (weights, caches)
    before_kib = _rss_kib()
    tracemalloc.start()
    started = time.perf_counter()
    elements = fuser.fuse(window, extent)
    seconds = time.perf_counter() - started
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    grown_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before_kib
    points = sum(len(e.points) for t in window for e in t.elements)
    out.put((case, points, len(elements), peak / 2**20, max(grown_kib, 0) / 1024, seconds))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--fuser", choices=("classical", "learned"), default="classical")
    parser.add_argument("--trips", type=int, default=10)
    parser.add_argument("--seed", type=int, default=1_000_000)
    parser.add_argument("--cases", default=",".join(CASES), help="comma-separated cases to measure")
    parser.add_argument("--checkpoint", default=None,
                        help="weights of the learned fuser: a file or package:NAME (default: the default "
                        "shipped ones)")
    add_smoke_flag(parser, trips=2, cases="honest,antimeridian")
    args = parse_args(parser)
    if args.checkpoint is not None and args.fuser != "learned":
        parser.error("--checkpoint is for --fuser learned")
    ctx = multiprocessing.get_context("spawn")
    print(f"{args.fuser} fuser, one tile, {args.trips} trips (simulator seed {args.seed}), "
          "the case in 2 of them")
    print(f"  {'case':20s} {'points in':>9s} {'out':>4s} {'traced MiB':>10s} {'RSS +MiB':>9s} {'s':>6s}")
    for case in args.cases.split(","):
        if case not in CASES:
            parser.error(f"--cases: unknown case {case!r} (known: {', '.join(CASES)})")
        out: multiprocessing.Queue = ctx.Queue()  # type: ignore[type-arg]
        child = ctx.Process(target=_measure,
                            args=(args.fuser, args.checkpoint, case, args.trips, args.seed, out))
        child.start()
        result = out.get()
        child.join()
        name, points, n_out, traced, grown, seconds = result
        print(f"  {name:20s} {points:9d} {n_out:4d} {traced:10.1f} {grown:9.1f} {seconds:6.2f}")


if __name__ == "__main__":
    main()
