"""Duplicate lines among the fused elements, and what down-scoring them does to AP.

On validation scenes (seeds below the test range; nothing here is tuned on test sets),
for classical fusion and the shipped learned model, with and without the learned
decoding's duplicate suppression (``model.inference.suppress_duplicates``: a line lying
along a better scored one of its class, mean distance within the radius, has its score
multiplied by the factor):

* the false positives ranked above 90 % recall at the 1.0 m threshold, by kind: *dup*
  (within 1.0 m of a truth element a better scored prediction took), *near* (1.0-1.5 m),
  *far* (no truth element within 1.5 m);
* mAP on the same scenes for each setting of ``--settings RADIUS:FACTOR,...``.

    .venv/bin/python experiments/duplicate_suppression.py [--set 850000|800000] [--scenes 90]
        [--settings 1.5:0.3,1.0:0.3,...] [--checkpoint PATH]

``--set 850000``: normal, rain and night in turn, crowdsourced, every layout family;
``--set 800000``: the training's validation scenes (conditions and fleets in turn, the
training families only).
"""

from __future__ import annotations

import argparse
import collections
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from smoke import add_smoke_flag, parse_args

from egcvmap_stream.commands.train_data import training_families
from egcvmap_stream.domain import Condition, ElementClass, MapElement, TileExtent
from egcvmap_stream.evaluation import EvalConfig, _prepare, evaluate, nearest_chamfer
from egcvmap_stream.fusers import load_learned_fuser
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.model.inference import suppress_duplicates
from egcvmap_stream.sim import Fleet, SimConfig, SimScene, simulate_scene

CONDITIONS = (Condition.NORMAL, Condition.RAIN, Condition.NIGHT)
HELD_OUT_FAMILY = "skewed_junction"


def scenes_of(first: int, n: int) -> list[SimScene]:
    if first == 800_000:
        families = training_families(HELD_OUT_FAMILY)
        return [
            simulate_scene(first + i, SimConfig(
                condition=CONDITIONS[i % 3], fleet=Fleet.EGO if (i // 3) % 3 == 2 else Fleet.CROWDSOURCED,
                families=families))
            for i in range(n)
        ]
    return [simulate_scene(first + i, SimConfig(n_trips=10, condition=CONDITIONS[i % 3])) for i in range(n)]


def false_positive_kinds(
    scenes: Sequence[SimScene],
    preds: Sequence[Sequence[MapElement]],
    cls: ElementClass,
    threshold: float = 1.0,
) -> collections.Counter[str]:
    """Kinds of the false positives ranked above the prediction reaching 90 % of the true positives."""
    config = EvalConfig()
    rows: list[tuple[float, str]] = []
    for scene, pred in zip(scenes, preds, strict=True):
        gt, _ = _prepare(scene.ground_truth, cls, config, clip=True)
        q, scores = _prepare(pred, cls, config, clip=False)
        if len(q) == 0:
            continue
        if len(gt) == 0:
            rows += [(float(x), "far") for x in scores]
            continue
        dist, nearest = nearest_chamfer(q, gt, 1.5)
        taken: set[int] = set()
        for k in np.argsort(-scores, kind="stable"):
            if dist[k] <= threshold:
                kind = "dup" if int(nearest[k]) in taken else "tp"
                taken.add(int(nearest[k]))
            else:
                kind = "near" if dist[k] <= 1.5 else "far"
            rows.append((float(scores[k]), kind))
    rows.sort(key=lambda r: -r[0])
    n_tp = sum(1 for _, kind in rows if kind == "tp")
    seen = 0
    out: collections.Counter[str] = collections.Counter()
    for _, kind in rows:
        if kind == "tp":
            seen += 1
            if seen >= 0.9 * n_tp:
                break
        else:
            out[kind] += 1
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--set", type=int, choices=(850_000, 800_000), default=850_000)
    parser.add_argument("--scenes", type=int, default=90)
    parser.add_argument("--settings", default="1.5:0.3,1.0:0.3,2.0:0.3,1.5:0.1,1.0:0.0,0.5:0.0")
    parser.add_argument("--checkpoint", default=None,
                        help="weights of the learned fuser: a file or package:NAME (default: the default "
                        "shipped ones)")
    add_smoke_flag(parser, scenes=2, settings="1.5:0.3")
    args = parse_args(parser)
    extent = TileExtent()
    scenes = scenes_of(args.set, args.scenes)
    gts = [s.ground_truth for s in scenes]
    learned = load_learned_fuser(args.checkpoint, duplicate_factor=1.0)
    outputs = {
        "classical": [ClassicalFuser().fuse(s.trips, extent) for s in scenes],
        "learned": [learned.fuse(s.trips, extent) for s in scenes],
    }
    settings = [tuple(float(x) for x in item.split(":")) for item in args.settings.split(",")]
    print(f"{args.scenes} scenes from seed {args.set}\n")
    print("| fuser | duplicates suppressed | false lane dividers above 90 % recall (dup / near / far) "
          "| mAP |")
    print("|---|---|---|---|")
    for name, preds in outputs.items():
        variants = [("no", preds)] + [
            (f"radius {r:g} m, factor {f:g}", [suppress_duplicates(p, r, f) for p in preds])
            for r, f in settings
        ]
        for label, p in variants:
            fp = false_positive_kinds(scenes, p, ElementClass.LANE_DIVIDER)
            result = evaluate(gts, p)
            print(f"| {name} | {label} | {fp['dup']} / {fp['near']} / {fp['far']} | {result.mean_ap:.2f} |",
                  flush=True)


if __name__ == "__main__":
    main()
