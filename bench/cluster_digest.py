"""A digest of every cluster the clustering makes on a fixed set of scenes.

For refactoring the clustering without changing what it computes: run it on the code before
and after (e.g. in a separate worktree, ``PYTHONPATH=TREE``); equal digests mean every
cluster of every scene, its fused points, members, support and observers, is bit for bit
the same, with the classical fuser's cluster configuration and the shipped learned model's.

    .venv/bin/python bench/cluster_digest.py [--seed 1200000] [--scenes 150] [--fused]

``--fused``: a second digest of what ``ClassicalFuser.fuse`` returns for each scene (classes,
points after clipping, scores, supports), for refactoring the fuser's steps after clustering.

``--compare-with TREE``: also fuse the same scenes with the package in ``TREE`` (a directory
holding another commit's ``egcvmap_stream/``, imported in a subprocess) and compare the two
fusers' outputs element by element: the same elements (class, support, score, number of
points) in the same order, and the largest difference of a point coordinate, metres.

Scenes vary the number of trips (1-10), the condition and the fleet.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from smoke import add_smoke_flag, parse_args

from egcvmap_stream.domain import Condition, TileExtent
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.fusion.clustering import ClusterConfig, cluster_elements
from egcvmap_stream.fusion.learned import cluster_config_from
from egcvmap_stream.sim import Fleet, SimConfig, SimScene, simulate_scene
from egcvmap_stream.weights import read_checkpoint

CONDITIONS = (Condition.NORMAL, Condition.RAIN, Condition.NIGHT)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seed", type=int, default=1_200_000)
    parser.add_argument("--scenes", type=int, default=150)
    parser.add_argument("--fused", action="store_true", help="also digest the classical fuser's output")
    parser.add_argument("--compare-with", type=Path,
                        help="a tree holding another egcvmap_stream/ to compare with")
    parser.add_argument("--dump", type=Path, help=argparse.SUPPRESS)
    add_smoke_flag(parser, scenes=2, compare_with=Path(__file__).resolve().parents[1])
    args = parse_args(parser)
    if args.dump is not None:
        np.savez(args.dump, **fused_arrays(args.seed, args.scenes))
        return
    if args.compare_with is not None:
        compare(args.compare_with, args.seed, args.scenes)
    extent = TileExtent()
    configs = (ClusterConfig(), cluster_config_from(read_checkpoint(None)[0]))
    digest = hashlib.sha256()
    clusters = 0
    fuser = ClassicalFuser()
    fused = hashlib.sha256()
    elements = 0
    for i in range(args.scenes):
        world = scene(args.seed, i)
        for config in configs:
            for c in cluster_elements(world.trips, extent, config):
                clusters += 1
                digest.update(c.cls.value.encode())
                digest.update(c.fused_points.tobytes())
                digest.update(bytes([c.support, c.observed_by]))
                for m in c.members:
                    digest.update(m.points.tobytes())
                    digest.update(bytes([m.trip_index]))
        if args.fused:
            for e in fuser.fuse(world.trips, extent):
                elements += 1
                fused.update(e.cls.value.encode())
                fused.update(np.ascontiguousarray(e.points, dtype=np.float64).tobytes())
                fused.update(repr((e.score, e.support)).encode())
    print(f"{clusters} clusters of {args.scenes} scenes (seeds {args.seed}+): {digest.hexdigest()}")
    if args.fused:
        print(f"{elements} fused elements of the classical fuser: {fused.hexdigest()}")


def scene(seed: int, i: int) -> SimScene:
    return simulate_scene(seed + i, SimConfig(
        n_trips=1 + i % 10, condition=CONDITIONS[i % 3],
        fleet=Fleet.EGO if i % 4 == 3 else Fleet.CROWDSOURCED))


def fused_arrays(seed: int, scenes: int) -> dict[str, np.ndarray]:
    """The classical fuser's output on the scenes as flat arrays: per element its scene, class,
    support, score and number of points; the points one after another."""
    extent = TileExtent()
    fuser = ClassicalFuser()
    rows: list[tuple[int, str, int, float, int]] = []
    points: list[np.ndarray] = [np.zeros((0, 2))]
    for i in range(scenes):
        for e in fuser.fuse(scene(seed, i).trips, extent):
            rows.append((i, e.cls.value, e.support, e.score, len(e.points)))
            points.append(np.asarray(e.points, dtype=np.float64))
    return {"scene": np.array([r[0] for r in rows], dtype=np.int64),
            "cls": np.array([r[1] for r in rows], dtype=str),
            "support": np.array([r[2] for r in rows], dtype=np.int64),
            "score": np.array([r[3] for r in rows], dtype=np.float64),
            "size": np.array([r[4] for r in rows], dtype=np.int64),
            "points": np.concatenate(points)}


def compare(tree: Path, seed: int, scenes: int) -> None:
    """Fuse the scenes with ``tree``'s package (a subprocess) and with this one; print how they differ."""
    if not (tree / "egcvmap_stream").is_dir():
        raise SystemExit(f"error: --compare-with: {tree} holds no egcvmap_stream/")
    with tempfile.TemporaryDirectory(prefix="cluster-digest-") as scratch:
        dump = Path(scratch) / "other.npz"
        out = subprocess.run(
            [sys.executable, str(Path(__file__).resolve()), "--dump", str(dump), "--seed", str(seed),
             "--scenes", str(scenes)],
            env=dict(os.environ, PYTHONPATH=str(tree.resolve())), capture_output=True, text=True, check=False)
        if out.returncode != 0:
            raise SystemExit(f"error: --compare-with: fusing with {tree} failed:\n{out.stderr.strip()}")
        with np.load(dump) as loaded:
            other = {k: loaded[k] for k in loaded.files}
    mine = fused_arrays(seed, scenes)
    same = all(np.array_equal(mine[k], other[k]) for k in ("scene", "cls", "support", "score", "size"))
    print(f"classical fuser against {tree} on {scenes} scenes: {len(mine['size'])} and "
          f"{len(other['size'])} elements, classes, supports, scores and sizes "
          f"{'identical' if same else 'DIFFERENT'}")
    if same:
        diff = np.abs(mine["points"] - other["points"]).max(axis=1, initial=0.0)
        print(f"  points: {int((diff > 0).sum())} of {len(diff)} differ, largest difference "
              f"{float(diff.max(initial=0.0)):.3g} m")


if __name__ == "__main__":
    main()
