"""The numpy line clipping (``clipping.clip_polylines_reference``, flat pieces) grouped back by
line, the form ``clip_polylines`` returns: the reference the compiled clipping is tested against."""

from __future__ import annotations

import numpy as np

from egcvmap_stream.geometry.clipping import clip_polylines_reference


def numpy_clipped(lines: list[np.ndarray], box: tuple[float, float, float, float],
                  min_points: int = 2) -> list[list[np.ndarray]]:
    """Each line's pieces, as ``clip_polylines(lines, box, min_points)`` should make them."""
    arrays = [np.asarray(line, dtype=np.float64).reshape(-1, 2) for line in lines]
    sizes = np.array([len(a) for a in arrays], dtype=np.int64)
    flat = np.concatenate(arrays) if arrays else np.zeros((0, 2))
    pieces, piece_sizes, owner = clip_polylines_reference(flat, sizes, box, min_points)
    out: list[list[np.ndarray]] = [[] for _ in lines]
    starts = np.concatenate([[0], np.cumsum(piece_sizes)])
    for k, line in enumerate(owner.tolist()):
        out[line].append(pieces[starts[k]:starts[k + 1]])
    return out
