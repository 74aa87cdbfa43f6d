"""Chamfer distances between resampled elements (the StreamMapNet definition)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from egcvmap_stream.geometry.points import FloatArray


def chamfer_distance(a: FloatArray, b: FloatArray) -> float:
    """Symmetric Chamfer distance as the StreamMapNet evaluation defines it.

    The mean over ``a``'s points of the distance to the nearest point of ``b``, and the
    same from ``b`` to ``a``, averaged: ``(mean_a min_b d + mean_b min_a d) / 2``.
    Independent of point order, so reversing either polyline changes nothing.
    """
    d = np.linalg.norm(np.asarray(a)[:, None, :] - np.asarray(b)[None, :, :], axis=-1)
    return float((d.min(axis=1).mean() + d.min(axis=0).mean()) / 2.0)


def chamfer_matrix(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Pairwise Chamfer distances between two stacks of resampled elements.

    ``a``: ``(A, P, 2)``, ``b``: ``(B, Q, 2)``; returns ``(A, B)`` with the same definition
    as :func:`chamfer_distance`, computed in one vectorised pass.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)), dtype=np.float64)
    diff = a[:, None, :, None, :] - b[None, :, None, :, :]  # (A, B, P, Q, 2)
    d = np.sqrt(np.einsum("abpqk,abpqk->abpq", diff, diff))
    return (d.min(axis=3).mean(axis=2) + d.min(axis=2).mean(axis=2)) / 2.0


def chamfer_pairs(
    a: NDArray[np.float64], b: NDArray[np.float64], ii: NDArray[np.intp], jj: NDArray[np.intp]
) -> NDArray[np.float64]:
    """Chamfer distances of the pairs ``(a[ii[k]], b[jj[k]])``: ``(K,)``, as :func:`chamfer_matrix`.

    ``a`` ``(A, P, 2)``, ``b`` ``(B, Q, 2)``. Exact nearest-point distances from k-d trees,
    one per element, each queried with all its candidate partners' points at once: for a
    few candidate pairs among many elements, far cheaper than the full matrix.
    """
    to_b = np.empty(len(ii))
    for g in np.unique(jj):
        sel = np.nonzero(jj == g)[0]
        near, _ = cKDTree(b[g]).query(a[ii[sel]].reshape(-1, 2))
        to_b[sel] = near.reshape(len(sel), a.shape[1]).mean(axis=1)
    to_a = np.empty(len(ii))
    for q in np.unique(ii):
        sel = np.nonzero(ii == q)[0]
        near, _ = cKDTree(a[q]).query(b[jj[sel]].reshape(-1, 2))
        to_a[sel] = near.reshape(len(sel), b.shape[1]).mean(axis=1)
    return (to_b + to_a) / 2.0


def paired_chamfer(a: FloatArray, b: FloatArray) -> FloatArray:
    """Chamfer distance of ``a[k]`` and ``b[k]``: ``(K, P, 2)``, ``(K, Q, 2)`` -> ``(K,)``."""
    d = np.sqrt(((a[:, :, None, :] - b[:, None, :, :]) ** 2).sum(axis=3))
    return (d.min(axis=2).mean(axis=1) + d.min(axis=1).mean(axis=1)) / 2.0
