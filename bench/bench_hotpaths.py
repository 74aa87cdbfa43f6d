"""The classical fuse and the updater's ``on_fused``, two checkouts side by side.

Each checkout (``--base``: a directory holding another commit of the package, e.g.
``git worktree add /tmp/base 8620cca``; and this one) is imported in its own subprocess
(``PYTHONPATH`` set to it, numpy's thread pools pinned to one thread) and streams the same
simulated single-tile scenes trip by trip through a ``TileUpdater`` (default configuration,
10-trip window) fused by the classical fuser. Once the window is full, every fusion's thread
CPU time is taken for ``ClassicalFuser.fuse`` and for ``on_fused``; then one more streaming
pass runs under ``cProfile`` to count the function calls of fuse and ``on_fused`` per fusion
with the window full (all calls, and those of Python functions; and those of ``on_fused``
alone). The two subprocesses run alternately ``--rounds`` times (medians over all rounds).
Prints per checkout the medians and call counts, the ratios base / current, and whether
both published the same versions (content hashes, diffs) fusion by fusion, and in how many
fusions the published map was the one the fusion before had (its trips' offsets are then
read back, ``evidence.remembered_trip_offsets``). ``--where``: also
this checkout's ``on_fused`` calls per fusion by the package module that makes them (each
call counted for the innermost package function on the stack, so numpy's own Python
helpers count for the module that called numpy).

    .venv/bin/python bench/bench_hotpaths.py --base /tmp/base [--scenes 4] [--trips 24]
        [--seed 1000000] [--rounds 2] [--where]
"""

from __future__ import annotations

import os

from checkouts import add_comparison_options, base_checkout, measure_in
from smoke import add_smoke_flag, parse_args

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import cProfile  # noqa: E402
import json  # noqa: E402
import pstats  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections import Counter  # noqa: E402
from collections.abc import Iterator  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parents[1]


def measure(scenes: int, trips: int, seed: int, where: bool = False) -> dict[str, Any]:
    """One checkout's figures (the package on ``sys.path``): CPU ms, call counts, publications."""
    import egcvmap_stream
    from egcvmap_stream.fusers import make_fuser
    from egcvmap_stream.tiles import tile_of
    from egcvmap_stream.updater import UpdaterConfig

    package = str(Path(egcvmap_stream.__file__).resolve().parent) + os.sep
    with_warm_up = _warm_up()
    tile = tile_of(-122.42, 37.77)
    config = UpdaterConfig()
    fuser = make_fuser("classical")
    full = config.window.max_trips
    batches = scene_batches(tile, scenes, trips, seed)

    by_module: Counter[str] = Counter()

    def attribute(frame: Any, event: str, arg: Any) -> None:
        """Count a call for the innermost package frame on the stack (``on_fused`` and below)."""
        if event not in ("call", "c_call"):
            return
        f = frame if event == "c_call" else frame.f_back
        while f is not None and not f.f_code.co_filename.startswith(package):
            f = f.f_back
        if f is not None:
            by_module[f.f_code.co_filename[len(package):]] += 1

    def stream(timed: bool, profiles: tuple[cProfile.Profile, cProfile.Profile] | None = None,
               trace: bool = False) -> tuple[list[float], list[float], list[Any], int]:
        fuse_ms: list[float] = []
        fused_ms: list[float] = []
        keys: list[Any] = []
        counted = 0
        for scene in batches:
            updater = config.build(tile)
            same_map = False  # the latest version's elements are the previous version's
            for i, request, deadline in fusion_requests(updater, scene):
                fuse_profile, fused_profile = (None, None) if profiles is None or i < full else profiles
                name, model_id = fuser.name, fuser.model_id  # the fuser's, neither timed nor counted
                if fuse_profile is not None:
                    fuse_profile.enable()
                t0 = time.thread_time()
                fused = fuser.fuse(request.trips, request.extent)
                t1 = time.thread_time()
                if fuse_profile is not None and fused_profile is not None:
                    fuse_profile.disable()
                    fused_profile.enable()
                if trace and i >= full:
                    sys.setprofile(attribute)
                pub = updater.on_fused(request, fused, deadline, name, model_id)
                sys.setprofile(None)
                t2 = time.thread_time()
                if fused_profile is not None:
                    fused_profile.disable()
                keys.append(None if pub is None else [
                    pub.update.version, pub.update.content_hash, list(pub.update.trip_ids),
                    len(pub.diff.added), len(pub.diff.removed), len(pub.diff.modified)])
                if timed and i >= full:
                    unchanged_map.append(same_map)
                same_map = pub is None or not (pub.diff.added or pub.diff.removed or pub.diff.modified)
                if timed and i >= full:
                    fuse_ms.append((t1 - t0) * 1e3)
                    fused_ms.append((t2 - t1) * 1e3)
                counted += i >= full
        return fuse_ms, fused_ms, keys, counted

    unchanged_map: list[bool] = []  # per timed fusion: fused against the map the one before it had
    stream(False)  # warm: imports, caches, compiled kernels
    fuse_ms, fused_ms, keys, _ = stream(True)
    profiles = cProfile.Profile(), cProfile.Profile()
    _, _, _, counted = stream(False, profiles)
    calls, python_calls = zip(*(_calls(p) for p in profiles), strict=True)
    if where:
        stream(False, trace=True)
    return {"where": {k: v / counted for k, v in by_module.most_common()},
            "fuse_ms": fuse_ms, "on_fused_ms": fused_ms, "keys": keys, "fusions": len(keys),
            "full_fusions": counted, "unchanged_map": sum(unchanged_map), "calls": sum(calls) / counted,
            "python_calls": sum(python_calls) / counted,
            "on_fused_calls": calls[1] / counted, "on_fused_python_calls": python_calls[1] / counted,
            "warm_up": with_warm_up}


def scene_batches(tile: str, scenes: int, trips: int, seed: int) -> list[list[Any]]:
    """The trips of simulated single-tile scenes ``seed ..`` as the batches a vehicle sends for ``tile``."""
    from egcvmap_stream.domain import MapElement, TripBatch
    from egcvmap_stream.sim import SimConfig, simulate_scene
    from egcvmap_stream.tiles import TileFrame

    frame = TileFrame(tile)
    worlds = [simulate_scene(s, SimConfig(n_trips=trips)) for s in range(seed, seed + scenes)]
    return [
        [TripBatch(t.vehicle_id, t.trip_id, tile, t.captured_at_ns,
                   tuple(MapElement(e.cls, frame.to_lonlat(e.points), e.score) for e in t.elements),
                   condition=t.condition,
                   coverage=None if t.coverage_m is None else frame.to_lonlat(t.coverage_m))
         for t in w.trips]
        for w in worlds
    ]


def fusion_requests(updater: Any, scene: list[Any]) -> Iterator[tuple[int, Any, int]]:
    """Each batch of ``scene`` into ``updater`` at its capture time: ``(index, request, deadline)``
    for every trip after which the updater asks for a fusion (polled at its next deadline)."""
    for i, batch in enumerate(scene):
        now = batch.captured_at_ns
        updater.on_batch(batch, now)
        deadline = updater.next_deadline_ns() or now
        request = updater.poll(deadline)
        if request is not None:
            yield i, request, deadline


def _calls(profile: cProfile.Profile) -> tuple[int, int]:
    """All calls a profile saw, and those of Python functions."""
    stats = pstats.Stats(profile).stats  # type: ignore[attr-defined]
    return sum(v[1] for v in stats.values()), sum(v[1] for k, v in stats.items() if k[0] != "~")


def _warm_up() -> bool:
    """Compile the package's kernels first where it has them (not timed)."""
    try:
        from egcvmap_stream.geometry.kernels import warm_up
    except ImportError:
        return False
    warm_up()
    return True


def run_tree(tree: Path, args: argparse.Namespace, where: bool = False) -> dict[str, Any]:
    return measure_in(tree, Path(__file__).resolve(),
                      ["--scenes", str(args.scenes), "--trips", str(args.trips), "--seed", str(args.seed),
                       *(["--where"] if where else [])])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_comparison_options(parser, rounds=2)
    parser.add_argument("--where", action="store_true", help="this checkout's on_fused calls by module")
    parser.add_argument("--measure", action="store_true", help=argparse.SUPPRESS)
    add_smoke_flag(parser, base=Path(__file__).resolve().parents[1], scenes=1, trips=12, rounds=1)
    args = parse_args(parser)
    if args.measure:
        print(json.dumps(measure(args.scenes, args.trips, args.seed, args.where)))
        return
    base = base_checkout(args)
    trees = {"base": base, "current": HERE}
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in trees}
    for _ in range(args.rounds):
        for name, tree in trees.items():
            runs[name].append(run_tree(tree, args, args.where and name == "current" and not runs[name]))
    last = args.seed + args.scenes - 1
    print(f"scenes {args.scenes} (seeds {args.seed}..{last}), {args.trips} trips each, "
          f"{runs['current'][0]['full_fusions']} fusions with the window full per round, "
          f"{args.rounds} rounds; thread CPU ms")
    medians: dict[str, dict[str, float]] = {}
    for name, tree in trees.items():
        rs = runs[name]
        fuse = float(np.median([x for r in rs for x in r["fuse_ms"]]))
        fused = float(np.median([x for r in rs for x in r["on_fused_ms"]]))
        p99 = float(np.percentile([x for r in rs for x in r["on_fused_ms"]], 99))
        medians[name] = {"fuse": fuse, "on_fused": fused, "calls": rs[0]["calls"],
                         "python_calls": rs[0]["python_calls"]}
        where = "this checkout" if tree == HERE else str(tree)
        print(f"{name:>8} ({where}): classical fuse {fuse:6.2f} ms, on_fused {fused:6.2f} ms "
              f"(p99 {p99:6.2f}), calls per fusion {rs[0]['calls']:8.0f} "
              f"({rs[0]['python_calls']:7.0f} Python){', kernels warmed first' if rs[0]['warm_up'] else ''}")
        print(f"{'':>10}of which on_fused {rs[0]['on_fused_calls']:8.0f} "
              f"({rs[0]['on_fused_python_calls']:7.0f} Python)")
    b, c = medians["base"], medians["current"]
    both = (b["fuse"] + b["on_fused"]) / (c["fuse"] + c["on_fused"])
    print(f"   ratio base/current: classical fuse {b['fuse'] / c['fuse']:.2f}x, on_fused "
          f"{b['on_fused'] / c['on_fused']:.2f}x, fuse + on_fused {both:.2f}x, "
          f"calls {b['calls'] / c['calls']:.2f}x ({b['python_calls'] / c['python_calls']:.2f}x Python)")
    if args.where:
        where = runs["current"][0]["where"]
        print(f"on_fused calls per fusion by module (this checkout, {sum(where.values()):.0f} in all):")
        for module, count in where.items():
            print(f"{count:9.0f}  {module}")
    print(f"fusions with the window full on the map the fusion before left unchanged (each window trip "
          f"measured against the same published map again): {runs['current'][0]['unchanged_map']} of "
          f"{runs['current'][0]['full_fusions']}")
    same = runs["base"][0]["keys"] == runs["current"][0]["keys"]
    print(f"publications identical (versions, content hashes, diffs) over {runs['base'][0]['fusions']} "
          f"fusions: {'yes' if same else 'NO'}")


if __name__ == "__main__":
    main()
