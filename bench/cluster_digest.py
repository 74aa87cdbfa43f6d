"""A digest of every cluster the clustering makes on a fixed set of scenes.

For refactoring the clustering without changing what it computes: run it on the code before
and after (e.g. in a separate worktree, ``PYTHONPATH=TREE``); equal digests mean every
cluster of every scene, its fused points, members, support and observers, is bit for bit
the same, with the classical fuser's cluster configuration and the shipped learned model's.

    .venv/bin/python bench/cluster_digest.py [--seed 1200000] [--scenes 150] [--fused]

``--fused``: a second digest of what ``ClassicalFuser.fuse`` returns for each scene (classes,
points after clipping, scores, supports), for refactoring the fuser's steps after clustering.

Scenes vary the number of trips (1-10), the condition and the fleet.
"""

from __future__ import annotations

import argparse
import hashlib

import numpy as np
from smoke import add_smoke_flag, parse_args

from egcvmap_stream.domain import Condition, TileExtent
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.fusion.clustering import ClusterConfig, cluster_elements
from egcvmap_stream.fusion.learned import cluster_config_from
from egcvmap_stream.sim import Fleet, SimConfig, simulate_scene
from egcvmap_stream.weights import read_checkpoint

CONDITIONS = (Condition.NORMAL, Condition.RAIN, Condition.NIGHT)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seed", type=int, default=1_200_000)
    parser.add_argument("--scenes", type=int, default=150)
    parser.add_argument("--fused", action="store_true", help="also digest the classical fuser's output")
    add_smoke_flag(parser, scenes=2)
    args = parse_args(parser)
    extent = TileExtent()
    configs = (ClusterConfig(), cluster_config_from(read_checkpoint(None)[0]))
    digest = hashlib.sha256()
    clusters = 0
    fuser = ClassicalFuser()
    fused = hashlib.sha256()
    elements = 0
    for i in range(args.scenes):
        scene = simulate_scene(args.seed + i, SimConfig(
            n_trips=1 + i % 10, condition=CONDITIONS[i % 3],
            fleet=Fleet.EGO if i % 4 == 3 else Fleet.CROWDSOURCED))
        for config in configs:
            for c in cluster_elements(scene.trips, extent, config):
                clusters += 1
                digest.update(c.cls.value.encode())
                digest.update(c.fused_points.tobytes())
                digest.update(bytes([c.support, c.observed_by]))
                for m in c.members:
                    digest.update(m.points.tobytes())
                    digest.update(bytes([m.trip_index]))
        if args.fused:
            for e in fuser.fuse(scene.trips, extent):
                elements += 1
                fused.update(e.cls.value.encode())
                fused.update(np.ascontiguousarray(e.points, dtype=np.float64).tobytes())
                fused.update(repr((e.score, e.support)).encode())
    print(f"{clusters} clusters of {args.scenes} scenes (seeds {args.seed}+): {digest.hexdigest()}")
    if args.fused:
        print(f"{elements} fused elements of the classical fuser: {fused.hexdigest()}")


if __name__ == "__main__":
    main()
