"""What the existence test can do at best on independent passes: false removals and removal latency.

The updater's own test (``updater.existence.advance``, default ``ExistenceConfig``: alpha = beta =
0.02, removal rate 0.1, the class prior shrunk with the element's history) is run on
simulated sequences of independent covering passes, seeded:

* **false removals**: an unchanged marking seen on a share ``p1`` of its passes, tested
  from ``llr = 0`` as a new candidate, published once it leans to *exists*; the share of
  such markings its test rejects within ``--passes`` covering passes (a 40-trip run where
  every trip covers it), and the rejections per element and pass (the removal half of the
  churn such a test makes on its own, a re-addition being the other half);
* **removal latency**: the same marking, after ``--history`` passes at ``p1``, removed,
  its remnant still seen on a share ``p0`` of the passes; the mean passes until its test
  rejects it, against Wald's expected sample size from ``llr = 0`` and from the opposite
  threshold (``2 ln 49 / KL(p0 || p1)``) for those rates;
* **stale elements**: an element seen on its first covering pass (a one-trip false
  positive of the fuser, published as it leans to *exists*) and then absent, still seen
  on a share ``p0`` of passes; the mean passes until its test rejects it, per class.

Independent passes are the best case: real passes are correlated (weather, occlusion,
the coverage estimate), so measured false removals above these floors are not the test's
statistical limit.

    .venv/bin/python experiments/existence_bounds.py [--runs 4000] [--passes 40] [--history 20]
        [--element-class lane_divider|stop_line|crosswalk]
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from smoke import add_smoke_flag, parse_args

from egcvmap_stream.domain import ElementClass
from egcvmap_stream.updater.existence import (
    REJECTED,
    UNDECIDED,
    Existence,
    ExistenceConfig,
    advance,
    prior_detection_rate,
)

DETECTION = (0.3, 0.35, 0.5, 0.7, 0.8, 0.9)
REMNANT = (0.1, 0.25)
STALE_REMNANT = (0.0, 0.03, 0.1)


def kl(p: float, q: float) -> float:
    return p * math.log(p / q) + (1.0 - p) * math.log((1.0 - p) / (1.0 - q))


def wald(truth: float, other: float, alpha: float = 0.02, beta: float = 0.02) -> float:
    """Wald's expected passes from ``llr = 0`` deciding for ``truth`` against ``other``."""
    numerator = (1 - beta) * math.log((1 - beta) / alpha) + beta * math.log(beta / (1 - alpha))
    return numerator / kl(truth, other)


def false_removal(p1: float, passes: int, runs: int, cls: ElementClass, config: ExistenceConfig,
                  rng: np.random.Generator) -> tuple[float, float]:
    """``(share of markings falsely removed within passes, rejections per element-pass)``."""
    removed = rejections = 0
    for _ in range(runs):
        state, published, hit = Existence(), False, False
        for seen in rng.random(passes) < p1:
            state = advance(state, cls, [bool(seen)], [1.0], config)
            if published and state.decision == REJECTED:
                rejections += 1
                hit = True
                published = False
                state = replace(state, decision=UNDECIDED)  # it may be proposed again
            elif not published and state.addable:
                published = True
        removed += hit
    return removed / runs, rejections / (runs * passes)


def removal_latency(p1: float, p0: float, history: int, runs: int, cls: ElementClass, config: ExistenceConfig,
                    rng: np.random.Generator, limit: int = 400) -> float:
    """Mean passes after a removal until the test rejects (``limit`` when it never did)."""
    total = 0
    for _ in range(runs):
        state = advance(Existence(), cls, list(rng.random(history) < p1), [1.0] * history, config)
        n = 0
        while state.decision != REJECTED and n < limit:
            state = advance(state, cls, [bool(rng.random() < p0)], [1.0], config)
            n += 1
        total += n
    return total / runs


def stale_rejection(p0: float, runs: int, cls: ElementClass, config: ExistenceConfig,
                    rng: np.random.Generator, limit: int = 400) -> float:
    """Mean passes after its one sighting until the test rejects it (``limit`` when it never did)."""
    total = 0
    for _ in range(runs):
        state, n = advance(Existence(), cls, [True], [1.0], config), 0
        while state.decision != REJECTED and n < limit:
            state = advance(state, cls, [bool(rng.random() < p0)], [1.0], config)
            n += 1
        total += n
    return total / runs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=4000)
    parser.add_argument("--passes", type=int, default=40)
    parser.add_argument("--history", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    add_smoke_flag(parser, runs=20, passes=10, history=5)
    parser.add_argument("--element-class", type=ElementClass, default=ElementClass.LANE_DIVIDER,
                        choices=list(ElementClass), metavar="CLASS", help="whose prior the tests use")
    args = parse_args(parser)
    config = ExistenceConfig()
    rng = np.random.default_rng(args.seed)
    cls = args.element_class
    print(f"{cls.value} (prior {prior_detection_rate(cls, config)}), removal rate {config.removal_rate}, "
          f"alpha = beta = {config.existence_alpha}; {args.runs} runs each")
    cells = " | ".join(f"p0 {p0}: the test's mean passes to removal, Wald from 0, from the published start"
                       for p0 in REMNANT)
    print(f"| p1 | falsely removed within {args.passes} passes | rejections per element and pass | {cells} |")
    print("|---|---|---|" + "---|" * len(REMNANT))
    for p1 in DETECTION:
        share, rate = false_removal(p1, args.passes, args.runs, cls, config, rng)
        cells = []
        for p0 in REMNANT:
            mean = removal_latency(p1, p0, args.history, max(args.runs // 4, 1), cls, config, rng)
            cells.append(f"{mean:.1f}, {wald(p0, p1):.1f}, {2 * math.log(49) / kl(p0, p1):.1f}")
        print(f"| {p1} | {100 * share:.2f} % | {100 * rate:.3f} % | " + " | ".join(cells) + " |")
    stale = ", ".join(f"{stale_rejection(p0, max(args.runs // 4, 1), cls, config, rng):.1f} at p0 {p0}"
                      for p0 in STALE_REMNANT)
    print(f"\nseen once, then absent: mean passes to rejection {stale}")


if __name__ == "__main__":
    main()
