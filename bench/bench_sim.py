"""Simulator speed: milliseconds per single-tile scene (per family and overall) and per district.

    .venv/bin/python bench/bench_sim.py [--scenes 140] [--trips 10] [--seed 500000] [--district-trips 150]

Reports wall-clock and process CPU time (CPU time is what matters on a shared machine);
one warm-up scene runs first. Single-threaded numpy/shapely.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections import defaultdict

from smoke import add_smoke_flag, parse_args

from egcvmap_stream.sim import DistrictConfig, SimConfig, simulate_district, simulate_scene


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--scenes", type=int, default=140)
    parser.add_argument("--trips", type=int, default=10)
    parser.add_argument("--seed", type=int, default=500_000)
    parser.add_argument("--district-trips", type=int, default=150)
    add_smoke_flag(parser, scenes=2, trips=2, district_trips=3)
    args = parse_args(parser)

    config = SimConfig(n_trips=args.trips)
    simulate_scene(args.seed - 1, config)
    per_family: dict[str, list[float]] = defaultdict(list)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    for seed in range(args.seed, args.seed + args.scenes):
        c0 = time.process_time()
        scene = simulate_scene(seed, config)
        per_family[scene.family].append((time.process_time() - c0) * 1000)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    print(f"single-tile scenes, {args.trips} trips each, seeds {args.seed}..{args.seed + args.scenes - 1}")
    print(
        f"  overall: {wall / args.scenes * 1000:.1f} ms/scene wall, "
        f"{cpu / args.scenes * 1000:.1f} ms/scene CPU"
    )
    for family, ms in sorted(per_family.items()):
        print(
            f"  {family:18s} n={len(ms):3d}  median {statistics.median(ms):6.1f} ms CPU  max {max(ms):6.1f}"
        )

    dconf = DistrictConfig(n_trips=args.district_trips)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    district = simulate_district(args.seed, dconf)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    print(
        f"district {dconf.tiles_x}x{dconf.tiles_y} tiles, {len(district.trips)} trips: "
        f"{wall:.2f} s wall, {cpu:.2f} s CPU"
    )


if __name__ == "__main__":
    main()
