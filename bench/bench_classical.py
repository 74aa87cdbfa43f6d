"""Classical fusion time per scene.

Simulates scenes (not timed), then times ``ClassicalFuser.fuse`` on each scene's trips on
one core and prints the median, p90 and max milliseconds per scene, with the single-trip
fuser alongside for scale. Numpy's thread pools are pinned to one thread.

    .venv/bin/python bench/bench_classical.py [--scenes 50] [--trips 10] [--seed 1000000]
        [--condition normal] [--fleet crowdsourced] [--repeat 3]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from egcvmap_stream.domain import Condition, TileExtent  # noqa: E402
from egcvmap_stream.fusion.classical import ClassicalFuser  # noqa: E402
from egcvmap_stream.fusion.single_trip import SingleTripFuser  # noqa: E402
from egcvmap_stream.sim.config import Fleet, SimConfig  # noqa: E402
from egcvmap_stream.sim.scene import simulate_scene  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--scenes", type=int, default=50)
    parser.add_argument("--trips", type=int, default=10)
    parser.add_argument("--seed", type=int, default=1_000_000)
    parser.add_argument(
        "--condition", choices=[c.value for c in Condition if c is not Condition.UNKNOWN], default="normal"
    )
    parser.add_argument("--fleet", choices=[f.value for f in Fleet], default="crowdsourced")
    parser.add_argument("--repeat", type=int, default=3, help="timed runs per scene (the fastest counts)")
    args = parser.parse_args()

    config = SimConfig(n_trips=args.trips, condition=Condition(args.condition), fleet=Fleet(args.fleet))
    scenes = [simulate_scene(args.seed + k, config) for k in range(args.scenes)]
    extent = TileExtent()
    for fuser in (SingleTripFuser(), ClassicalFuser()):
        times_ms = []
        n_elements = 0
        for scene in scenes:
            fuser.fuse(scene.trips, extent)  # warm caches
            best = float("inf")
            for _ in range(args.repeat):
                start = time.perf_counter()
                out = fuser.fuse(scene.trips, extent)
                best = min(best, time.perf_counter() - start)
            times_ms.append(1000.0 * best)
            n_elements += len(out)
        t = np.asarray(times_ms)
        n_in = sum(len(trip.elements) for scene in scenes for trip in scene.trips)
        print(
            f"{fuser.name:12s} {len(scenes)} scenes x {args.trips} trips ({args.condition}, {args.fleet}): "
            f"median {np.median(t):.1f} ms, p90 {np.percentile(t, 90):.1f} ms, "
            f"max {t.max():.1f} ms per scene; "
            f"{n_in / len(scenes):.0f} input -> {n_elements / len(scenes):.0f} output elements per scene"
        )


if __name__ == "__main__":
    main()
