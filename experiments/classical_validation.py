"""How the classical fuser's parameters were chosen: variants on validation scenes.

Simulates validation scenes (seeds from 900,000: disjoint from the test seeds from
1,000,000 and from training seeds, which stay below 900,000), fuses them in process with
each variant of ``ClassicalConfig`` (trips without coverage rings, as ``fuse-dataset``
sees the data set files) and prints a markdown table of AP per class and mAP per
condition. The defaults are the variant named ``default``.

    .venv/bin/python experiments/classical_validation.py [--scenes 100] [--seed 900000]
        [--conditions normal,night]
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from smoke import add_smoke_flag, parse_args

from egcvmap_stream.domain import Condition, TileExtent
from egcvmap_stream.evaluation import evaluate
from egcvmap_stream.fusion.classical import ClassicalConfig, ClassicalFuser
from egcvmap_stream.sim.config import SimConfig
from egcvmap_stream.sim.scene import simulate_scene

BASE = ClassicalConfig()
C = BASE.cluster
VARIANTS: dict[str, ClassicalConfig] = {
    "default": BASE,
    "ends need 2 members": replace(BASE, cluster=replace(C, lane_end_support=2, stop_end_support=2)),
    "min_support 2": replace(BASE, min_support=2),
    "score = plain share": replace(BASE, few_trips_discount=0.0),
    "keep duplicates": replace(BASE, drop_duplicates=False),
    "no fragment joining": replace(BASE, cluster=replace(C, fragment_gap_m=0.0)),
    "join gaps without evidence": replace(BASE, cluster=replace(C, fragment_free_gap_m=float("inf"))),
    "lane link radius 0.7 m": replace(BASE, cluster=replace(C, lane_link_radius_m=0.7)),
    "lane link radius 1.4 m": replace(BASE, cluster=replace(C, lane_link_radius_m=1.4)),
    "stop link radius 1.0 m": replace(BASE, cluster=replace(C, stop_link_radius_m=1.0)),
    "trim 0.6 m": replace(BASE, cluster=replace(C, trim_m=0.6)),
    "crosswalk link 2.0 m": replace(BASE, cluster=replace(C, crosswalk_link_m=2.0)),
}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--scenes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=900_000)
    parser.add_argument("--conditions", default="normal,night")
    add_smoke_flag(parser, scenes=2, conditions="normal")
    args = parse_args(parser)
    extent = TileExtent()
    conditions = args.conditions.split(",")
    data = {}
    for condition in conditions:
        scenes = [
            simulate_scene(args.seed + k, SimConfig(condition=Condition(condition)))
            for k in range(args.scenes)
        ]
        data[condition] = (
            [s.ground_truth for s in scenes],
            [tuple(replace(t, coverage_m=None) for t in s.trips) for s in scenes],
        )
    head = " | ".join(f"{c} lane / stop / cross / mAP" for c in conditions)
    print(f"| variant | {head} |")
    print("|---|" + "---|" * len(conditions))
    for name, config in VARIANTS.items():
        fuser = ClassicalFuser(config)
        cells = []
        for condition in conditions:
            gts, trips = data[condition]
            r = evaluate(gts, [fuser.fuse(t, extent) for t in trips])
            per_class = " / ".join(f"{r.ap[c]:.1f}" for c in ("lane_divider", "stop_line", "crosswalk"))
            cells.append(f"{per_class} / **{r.mean_ap:.1f}**")
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
