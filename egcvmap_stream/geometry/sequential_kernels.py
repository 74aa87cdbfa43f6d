"""Wald's sequential test of many elements over their passes in one compiled pass (numba).

The updater's existence test (``updater.existence``, whose ``advance`` is the rule and the
reference) runs every element's test over its covering passes in order, one Bernoulli
observation per pass; each step reads the detection rate estimated from the passes before
it, so the passes of one element are a loop, but the elements are independent. Advancing
them one Python call and one loop iteration per pass was a thousand calls per fusion;
:func:`sequential_test_rows` runs every row of a matrix of elements x passes in one call,
with exactly the float operations of ``advance`` in the same order (``math.log`` is the C
library's ``log`` in both), so the two agree bit for bit (``tests/test_updater_existence.py``).
Cached on disk (``cache=True``) and compiled by :func:`warm_up` before a service starts
(``kernels.warm_up`` calls it).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]

#: The decisions, as ``updater.existence`` numbers them.
_ACCEPTED = 1
_REJECTED = -1


@numba.njit(cache=True, nogil=True)
def sequential_test_rows(llr: F64, passes: F64, seen: F64, decision: NDArray[np.int64], prior: F64,
                         hits: NDArray[np.bool_], weights: F64, removal_rate: float, prior_weight: float,
                         min_rate: float, max_rate: float, lower: float,
                         upper: float) -> tuple[F64, F64, F64, NDArray[np.int64]]:
    """Row ``r``'s test from ``(llr[r], passes[r], seen[r], decision[r])`` after its passes
    ``hits[r, c]`` of weight ``weights[r, c]`` in column order (zero weights skipped), its
    detection rate shrunk towards ``prior[r]``: ``updater.existence.advance`` of every row."""
    rows, columns = hits.shape
    out_llr, out_passes = llr.copy(), passes.copy()
    out_seen, out_decision = seen.copy(), decision.copy()
    p0 = removal_rate
    for r in range(rows):
        ratio, total, observed, decided = llr[r], passes[r], seen[r], decision[r]
        for c in range(columns):
            w = weights[r, c]
            if w <= 0.0:
                continue
            p1 = (observed + prior_weight * prior[r]) / (total + prior_weight)
            p1 = min_rate if min_rate > p1 else p1
            p1 = max_rate if max_rate < p1 else p1
            hit = hits[r, c]
            step = math.log(p1 / p0) if hit else math.log((1.0 - p1) / (1.0 - p0))
            moved = ratio + w * step
            moved = lower if lower > moved else moved
            ratio = upper if upper < moved else moved
            total += w
            observed += w if hit else 0.0
            if ratio >= upper:
                decided = _ACCEPTED
            elif ratio <= lower:
                decided = _REJECTED
        out_llr[r], out_passes[r], out_seen[r], out_decision[r] = ratio, total, observed, decided
    return out_llr, out_passes, out_seen, out_decision


def warm_up() -> None:
    """Compile (or load from the cache) the kernel."""
    one, row = np.zeros((1, 1)), np.zeros(1)
    decision, hits = np.zeros(1, dtype=np.int64), np.zeros((1, 1), dtype=np.bool_)
    sequential_test_rows(row, row, row, decision, row, hits, one, 0.1, 4.0, 0.2, 0.95, -3.0, 3.0)
