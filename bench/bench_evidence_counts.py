"""The evidence's point test (``count_kernels.grouped_near_shares_compiled``: whether enough of
an element's points lie near a trip's pieces), two checkouts side by side on the same inputs.

Streams simulated single-tile scenes trip by trip through a ``TileUpdater`` (default
configuration, classical fuser) as ``bench/bench_hotpaths.py`` does, in this checkout,
keeping the arguments of every call the updater's evidence makes to the kernel. Then each
checkout (``--base``: a directory holding another commit of the package, unpacked with
``git archive``; and this one) loads the kernel in its own subprocess (``PYTHONPATH`` set to
it, one thread) and runs all the kept calls ``--repeats`` times; the subprocesses alternate
``--rounds`` times. A checkout from before that kernel answers with what its evidence did:
``grouped_near_counts_compiled``, then each count's share against ``observe_share``. Prints
each checkout's best time for all calls, the ratio base / current, and whether both answered
the same, call by call.

    .venv/bin/python bench/bench_evidence_counts.py --base /tmp/base [--scenes 4] [--trips 24]
        [--rounds 3] [--repeats 5]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import hashlib  # noqa: E402
import json  # noqa: E402
import pickle  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

from checkouts import add_comparison_options, base_checkout, measure_in  # noqa: E402
from smoke import add_smoke_flag, parse_args  # noqa: E402

HERE = Path(__file__).resolve().parents[1]


def capture(scenes: int, trips: int, seed: int, out: Path) -> int:
    """Keep the arguments of every kernel call of the streamed scenes in ``out``; their number."""
    from bench_hotpaths import fusion_requests, scene_batches

    from egcvmap_stream.fusers import make_fuser
    from egcvmap_stream.tiles import tile_of
    from egcvmap_stream.updater import UpdaterConfig, evidence

    kept: list[tuple[Any, ...]] = []
    kernel = evidence.grouped_near_shares_compiled

    def keeping(*args: Any) -> Any:
        kept.append(args)
        return kernel(*args)

    evidence.grouped_near_shares_compiled = keeping  # type: ignore[assignment]
    tile = tile_of(-122.42, 37.77)
    config = UpdaterConfig()
    fuser = make_fuser("classical")
    for batches in scene_batches(tile, scenes, trips, seed):
        updater = config.build(tile)
        for _, request, deadline in fusion_requests(updater, batches):
            updater.on_fused(request, fuser.fuse(request.trips, request.extent), deadline, fuser.name,
                             fuser.model_id)
    out.write_bytes(pickle.dumps(kept))
    return len(kept)


def measure(calls_file: Path, repeats: int) -> dict[str, Any]:
    """In the checkout on ``PYTHONPATH``: the best time over ``repeats`` runs of every call."""
    import numpy as np

    from egcvmap_stream.geometry import count_kernels

    count_kernels.warm_up()
    calls = pickle.loads(calls_file.read_bytes())
    shares = getattr(count_kernels, "grouped_near_shares_compiled", None)

    def answer(px: Any, py: Any, taken: Any, radii: Any, share: float, *index: Any) -> Any:
        if shares is not None:
            return shares(px, py, taken, radii, share, *index)
        counts = count_kernels.grouped_near_counts_compiled(px, py, taken, radii, *index)
        return counts / np.maximum(np.add.reduce(taken, axis=1), 1) >= share  # as its evidence compared

    digest = hashlib.sha256(b"".join(answer(*c).tobytes() for c in calls)).hexdigest()
    best = float("inf")
    for _ in range(repeats):
        started = time.thread_time()
        for c in calls:
            answer(*c)
        best = min(best, time.thread_time() - started)
    return {"ms": best * 1e3, "digest": digest}


def run_tree(tree: Path, calls_file: Path, repeats: int) -> dict[str, Any]:
    return measure_in(tree, Path(__file__).resolve(), [str(calls_file), "--repeats", str(repeats)])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_comparison_options(parser, rounds=3)
    parser.add_argument("--repeats", type=int, default=5, help="runs of all calls per round (best taken)")
    parser.add_argument("--measure", type=Path, help=argparse.SUPPRESS)
    add_smoke_flag(parser, base=HERE, scenes=1, trips=12, rounds=1, repeats=1)
    args = parse_args(parser)
    if args.measure is not None:
        print(json.dumps(measure(args.measure, args.repeats)))
        return
    base = base_checkout(args)
    with tempfile.TemporaryDirectory(prefix="egcvmap-counts-") as scratch:
        calls_file = Path(scratch) / "calls.pkl"
        n = capture(args.scenes, args.trips, args.seed, calls_file)
        trees = {"base": base, "current": HERE}
        runs: dict[str, list[dict[str, Any]]] = {name: [] for name in trees}
        for _ in range(args.rounds):
            for name, tree in trees.items():
                runs[name].append(run_tree(tree, calls_file, args.repeats))
    print(f"scenes {args.scenes} (seeds {args.seed}..{args.seed + args.scenes - 1}), {args.trips} trips "
          f"each: {n} kernel calls; thread CPU ms for all of them, best of {args.repeats} per round, "
          f"{args.rounds} rounds")
    best = {name: min(r["ms"] for r in rs) for name, rs in runs.items()}
    for name, tree in trees.items():
        where = "this checkout" if tree == HERE else str(tree)
        rounds = ", ".join(f"{r['ms']:.1f}" for r in runs[name])
        print(f"{name:>8} ({where}): best {best[name]:.1f} ms (rounds: {rounds})")
    print(f"   ratio base/current: {best['base'] / best['current']:.2f}x")
    same = runs["base"][0]["digest"] == runs["current"][0]["digest"]
    print(f"answers identical, call by call: {'yes' if same else 'NO'}")


if __name__ == "__main__":
    main()
