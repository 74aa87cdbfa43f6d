"""Configuration of the Trip-Aware Transformer, its losses and its training (frozen values).

Two configurations of the same modules:

* ``ModelConfig.paper()``: learned hierarchical queries, as EGC-VMAP describes them
  (30 instance queries, point queries shared across instances, 6 cascaded decoder layers,
  trip-aware encoding, segmentation branch).
* ``ModelConfig.anchored()``: instance queries initialised from classical-fusion clusters,
  predicting per-point residuals while cross-attending to the member elements' own points,
  crosswalks refined as corner offsets, confidence combined with cluster support.

Widths are sized for CPU inference and training; the paper does not state them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Literal

QueryMode = Literal["learned", "anchored"]


@dataclass(frozen=True, slots=True)
class ModelConfig:
    """Architecture. Every component the paper ablates can be switched off here.

    ``n_points``: N_p, points per element after arc-length resampling.
    ``max_trips`` / ``max_elements``: sizes of the trip-index and element-position tables.
    ``trip_encoding``: the explicit trip-index and element-position embeddings.
    ``segmentation``: foreground queries and the BEV segmentation branch
    (``seg_grid`` queries per side, each predicting ``seg_upsample``^2 cells).
    ``max_members``: member elements per cluster an anchored query attends to, through
    every ``member_stride``-th of each member's points.
    """

    query_mode: QueryMode = "learned"
    n_points: int = 20
    d_model: int = 64
    n_heads: int = 4
    ffn_dim: int = 128
    encoder_layers: int = 2
    decoder_layers: int = 6
    num_instance_queries: int = 30
    max_trips: int = 16
    max_elements: int = 64
    pe_frequencies: int = 6
    trip_encoding: bool = True
    segmentation: bool = True
    seg_grid: int = 16
    seg_upsample: int = 2
    seg_decoder_layers: int = 1
    max_members: int = 12
    member_stride: int = 2
    dropout: float = 0.0

    @property
    def n_classes(self) -> int:
        return 3

    @property
    def seg_cells(self) -> int:
        """Cells per side of the predicted foreground mask."""
        return self.seg_grid * self.seg_upsample

    @classmethod
    def paper(cls, **overrides: Any) -> ModelConfig:
        """Learned hierarchical queries, all components on (the paper's method)."""
        return replace(cls(query_mode="learned"), **overrides)

    @classmethod
    def anchored(cls, **overrides: Any) -> ModelConfig:
        """Cluster-anchored queries refining classical fusion (our extension)."""
        base = cls(query_mode="anchored", decoder_layers=2, segmentation=False)
        return replace(base, **overrides)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in known})


@dataclass(frozen=True, slots=True)
class LossConfig:
    """Weights of the multi-task loss and of the matching cost.

    ``L = cls * L_focal + p2p * L_p2p + direction * L_dir + corner * L_corner + seg * L_seg``.
    ``match_gate_m``: matched pairs farther apart than this (mean point L1 distance in metres)
    count as unmatched; ``None`` keeps every Hungarian pair (the paper's rule).
    ``quality_thresholds_m``: if set, a matched query's classification target is its
    localisation quality, the share of these Chamfer thresholds it meets (quality focal
    loss), so scores rank elements the way the AP metric does; ``None``: binary targets.
    ``extent_m``: the tile side that normalised units refer to.
    """

    cls: float = 2.0
    p2p: float = 5.0
    direction: float = 0.5
    corner: float = 2.0
    seg: float = 1.0
    seg_dice: float = 1.0
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    match_cls: float = 2.0
    match_position: float = 5.0
    match_gate_m: float | None = None
    seg_radius_m: float = 1.0
    quality_thresholds_m: tuple[float, ...] | None = None
    extent_m: float = 60.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LossConfig:
        known = {f.name for f in fields(cls)}
        values = {k: v for k, v in data.items() if k in known}
        if values.get("quality_thresholds_m") is not None:
            values["quality_thresholds_m"] = tuple(values["quality_thresholds_m"])
        return cls(**values)


@dataclass(frozen=True, slots=True)
class TrainConfig:
    """Optimiser and schedule (AdamW with cosine decay, as the paper trains)."""

    lr: float = 1e-3
    weight_decay: float = 0.01
    batch_size: int = 8
    steps: int = 1000
    warmup_steps: int = 50
    min_lr_ratio: float = 0.05
    grad_clip: float = 1.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in known})
