"""What a window trip's coverage polygon costs held, and what testing its ring costs instead.

Two figures behind the updater keeping its window trips' rings instead of their prepared
polygons and testing the rings themselves (``updater/window_evidence.py``,
``coverage.ring_contains``):

* resident memory per polygon: ``--polygons`` valid polygons made of random star-shaped
  rings of ``--vertices`` points, then prepared and queried once (GEOS builds its locator
  index then), read from ``/proc/self/statm`` (GEOS allocates outside Python's heap, where
  tracemalloc does not look);
* thread CPU per fusion of a ``--trips``-trip window, each trip's coverage tested at
  ``--points`` points: held prepared polygons (``shapely.contains_xy``) against the rings
  tested by the compiled kernel per fusion (``evidence_of``), alternating ``--rounds``
  times, ``--repeats`` fusions each.

Run: ``.venv/bin/python bench/bench_window_evidence.py [--vertices 12,40] [--trips 10]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import shapely
from smoke import add_smoke_flag, parse_args

from egcvmap_stream.domain import ElementClass, LocalTrip, MapElement, TileExtent
from egcvmap_stream.updater.evidence import EvidenceConfig
from egcvmap_stream.updater.window_evidence import evidence_of, kept_evidence


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def _ring(rng: np.random.Generator, vertices: int) -> np.ndarray:
    angles = np.sort(rng.uniform(0.0, 2 * np.pi, vertices))
    radii = rng.uniform(30.0, 40.0, vertices)
    return np.c_[radii * np.cos(angles), radii * np.sin(angles)]


def polygon_bytes(rng: np.random.Generator, vertices: int, n: int) -> tuple[float, float]:
    """Resident bytes per polygon: made, then prepared and queried once."""
    rings = [_ring(rng, vertices) for _ in range(n)]
    start = _rss_bytes()
    polygons = [shapely.make_valid(shapely.polygons(np.vstack([r, r[:1]]))) for r in rings]
    made = _rss_bytes()
    points = rng.uniform(-40.0, 40.0, (50, 2))
    for polygon in polygons:
        shapely.prepare(polygon)
        shapely.contains_xy(polygon, points[:, 0], points[:, 1])
    return (made - start) / n, (_rss_bytes() - made) / n


def fusion_ms(rng: np.random.Generator, vertices: int, trips_n: int, points_n: int, rounds: int,
              repeats: int) -> dict[str, float]:
    """Median thread CPU ms per fusion: the window's coverage tested, polygons held or rings."""
    lines = [MapElement(ElementClass.LANE_DIVIDER, rng.uniform(-30, 30, (4, 2))) for _ in range(trips_n)]
    trips = [LocalTrip("v", f"t{i}", 0, (line,), coverage_m=_ring(rng, vertices))
             for i, line in enumerate(lines)]
    observations = [{ElementClass.LANE_DIVIDER: t.elements[0].points[None]} for t in trips]
    pairs = list(zip(observations, trips, strict=True))
    kept = [kept_evidence(o, t, TileExtent(), EvidenceConfig()) for o, t in pairs]
    held = [shapely.make_valid(shapely.polygons(np.vstack([r, r[:1]])))
            for t in trips if (r := t.coverage_m) is not None]
    shapely.prepare(held)
    points = rng.uniform(-40.0, 40.0, (points_n, 2))

    def with_held() -> None:
        for polygon in held:
            shapely.contains_xy(polygon, points[:, 0], points[:, 1])

    def rings_per_fusion() -> None:
        for evidence in evidence_of(kept, trips):
            evidence.covers(points)

    cases = {"polygons held": with_held, "rings tested": rings_per_fusion}
    times: dict[str, list[float]] = {name: [] for name in cases}
    for case in cases.values():
        case()  # the held polygons' indexes built, the kernel loaded, before timing
    for _ in range(rounds):
        for name, case in cases.items():
            start = time.thread_time()
            for _ in range(repeats):
                case()
            times[name].append((time.thread_time() - start) / repeats * 1e3)
    return {name: statistics.median(t) for name, t in times.items()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vertices", default="12,40", help="ring sizes, comma-separated")
    parser.add_argument("--polygons", type=int, default=20_000)
    parser.add_argument("--trips", type=int, default=10)
    parser.add_argument("--points", type=int, default=600, help="points tested per trip and fusion")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=200)
    add_smoke_flag(parser, vertices="12", polygons=50, trips=2, points=10, rounds=1, repeats=2)
    args = parse_args(parser)
    rng = np.random.default_rng(7)
    for vertices in map(int, args.vertices.split(",")):
        made, prepared = polygon_bytes(rng, vertices, args.polygons)
        ms = fusion_ms(rng, vertices, args.trips, args.points, args.rounds, args.repeats)
        print(f"{vertices}-point rings: resident {made:.0f} B per polygon made, +{prepared:.0f} B "
              f"prepared and queried; per fusion of {args.trips} trips x {args.points} points: "
              + ", ".join(f"{name} {v:.2f} ms" for name, v in ms.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
