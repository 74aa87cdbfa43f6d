"""Regenerate the baseline tables of docs/RESULTS.md: simulate -> fuse-dataset -> eval.

For each condition and fleet mode it simulates a held-out scene set with ``egcvmap
simulate``, fuses it with each fuser through ``egcvmap fuse-dataset``, evaluates with
``egcvmap eval --json`` and prints one markdown table per setting, followed by the exact
commands it ran. Data sets are kept under ``--work`` and reused when already there.

    .venv/bin/python experiments/baseline_tables.py [--scenes 200] [--seed 1000000] [--trips 10]
        [--conditions normal,rain,night] [--fleets crowdsourced,ego]
        [--fusers single-trip,baseline,classical] [--noise standard,whole-line] [--work runs/baselines]
        [--checkpoint package:NAME|FILE.pt]

``--noise`` lists perception-noise models (docs/SIMULATOR.md); the standard model keeps
the setting names of earlier runs, so their data sets are reused.

Test seeds start at 1,000,000 (training seeds must stay below it); validation seeds used
to choose the classical parameters start at 900,000.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from smoke import SCRATCH, add_smoke_flag, parse_args

from egcvmap_stream.weights import PACKAGE_PREFIX

CLASSES = ("lane_divider", "stop_line", "crosswalk")


def egcvmap(*args: str) -> list[str]:
    return [str(Path(sys.executable).with_name("egcvmap")), *args]


def run(cmd: list[str], log: list[str]) -> str:
    log.append(shlex.join(["egcvmap", *cmd[1:]]))
    done = subprocess.run(cmd, check=True, capture_output=True, text=True)
    return done.stdout


def weights_label(checkpoint: str) -> str:
    """A folder name for predictions made with ``checkpoint``: a shipped one's name, or a
    training run's directory."""
    if checkpoint.startswith(PACKAGE_PREFIX):
        return Path(checkpoint[len(PACKAGE_PREFIX):]).stem
    return Path(checkpoint).parent.name


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--scenes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=1_000_000)
    parser.add_argument("--trips", type=int, default=10)
    parser.add_argument("--conditions", default="normal,rain,night")
    parser.add_argument("--fleets", default="crowdsourced,ego")
    parser.add_argument("--fusers", default="single-trip,baseline,classical")
    parser.add_argument("--max-trips", type=int, default=None)
    parser.add_argument("--noise", default="standard")
    parser.add_argument("--families", default=None, help="layout families (default: the default set)")
    parser.add_argument("--work", type=Path, default=Path("runs/baselines"))
    parser.add_argument("--checkpoint", default=None,
                        help="weights of the learned fuser: a file or package:NAME (default: the default "
                        "shipped ones)")
    add_smoke_flag(
        parser, scenes=2, trips=3, conditions="normal", fleets="crowdsourced",
        fusers="single-trip,baseline,classical", work=SCRATCH,
    )
    args = parse_args(parser)

    settings = [
        (noise, fleet, condition)
        for noise in args.noise.split(",")
        for fleet in args.fleets.split(",")
        for condition in args.conditions.split(",")
    ]
    for noise, fleet, condition in settings:
        log: list[str] = []
        model = ("" if noise == "standard" else f"{noise}-") + (f"{args.families}-" if args.families else "")
        setting = f"{model}{condition}-{fleet}-s{args.seed}-n{args.scenes}-t{args.trips}"
        data = args.work / setting / "data"
        simulate = egcvmap(
            "simulate", "--out", str(data), "--scenes", str(args.scenes), "--trips", str(args.trips),
            "--seed", str(args.seed), "--condition", condition, "--fleet", fleet,
            *(["--noise", noise] if noise != "standard" else []),
            *(["--families", args.families] if args.families else []),
        )  # fmt: skip
        if (data / "scenes.json").is_file():
            log.append(shlex.join(["egcvmap", *simulate[1:]]))
        else:
            run(simulate, log)
        rows = []
        for fuser in args.fusers.split(","):
            other_weights = fuser == "learned" and args.checkpoint is not None
            name = f"{fuser}-{weights_label(args.checkpoint)}" if other_weights else fuser
            pred = args.work / setting / (f"{name}-max{args.max_trips}" if args.max_trips else name)
            extra = ["--max-trips", str(args.max_trips)] if args.max_trips else []
            if other_weights:
                extra += ["--checkpoint", args.checkpoint]
            start = time.perf_counter()
            run(egcvmap("fuse-dataset", str(data), "--out", str(pred), "--fuser", fuser, *extra), log)
            seconds = time.perf_counter() - start
            result = json.loads(run(egcvmap("eval", str(data), str(pred), "--json"), log))
            ap = result["AP"]
            rows.append(
                f"| {fuser} | "
                + " | ".join(f"{ap[c]:.2f}" for c in CLASSES)
                + f" | {result['mAP']:.2f} |"
            )
            print(f"  ({fuser}: fuse-dataset took {seconds:.1f} s)", file=sys.stderr)
        trips = f"{args.trips} trips" + (f", fusing the last {args.max_trips}" if args.max_trips else "")
        title = f"{model}{condition}, {fleet} ({args.scenes} scenes, {trips}, seeds from {args.seed})"
        print(f"### {title}\n")
        print("| fuser | AP_lane | AP_stop | AP_cross | mAP |")
        print("|---|---|---|---|---|")
        print("\n".join(rows))
        print("\n```")
        print("\n".join(log))
        print("```\n", flush=True)


if __name__ == "__main__":
    main()
