"""Whether an element exists: Wald's sequential probability ratio test, one per element.

Each pass that covers an element (``evidence``) is one Bernoulli observation: seen or not.
Two hypotheses: *exists* (a real marking, seen on a share ``p1`` of the passes that cover
it) against *absent* (removed, or a false positive of the fuser, still "seen" on a share
``p0 = removal_rate`` through remnants and perception errors). The log-likelihood ratio
``llr = sum w_i * l_i``, ``l_i = ln(p1 / p0)`` for a seen pass and ``ln((1 - p1) / (1 - p0))``
for a missed one, ``w_i`` the pass's weight (the covered share of the element: a pass that
looked at part of it is weak evidence). Wald's thresholds for error rates ``alpha``,
``beta``: ``upper = ln((1 - beta) / alpha)`` accepts *exists*, ``lower = ln(beta / (1 - alpha))``
accepts *absent*; between them the test goes on and nothing changes.

``p1`` is the element's own detection rate, estimated from its history with a per-class
prior worth ``prior_weight`` passes: ``(seen + prior_weight * prior) / (passes +
prior_weight)``, kept within ``[min_detection_rate, max_detection_rate]`` (above ``p0``).
Before each pass, ``p1`` is estimated from the passes before it, so the ratio depends on
the order of passes only through that estimate.

The test is never closed: the ratio is kept within ``[lower, upper]`` and ``decision``
remembers the last threshold reached (``ACCEPTED``, ``REJECTED``, or ``UNDECIDED`` before
either), so a change is decided by the evidence since the last decision, never by a long
history on one side. A fused element is added once its test accepts it, or while its
test is undecided but leans to *exists* (``llr > 0``: what the fuser proposes is published
unless the trips' evidence is against it; a worn marking seen on a third of its passes
may need twenty passes to be decided); one rejected comes back only once its test accepts
it (``Existence.addable``). A published element stays until its test rejects it
(``Existence.published``): an undecided test delays a change, it never removes what is
there. A published element keeps its test across every trip the tile received (persisted
with the version); an element the fuser proposes is tested from ``llr = 0`` over the
window's trips, newest first (the latest trips decide first), or continues the test of an
element held under test where it lies.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from itertools import repeat

import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.domain import ElementClass
from egcvmap_stream.geometry.sequential_kernels import sequential_test_rows
from egcvmap_stream.updater.config import require

UNDECIDED = 0
ACCEPTED = 1
REJECTED = -1


@dataclass(frozen=True, slots=True)
class ExistenceConfig:
    """The sequential test of each element (the rules: module docstring).

    ``existence_alpha``, ``existence_beta``: Wald's error rates. ``removal_rate``: ``p0``,
    how often an absent element is still "seen". ``prior_detection_<class>``: the detection
    rate a new element of that class is credited with, worth ``prior_weight`` passes;
    ``p1`` stays within ``[min_detection_rate, max_detection_rate]``. Chosen on simulator
    validation seeds (900,000+), classical fuser: the class priors are the shares of
    covering passes that observed the truth's elements there (seeds 900,000-900,003, 20
    trips each: dividers and crosswalks 0.7, stop lines 0.27).
    """

    existence_alpha: float = 0.02
    existence_beta: float = 0.02
    removal_rate: float = 0.1
    prior_detection_lane_divider: float = 0.7
    prior_detection_stop_line: float = 0.3
    prior_detection_crosswalk: float = 0.7
    prior_weight: float = 4.0
    min_detection_rate: float = 0.2
    max_detection_rate: float = 0.95

    def __post_init__(self) -> None:
        section = "existence"
        require(self, section, "existence_alpha", 0 < self.existence_alpha < 0.5, "must be in (0, 0.5)")
        require(self, section, "existence_beta", 0 < self.existence_beta < 0.5, "must be in (0, 0.5)")
        require(self, section, "min_detection_rate", 0 < self.min_detection_rate < 1, "must be in (0, 1)")
        require(self, section, "removal_rate", 0 < self.removal_rate < self.min_detection_rate,
                "must be in (0, min_detection_rate)")
        require(self, section, "max_detection_rate", self.min_detection_rate <= self.max_detection_rate < 1,
                "must be in [min_detection_rate, 1)")
        for name in ("prior_detection_lane_divider", "prior_detection_stop_line",
                     "prior_detection_crosswalk"):
            require(self, section, name, 0 < getattr(self, name) < 1, "must be in (0, 1)")
        require(self, section, "prior_weight", self.prior_weight > 0, "must be > 0")


@dataclass(frozen=True, slots=True)
class Existence:
    """One element's test: its log-likelihood ratio, weighted pass counts, last decision.

    ``passes``: the summed weights of the passes that covered it; ``seen``: of those that
    also observed it (``seen <= passes``); ``decision``: ``ACCEPTED``, ``REJECTED`` or
    ``UNDECIDED``.
    """

    llr: float = 0.0
    passes: float = 0.0
    seen: float = 0.0
    decision: int = UNDECIDED

    @property
    def published(self) -> bool:
        """Whether a published element stays: not rejected since last accepted."""
        return self.decision != REJECTED

    @property
    def addable(self) -> bool:
        """Whether a proposed element is added: accepted, or undecided and more likely there."""
        return self.decision == ACCEPTED or (self.decision == UNDECIDED and self.llr > 0.0)


def thresholds(config: ExistenceConfig) -> tuple[float, float]:
    """``(lower, upper)``: Wald's ``ln(beta / (1 - alpha))`` and ``ln((1 - beta) / alpha)``."""
    a, b = config.existence_alpha, config.existence_beta
    return math.log(b / (1.0 - a)), math.log((1.0 - b) / a)


def prior_detection_rate(cls: ElementClass, config: ExistenceConfig) -> float:
    """The per-class detection rate a new element is credited with."""
    return {
        ElementClass.LANE_DIVIDER: config.prior_detection_lane_divider,
        ElementClass.STOP_LINE: config.prior_detection_stop_line,
        ElementClass.CROSSWALK: config.prior_detection_crosswalk,
    }[cls]


def detection_rate(state: Existence, cls: ElementClass, config: ExistenceConfig) -> float:
    """``p1``: the element's detection rate, its history shrunk towards the class prior."""
    return _shrunk_rate(state.seen, state.passes, prior_detection_rate(cls, config), config)


def _shrunk_rate(seen: float, passes: float, prior: float, config: ExistenceConfig) -> float:
    w = config.prior_weight
    p1 = (seen + w * prior) / (passes + w)
    low, high = config.min_detection_rate, config.max_detection_rate
    p1 = low if low > p1 else p1  # max(p1, low), then min(., high), without the calls
    return high if high < p1 else p1


def advance(
    state: Existence,
    cls: ElementClass,
    observed: Sequence[bool],
    weights: Sequence[float],
    config: ExistenceConfig,
) -> Existence:
    """The test after the passes ``observed[i]`` of weight ``weights[i]`` (zero weights skipped).

    The rule, pass by pass; ``advance_rows`` runs it for many elements at once, bit for bit."""
    lower, upper = thresholds(config)
    p0 = config.removal_rate
    prior = prior_detection_rate(cls, config)
    llr, passes, seen, decision = state.llr, state.passes, state.seen, state.decision
    for hit, w in zip(observed, weights, strict=True):
        if w <= 0.0:
            continue
        p1 = _shrunk_rate(seen, passes, prior, config)
        step = math.log(p1 / p0) if hit else math.log((1.0 - p1) / (1.0 - p0))
        moved = llr + w * step
        moved = lower if lower > moved else moved  # min(max(moved, lower), upper)
        llr = upper if upper < moved else moved
        passes += w
        seen += w if hit else 0.0
        if llr >= upper:
            decision = ACCEPTED
        elif llr <= lower:
            decision = REJECTED
    return Existence(llr, passes, seen, decision)


def advance_rows(
    states: Sequence[Existence],
    classes: Sequence[ElementClass],
    observed: NDArray[np.bool_],
    weights: NDArray[np.float64],
    config: ExistenceConfig,
) -> list[Existence]:
    """``advance(states[r], classes[r], observed[r], weights[r], config)`` of every row of the
    ``(R, C)`` matrices at once (one compiled pass, bit for bit ``advance``); a row without a
    pass of positive weight keeps its state object."""
    if not states:
        return []
    lower, upper = thresholds(config)
    div, stop = config.prior_detection_lane_divider, config.prior_detection_stop_line
    cross = config.prior_detection_crosswalk
    prior = [div if c is _DIVIDER else stop if c is _STOP_LINE else cross for c in classes]
    f64 = np.float64
    llr, passes, seen, decision = sequential_test_rows(
        np.array([s.llr for s in states], dtype=f64), np.array([s.passes for s in states], dtype=f64),
        np.array([s.seen for s in states], dtype=f64), np.array([s.decision for s in states], dtype=np.int64),
        np.array(prior, dtype=f64), np.ascontiguousarray(observed, dtype=np.bool_),
        np.ascontiguousarray(weights, dtype=np.float64), config.removal_rate, config.prior_weight,
        config.min_detection_rate, config.max_detection_rate, lower, upper)
    # a row moved when it has a pass advance does not skip (not w <= 0)
    moved: list[bool] = np.logical_or.reduce(~(weights <= 0.0), axis=1).tolist()
    # every new test made field by field (the slots' setters, each a loop in C), not one
    # dataclass __init__ per row
    made = list(map(_new_object, repeat(Existence, len(states))))
    for setter, values in zip(_SETTERS, (llr, passes, seen, decision), strict=True):
        any(map(setter, made, values.tolist()))  # the setters return None: any() runs them all
    return [new if changed else state for state, changed, new in zip(states, moved, made, strict=True)]


_DIVIDER, _STOP_LINE = ElementClass.LANE_DIVIDER, ElementClass.STOP_LINE
_new_object = object.__new__
_SETTERS = tuple(getattr(Existence, f.name).__set__ for f in fields(Existence))  # llr, passes, seen, decision


def expected_passes_to_removal(p1: float, p0: float, alpha: float, beta: float) -> float:
    """Wald's expected number of passes to accept *absent* from ``llr = 0`` when the truth is ``p0``.

    ``[(1 - beta) ln((1 - beta) / alpha) + beta ln(beta / (1 - alpha))] / KL(p0 || p1)``.
    """
    kl = p0 * math.log(p0 / p1) + (1.0 - p0) * math.log((1.0 - p0) / (1.0 - p1))
    return ((1.0 - beta) * math.log((1.0 - beta) / alpha) + beta * math.log(beta / (1.0 - alpha))) / kl
