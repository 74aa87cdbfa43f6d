"""Classical fusion time per scene.

Simulates scenes (not timed), then times ``ClassicalFuser.fuse`` on each scene's trips on
one core and prints the median, p90 and max milliseconds per scene (best of ``--repeat``
runs), as wall-clock time and as the thread's CPU time (steadier on a shared machine),
with the single-trip fuser alongside for scale. Numpy's thread pools are pinned to one
thread. Trips carry no coverage ring, as in the data set files. ``--kernels``: also the
thread CPU the classical fuse spends inside its compiled (numba) kernels, per scene, and
its share of the fuse (each kernel call timed where the fuser's modules call it).

    .venv/bin/python bench/bench_classical.py [--scenes 50] [--trips 10] [--seed 1000000]
        [--condition normal] [--fleet crowdsourced] [--repeat 3] [--kernels]
"""

from __future__ import annotations

import os

from smoke import add_smoke_flag, parse_args

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import importlib  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import replace  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from egcvmap_stream.domain import Condition, TileExtent  # noqa: E402
from egcvmap_stream.fusion.classical import ClassicalFuser  # noqa: E402
from egcvmap_stream.fusion.single_trip import SingleTripFuser  # noqa: E402
from egcvmap_stream.sim.config import Fleet, SimConfig  # noqa: E402
from egcvmap_stream.sim.scene import simulate_scene  # noqa: E402

#: The compiled kernels of the classical fuse, by the module that calls them (those a
#: checkout lacks are left out, so that older checkouts run too).
_KERNELS = {
    "egcvmap_stream.fusion.clustering": (
        "line_lengths_compiled", "end_tangents_compiled", "fragment_joins_compiled",
        "chain_pieces_compiled", "resample_lines_compiled", "link_roots_compiled",
        "bounding_boxes_compiled"),
    "egcvmap_stream.fusion.cluster_fusion": ("fuse_lines_compiled", "fuse_rings_compiled"),
    "egcvmap_stream.geometry.overlap_kernels": ("line_overlaps_compiled", "lying_along_compiled"),
    "egcvmap_stream.geometry.box_kernels": ("candidate_pairs_compiled",),
    "egcvmap_stream.geometry.clipping": ("clip_lines_compiled",),
}


def time_kernels() -> list[float]:
    """Time every compiled kernel call of the classical fuse from now on; the seconds add up
    in the returned one-element list."""
    spent = [0.0]

    def timed(kernel: Callable[..., Any]) -> Callable[..., Any]:
        def call(*args: Any) -> Any:
            start = time.thread_time()
            try:
                return kernel(*args)
            finally:
                spent[0] += time.thread_time() - start
        return call

    for module_name, names in _KERNELS.items():
        try:
            module = importlib.import_module(module_name)
        except ImportError:
            continue
        for name in names:
            if hasattr(module, name):
                setattr(module, name, timed(getattr(module, name)))
    return spent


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
    parser.add_argument("--kernels", action="store_true", help="also the time inside compiled kernels")
    add_smoke_flag(parser, scenes=2, trips=3, repeat=1)
    args = parse_args(parser)

    config = SimConfig(n_trips=args.trips, condition=Condition(args.condition), fleet=Fleet(args.fleet))
    # Without coverage, as ``fuse-dataset`` sees the data set files.
    scenes = [simulate_scene(args.seed + k, config) for k in range(args.scenes)]
    scenes = [replace(s, trips=tuple(replace(t, coverage_m=None) for t in s.trips)) for s in scenes]
    extent = TileExtent()
    kernel_spent = time_kernels() if args.kernels else None
    for fuser in (SingleTripFuser(), ClassicalFuser()):
        wall_ms, cpu_ms, kernel_ms, kernel_share = [], [], [], []
        n_elements = 0
        for scene in scenes:
            fuser.fuse(scene.trips, extent)  # warm caches
            best_wall = best_cpu = best_kernels = float("inf")
            for _ in range(args.repeat):
                if kernel_spent is not None:
                    kernel_spent[0] = 0.0
                wall, cpu = time.perf_counter(), time.thread_time()
                out = fuser.fuse(scene.trips, extent)
                took = time.thread_time() - cpu
                if took < best_cpu and kernel_spent is not None:
                    best_kernels = kernel_spent[0]
                best_cpu = min(best_cpu, took)
                best_wall = min(best_wall, time.perf_counter() - wall)
            wall_ms.append(1000.0 * best_wall)
            cpu_ms.append(1000.0 * best_cpu)
            kernel_ms.append(1000.0 * best_kernels)
            kernel_share.append(best_kernels / max(best_cpu, 1e-9))
            n_elements += len(out)
        n_in = sum(len(trip.elements) for scene in scenes for trip in scene.trips)
        print(
            f"{fuser.name} ({len(scenes)} scenes x {args.trips} trips, {args.condition}, {args.fleet}; "
            f"{n_in / len(scenes):.0f} input -> {n_elements / len(scenes):.0f} output elements per scene)"
        )
        for label, values in (("wall", wall_ms), ("cpu", cpu_ms)):
            t = np.asarray(values)
            print(
                f"  {label:4s} ms per scene: median {np.median(t):.1f}, p90 {np.percentile(t, 90):.1f}, "
                f"max {t.max():.1f}"
            )
        if kernel_spent is not None and fuser.name == "classical":
            print(f"  cpu ms inside compiled kernels per scene (of the fastest run): median "
                  f"{np.median(kernel_ms):.1f}, {100.0 * np.median(kernel_share):.0f} % of the fuse")


if __name__ == "__main__":
    main()
