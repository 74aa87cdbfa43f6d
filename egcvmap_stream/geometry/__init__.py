"""Pure geometry on ``(N, 2)`` float64 point arrays, shared by fusion, updater and evaluation.

* ``points``: duplicates, lengths, normalisation to the tile's unit square;
* ``resampling``: uniform resampling by arc length, one line or many at once;
* ``boxes``: axis-aligned boxes and the pre-filters that prune pairs before exact distances;
* ``segments``: point-to-segment distances and nearest vectors, one box-pruned segment index;
* ``projection``: arc length and signed offset along one polyline;
* ``clipping``: lines and rings clipped to a box (the lines in one compiled pass, ``clip_kernels``);
* ``chamfer``: the Chamfer distances of resampled elements;
* ``kernels``: the compiled loops (numba) of the above, each beside its numpy reference;
* ``row_kernels``: many rows of points against indexed lines at once (the updater's passes);
* ``fusion_kernels``, ``link_kernels``: the classical fuser's line fusion and clustering, compiled.

Closed rings (crosswalks) are stored without repeating the first point at the end; every
function that takes ``closed=True`` treats the last point as connected to the first.
"""

from egcvmap_stream.geometry.boxes import Box, bounding_boxes, boxes_near, boxes_within, points_near_boxes
from egcvmap_stream.geometry.chamfer import chamfer_distance, chamfer_matrix, chamfer_pairs
from egcvmap_stream.geometry.clipping import (
    clip_element,
    clip_elements,
    clip_polygon,
    clip_polygons,
    clip_polyline,
    clip_polylines,
)
from egcvmap_stream.geometry.points import (
    DUPLICATE_EPS,
    dedupe_consecutive,
    dedupe_consecutive_many,
    denormalise,
    normalise,
    orient_like,
    path_length,
)
from egcvmap_stream.geometry.resampling import (
    resample,
    resample_batch,
    resample_many,
    resample_stack,
    resample_stack_counted,
)

__all__ = [
    "DUPLICATE_EPS",
    "Box",
    "bounding_boxes",
    "boxes_near",
    "boxes_within",
    "chamfer_distance",
    "chamfer_matrix",
    "chamfer_pairs",
    "clip_element",
    "clip_elements",
    "clip_polygon",
    "clip_polygons",
    "clip_polyline",
    "clip_polylines",
    "dedupe_consecutive",
    "dedupe_consecutive_many",
    "denormalise",
    "normalise",
    "orient_like",
    "path_length",
    "points_near_boxes",
    "resample",
    "resample_batch",
    "resample_many",
    "resample_stack",
    "resample_stack_counted",
]
