"""Joining each trip's collinear line fragments, all trips in one compiled pass (numba).

Which ends of a trip's fragments may join (close, facing each other, the gap along their
direction) is a few ``(2n, 2n)`` matrices per trip in numpy, and the joins are then taken
closest first through a small union-find; :func:`fragment_joins_compiled` and
:func:`chain_pieces_compiled` do both for every trip at once over ragged arrays. They make
the decisions of ``fusion.clustering.fragment_joins`` and ``join_chains`` (their references)
with the same float operations, but for two dot products, which numpy takes through BLAS and
``einsum`` (whose rounding may differ from a plain product and sum by an ulp): a pass in
which any of them lies within :data:`UNSURE` of its threshold says so, and the caller then
decides those trips in numpy. Bit for bit otherwise (``tests/test_fragment_kernels.py``).
Cached on disk (``cache=True``) and compiled by :func:`warm_up` (``kernels.warm_up`` calls it).
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

#: A dot product this close to its threshold may round the other way in numpy's BLAS.
UNSURE = 1e-9


@numba.njit(cache=True, nogil=True)
def fragment_joins_compiled(
    pts: F64, line_start: I64, group_start: I64, tangents: F64, gap_m: float, min_cos: float,
    lateral_m: float, free_gap_m: float, probe_m: float,
) -> tuple[I64, I64, F64, NDArray[np.bool_], F64, F64, I64, I64, bool]:
    """The admissible joins of every group's (trip's) lines, as ``fragment_joins`` makes them.

    ``pts``, ``line_start``, ``group_start``: the lines one after another (see
    ``fusion_kernels.line_lengths_compiled``); ``tangents`` ``(E, 2, 2)``: their end
    tangents. Returns, over the groups one after another, the end pairs ``a < b`` (ends
    numbered within the group: ``2k`` the start of its ``k``-th line), their gaps, which gaps
    are long, the long gaps' probes ``(K, 3, 2)`` and unit directions ``(K, 2)``; where each
    group's pairs and probes begin; and whether a dot product came within :data:`UNSURE` of
    its threshold (then the groups are to be decided in numpy).
    """
    n_groups = len(group_start) - 1
    cap = 16
    aa, bb = np.empty(cap, np.int64), np.empty(cap, np.int64)
    dist_out = np.empty(cap)
    long_gap = np.empty(cap, np.bool_)
    probes = np.empty((cap, 3, 2))
    directions = np.empty((cap, 2))
    pair_start = np.zeros(n_groups + 1, np.int64)
    probe_start = np.zeros(n_groups + 1, np.int64)
    n_pairs, n_probes = 0, 0
    unsure = False
    for g in range(n_groups):
        first, n = group_start[g], group_start[g + 1] - group_start[g]
        if n >= 2:
            m = 2 * n
            px, py = np.empty(m), np.empty(m)
            tx, ty = np.empty(m), np.empty(m)
            for k in range(n):
                line = first + k
                a, z = line_start[line], line_start[line + 1] - 1
                px[2 * k], py[2 * k] = pts[a, 0], pts[a, 1]
                px[2 * k + 1], py[2 * k + 1] = pts[z, 0], pts[z, 1]
                for side in range(2):
                    tx[2 * k + side], ty[2 * k + side] = tangents[line, side, 0], tangents[line, side, 1]
            ok = np.zeros((m, m), np.bool_)
            dist = np.empty((m, m))
            for a in range(m):
                for b in range(m):
                    gx, gy = px[b] - px[a], py[b] - py[a]
                    d = np.sqrt(gx * gx + gy * gy)
                    dist[a, b] = d
                    if a // 2 == b // 2:
                        continue
                    along = tx[a] * gx + ty[a] * gy
                    facing = -(tx[a] * tx[b] + ty[a] * ty[b])
                    if abs(along + 0.5) <= UNSURE or abs(facing - min_cos) <= UNSURE:
                        unsure = True
                    lateral = abs(tx[a] * gy - ty[a] * gx)
                    ok[a, b] = (d <= gap_m and facing >= min_cos and along >= -0.5
                                and lateral <= lateral_m + 0.05 * d)
            for a in range(m):
                for b in range(a + 1, m):
                    if not (ok[a, b] and ok[b, a]):
                        continue
                    if n_pairs == cap:
                        cap *= 2
                        aa, bb = _grown_i(aa, cap), _grown_i(bb, cap)
                        dist_out, long_gap = _grown_f(dist_out, cap), _grown_b(long_gap, cap)
                        probes, directions = _grown_probes(probes, cap), _grown_f2(directions, cap)
                    d = dist[a, b]
                    aa[n_pairs], bb[n_pairs], dist_out[n_pairs] = a, b, d
                    long_gap[n_pairs] = d > free_gap_m
                    n_pairs += 1
                    if d > free_gap_m:
                        probes[n_probes, 0, 0] = px[a] - probe_m * tx[a]
                        probes[n_probes, 0, 1] = py[a] - probe_m * ty[a]
                        probes[n_probes, 1, 0] = (px[a] + px[b]) / 2.0
                        probes[n_probes, 1, 1] = (py[a] + py[b]) / 2.0
                        probes[n_probes, 2, 0] = px[b] - probe_m * tx[b]
                        probes[n_probes, 2, 1] = py[b] - probe_m * ty[b]
                        directions[n_probes, 0] = (px[b] - px[a]) / d
                        directions[n_probes, 1] = (py[b] - py[a]) / d
                        n_probes += 1
        pair_start[g + 1], probe_start[g + 1] = n_pairs, n_probes
    return (aa[:n_pairs].copy(), bb[:n_pairs].copy(), dist_out[:n_pairs].copy(), long_gap[:n_pairs].copy(),
            probes[:n_probes].copy(), directions[:n_probes].copy(), pair_start, probe_start, unsure)


@numba.njit(cache=True, nogil=True)
def _grown_i(a: I64, cap: int) -> I64:
    out = np.empty(cap, a.dtype)
    out[:len(a)] = a
    return out


@numba.njit(cache=True, nogil=True)
def _grown_f(a: F64, cap: int) -> F64:
    out = np.empty(cap)
    out[:len(a)] = a
    return out


@numba.njit(cache=True, nogil=True)
def _grown_b(a: NDArray[np.bool_], cap: int) -> NDArray[np.bool_]:
    out = np.empty(cap, np.bool_)
    out[:len(a)] = a
    return out


@numba.njit(cache=True, nogil=True)
def _grown_f2(a: F64, cap: int) -> F64:
    out = np.empty((cap, 2))
    out[:len(a)] = a
    return out


@numba.njit(cache=True, nogil=True)
def _grown_probes(a: F64, cap: int) -> F64:
    out = np.empty((cap, 3, 2))
    out[:len(a)] = a
    return out


@numba.njit(cache=True, nogil=True)
def chain_pieces_compiled(group_start: I64, aa: I64, bb: I64, dist: F64, taken: NDArray[np.bool_],
                          pair_start: I64) -> tuple[I64, NDArray[np.bool_], I64]:
    """``join_chains`` of every group: the joins ``taken`` of each group's pairs (ends as
    :func:`fragment_joins_compiled` numbers them) made closest first (ties: by ``a``, then
    ``b``), each end at most once, no chain closed. Returns the chains' pieces one after
    another (the line, over all groups, and whether it runs reversed) and where each chain's
    pieces begin; chains in the order of their first line, group after group."""
    n_lines = group_start[-1]
    piece_line = np.empty(n_lines, np.int64)
    piece_reversed = np.zeros(n_lines, np.bool_)
    chain_start = np.zeros(n_lines + 1, np.int64)
    n_pieces, n_chains = 0, 0
    for g in range(len(group_start) - 1):
        first, n = group_start[g], group_start[g + 1] - group_start[g]
        partner = np.full(2 * n, -1, np.int64)
        chain = np.arange(n)
        lo, hi = pair_start[g], pair_start[g + 1]
        keys = np.empty(hi - lo)
        count = 0
        index = np.empty(hi - lo, np.int64)
        for k in range(lo, hi):
            if taken[k]:
                keys[count], index[count] = dist[k], k
                count += 1
        # the pairs are in order of (a, b): a stable sort by distance breaks ties by a, then b
        order = index[:count][np.argsort(keys[:count], kind="mergesort")]
        for k in order:
            a, b = aa[k], bb[k]
            if partner[a] >= 0 or partner[b] >= 0:
                continue
            ra, rb = a // 2, b // 2
            while chain[ra] != ra:
                ra = chain[ra]
            while chain[rb] != rb:
                rb = chain[rb]
            if ra == rb:
                continue
            partner[a], partner[b] = b, a
            chain[rb] = ra
        done = np.zeros(n, np.bool_)
        for k in range(n):
            if done[k] or (partner[2 * k] >= 0 and partner[2 * k + 1] >= 0):
                continue  # not a chain's first line
            entry = 2 * k + 1 if partner[2 * k] >= 0 else 2 * k  # enter through the free end
            while True:
                line = entry // 2
                done[line] = True
                piece_line[n_pieces], piece_reversed[n_pieces] = first + line, entry % 2 == 1
                n_pieces += 1
                exit_end = entry ^ 1
                if partner[exit_end] < 0:
                    break
                entry = partner[exit_end]
            n_chains += 1
            chain_start[n_chains] = n_pieces
    return piece_line[:n_pieces].copy(), piece_reversed[:n_pieces].copy(), chain_start[:n_chains + 1].copy()


def warm_up() -> None:
    """Compile (or load from the cache) the kernels with the types clustering passes."""
    pts = np.array([[0.0, 0.0], [4.0, 0.0], [6.0, 0.0], [9.0, 0.0]])
    line_start, group_start = np.array([0, 2, 4]), np.array([0, 2])
    tangents = np.array([[[-1.0, 0.0], [1.0, 0.0]], [[-1.0, 0.0], [1.0, 0.0]]])
    aa, bb, dist, _, _, _, pair_start, _, _ = fragment_joins_compiled(
        pts, line_start, group_start, tangents, 8.0, 0.96, 0.7, 1.0, 3.0)
    chain_pieces_compiled(group_start, aa, bb, dist, np.ones(len(aa), np.bool_), pair_start)
