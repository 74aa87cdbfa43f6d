"""The learned-fusion tables of docs/RESULTS.md, from held-out simulated test sets.

    .venv/bin/python experiments/experiments.py [--scenes 200] [--repeats 3] [--anchored PATH]
        [--paper PATH] [--ablation A=PATH,B=PATH,...] [--tables main,fleet,conditions,ablation,variants]
        [--cache runs/experiments]

Test sets: ten-trip scenes, seeds ``1_000_000 + 10_000 k`` (k < repeats), 200 scenes each,
per condition (normal, rain, night); the held-out layout family (never trained on) with the
conditions in turn; ego fleets. Means and the spread (standard deviation) over the
``repeats`` seed sets are reported. Training never used seeds >= 800,000, and nothing here
feeds back into training or thresholds.

Rows of each table are cached per (fuser, weights hash, test set) under ``--cache`` so a
table can be regenerated without re-fusing.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import pickle
import statistics
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from smoke import SCRATCH, add_smoke_flag, parse_args

import egcvmap_stream.fusion
from egcvmap_stream.domain import Condition, LocalTrip, MapElement, TileExtent
from egcvmap_stream.evaluation import evaluate
from egcvmap_stream.fusers import load_learned_fuser
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.fusion.learned import LearnedFuser
from egcvmap_stream.fusion.single_trip import SingleTripFuser
from egcvmap_stream.sim import Fleet, SimConfig, SimScene, simulate_scene

HELD_OUT_FAMILY = "skewed_junction"
CONDITIONS = (Condition.NORMAL, Condition.RAIN, Condition.NIGHT)
CLASSES = ("lane_divider", "stop_line", "crosswalk")
EXTENT = TileExtent()


def test_set(kind: str, k: int, n: int, trips: int = 10) -> list[SimScene]:
    """``kind``: a condition name, ``unseen`` (held-out family, conditions in turn), ``ego-<condition>``."""
    first = 1_000_000 + 10_000 * k
    if kind == "unseen":
        return [
            simulate_scene(
                first + i, SimConfig(n_trips=trips, condition=CONDITIONS[i % 3], families=(HELD_OUT_FAMILY,))
            )
            for i in range(n)
        ]
    fleet = Fleet.CROWDSOURCED
    if kind.startswith("ego-"):
        fleet, kind = Fleet.EGO, kind[4:]
    cfg = SimConfig(n_trips=trips, condition=Condition(kind), fleet=fleet)
    return [simulate_scene(first + i, cfg) for i in range(n)]


Fuse = Callable[[Sequence[LocalTrip], TileExtent], list[MapElement]]


def score(scenes: list[SimScene], fuse: Fuse, max_trips: int | None = None) -> dict[str, float]:
    preds = [fuse(s.trips if max_trips is None else s.trips[-max_trips:], EXTENT) for s in scenes]
    r = evaluate([s.ground_truth for s in scenes], preds)
    return {"mAP": r.mean_ap, **r.ap}


class Runner:
    def __init__(self, args: argparse.Namespace) -> None:
        self.n = args.scenes
        self.repeats = args.repeats
        self.cache_dir: Path = args.cache
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        self.cache_file = self.cache_dir / f"results-n{self.n}.json"
        self.cache: dict[str, dict[str, float]] = (
            json.loads(self.cache_file.read_text()) if self.cache_file.is_file() else {}
        )
        self.scenes: dict[tuple[str, int], list[SimScene]] = {}

    def sets(self, kind: str) -> list[list[SimScene]]:
        out = []
        for k in range(self.repeats):
            if (kind, k) not in self.scenes:
                path = self.cache_dir / f"scenes-{kind}-{k}-n{self.n}.pkl"
                if path.is_file():
                    self.scenes[(kind, k)] = pickle.loads(path.read_bytes())
                else:
                    self.scenes[(kind, k)] = test_set(kind, k, self.n)
                    path.write_bytes(pickle.dumps(self.scenes[(kind, k)]))
            out.append(self.scenes[(kind, k)])
        return out

    def _write(self) -> None:
        """Merge with what other runs wrote meanwhile, then replace the file atomically."""
        merged = json.loads(self.cache_file.read_text()) if self.cache_file.is_file() else {}
        merged.update(self.cache)
        self.cache = merged
        tmp = self.cache_file.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps(merged, indent=1, sort_keys=True))
        tmp.replace(self.cache_file)

    def result(
        self, fuser_key: str, fuse: Fuse, kind: str, max_trips: int | None = None
    ) -> list[dict[str, float]]:
        rows = []
        for k in range(self.repeats):
            key = f"{fuser_key}|{kind}|{k}|{max_trips}"
            if key not in self.cache and self.cache_file.is_file():  # another run may have it
                self.cache.update(json.loads(self.cache_file.read_text()))
            if key not in self.cache:
                self.cache[key] = score(self.sets(kind)[k], fuse, max_trips)
                self._write()
                print(f"  {key}: mAP {self.cache[key]['mAP']:.2f}", file=sys.stderr, flush=True)
            rows.append(self.cache[key])
        return rows


def classical_key() -> str:
    """Classical results are keyed by the fusion code they came from (it changes more often)."""
    digest = hashlib.sha256()
    fusion = Path(egcvmap_stream.fusion.__file__).parent
    for path in [*sorted(fusion.glob("*.py")), *sorted((fusion.parent / "geometry").glob("*.py"))]:
        if path.name != "learned.py":
            digest.update(path.read_bytes())
    return f"classical/{digest.hexdigest()[:10]}"


def mean_sd(rows: list[dict[str, float]], field: str) -> str:
    values = [r[field] for r in rows]
    sd = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{statistics.mean(values):.2f} ± {sd:.2f}"


def key_of(fuser: LearnedFuser) -> str:
    return fuser.model_id.split("(")[0]


def summary(r: Runner, learned: LearnedFuser) -> dict[str, object]:
    """The main table as plain numbers (for the model card)."""
    classical = ClassicalFuser()
    out: dict[str, object] = {
        "test_sets": f"{r.repeats} x {r.n} ten-trip scenes per row, seeds 1000000 + 10000 k"
    }
    for kind in [c.value for c in CONDITIONS] + ["unseen"]:
        rc = r.result(classical_key(), classical.fuse, kind)
        rl = r.result(key_of(learned), learned.fuse, kind)
        name = f"{HELD_OUT_FAMILY} (held out)" if kind == "unseen" else kind
        out[name] = {
            "learned_mAP": [round(x["mAP"], 2) for x in rl],
            "classical_mAP": [round(x["mAP"], 2) for x in rc],
        }
    return out


def table_main(r: Runner, learned: LearnedFuser) -> list[str]:
    classical = ClassicalFuser()
    lines = [
        "| test set | fuser | AP_lane | AP_stop | AP_cross | mAP | learned - classical (per seed set) |",
        "|---|---|---|---|---|---|---|",
    ]
    for kind in [c.value for c in CONDITIONS] + ["unseen"]:
        rc = r.result(classical_key(), classical.fuse, kind)
        rl = r.result(key_of(learned), learned.fuse, kind)
        deltas = [b["mAP"] - a["mAP"] for a, b in zip(rc, rl, strict=True)]
        label = f"{HELD_OUT_FAMILY} (held-out family)" if kind == "unseen" else kind
        for name, rows in (("classical", rc), ("learned", rl)):
            extra = " ".join(f"{d:+.2f}" for d in deltas) if name == "learned" else ""
            lines.append(
                f"| {label} | {name} | "
                + " | ".join(mean_sd(rows, c) for c in CLASSES)
                + f" | {mean_sd(rows, 'mAP')} | {extra} |"
            )
    return lines


def table_fleet(r: Runner, learned: LearnedFuser) -> list[str]:
    classical = ClassicalFuser()
    lines = ["| fleet | single trip | classical | learned |", "|---|---|---|---|"]
    for kind, label in (("ego-normal", "ego (one vehicle, repeated trips)"), ("normal", "crowdsourced")):
        row = [
            mean_sd(r.result("single-trip", SingleTripFuser().fuse, kind), "mAP"),
            mean_sd(r.result(classical_key(), classical.fuse, kind), "mAP"),
            mean_sd(r.result(key_of(learned), learned.fuse, kind), "mAP"),
        ]
        lines.append(f"| {label} | " + " | ".join(row) + " |")
    return lines


def table_conditions(r: Runner, learned: LearnedFuser) -> list[str]:
    classical = ClassicalFuser()
    lines = [
        "| condition | single trip | classical (10 trips) | learned (10 trips) | learned - single |",
        "|---|---|---|---|---|",
    ]
    for c in CONDITIONS:
        single = r.result("single-trip", SingleTripFuser().fuse, c.value)
        fused = r.result(key_of(learned), learned.fuse, c.value)
        gain = statistics.mean(b["mAP"] - a["mAP"] for a, b in zip(single, fused, strict=True))
        lines.append(
            f"| {c.value} | {mean_sd(single, 'mAP')} | "
            f"{mean_sd(r.result(classical_key(), classical.fuse, c.value), 'mAP')} | "
            f"{mean_sd(fused, 'mAP')} | {gain:+.2f} |"
        )
    return lines


ABLATION_ROWS = {
    "A": "at most 3 trips",
    "B": "10 trips",
    "C": "+ trip positional encoding",
    "D": "+ segmentation branch",
    "E": "both",
}


def table_ablation(r: Runner, checkpoints: dict[str, str]) -> list[str]:
    lines = [
        "| row | setting | checkpoint | AP_lane | AP_stop | AP_cross | mAP (normal) |",
        "|---|---|---|---|---|---|---|",
    ]
    for row, label in ABLATION_ROWS.items():
        # row A is row B's model fed only the newest three trips of each tile
        path = checkpoints.get(row, checkpoints.get("B") if row == "A" else None)
        if path is None:
            lines.append(f"| {row} | {label} | not trained | | | | |")
            continue
        fuser = load_learned_fuser(path)
        rows = r.result(key_of(fuser), fuser.fuse, "normal", max_trips=3 if row == "A" else None)
        lines.append(
            f"| {row} | {label} | {key_of(fuser)} | "
            + " | ".join(mean_sd(rows, c) for c in CLASSES)
            + f" | {mean_sd(rows, 'mAP')} |"
        )
    return lines


def table_variants(r: Runner, variants: dict[str, LearnedFuser]) -> list[str]:
    lines = [
        "| configuration | checkpoint | training (card) | AP_lane | AP_stop | AP_cross | mAP (normal) |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, fuser in variants.items():
        card = fuser.card
        budget = f"{card.get('step', '?')} steps x 8 tiles, {card.get('minutes', '?')} min"
        rows = r.result(key_of(fuser), fuser.fuse, "normal")
        lines.append(
            f"| {name} | {key_of(fuser)} | {budget} | "
            + " | ".join(mean_sd(rows, c) for c in CLASSES)
            + f" | {mean_sd(rows, 'mAP')} |"
        )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--scenes", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--anchored", default=None, help="anchored checkpoint (default: the shipped one)")
    parser.add_argument("--paper", default=None, help="paper-configuration checkpoint")
    parser.add_argument("--ablation", default="", help="A=PATH,B=PATH,... (rows of the ablation table)")
    parser.add_argument("--variants", default="", help="NAME=PATH,... more rows of the variants table")
    parser.add_argument("--ablation-title", default="equal training budget")
    parser.add_argument("--tables", default="main,fleet,conditions,ablation,variants")
    parser.add_argument("--cache", type=Path, default=Path("runs/experiments"))
    parser.add_argument("--baselines-only", action="store_true", help="only simulate and score the baselines")
    parser.add_argument("--card-json", type=Path, default=None, help="write the main figures here (JSON)")
    add_smoke_flag(parser, scenes=2, repeats=1, tables="main", cache=SCRATCH)
    args = parse_args(parser)
    runner = Runner(args)
    if args.baselines_only:  # warm the cache while a model is still training
        for kind in ["ego-normal", "unseen", *[c.value for c in reversed(CONDITIONS)]]:
            runner.result(classical_key(), ClassicalFuser().fuse, kind)
            if kind != "unseen":
                runner.result("single-trip", SingleTripFuser().fuse, kind)
        return
    learned = load_learned_fuser(args.anchored)
    tables = args.tables.split(",")
    out: list[str] = []
    if "main" in tables:
        out += ["### Learned vs classical on held-out test sets", "", *table_main(runner, learned), ""]
    if "fleet" in tables:
        out += ["### Ego vs crowdsourced (normal condition)", "", *table_fleet(runner, learned), ""]
    if "conditions" in tables:
        out += ["### Conditions: single trip vs fused", "", *table_conditions(runner, learned), ""]
    if "ablation" in tables:
        ckpts = dict(item.split("=", 1) for item in args.ablation.split(",") if item)
        out += [f"### Ablation A-E ({args.ablation_title})", "", *table_ablation(runner, ckpts), ""]
    if "variants" in tables:
        variants = {"anchored (shipped)" if args.anchored is None else f"anchored ({args.anchored})": learned}
        if args.paper:
            variants["paper"] = load_learned_fuser(args.paper)
        for item in filter(None, args.variants.split(",")):
            name, path = item.split("=", 1)
            variants[name] = load_learned_fuser(path)
        out += ["### paper vs anchored under the same budget", "", *table_variants(runner, variants), ""]
    if args.card_json is not None:
        args.card_json.write_text(json.dumps(summary(runner, learned), indent=1))
    print("\n".join(out))
    print(f"(command: {' '.join(['.venv/bin/python', 'experiments/experiments.py', *sys.argv[1:]])})")


if __name__ == "__main__":
    main()
