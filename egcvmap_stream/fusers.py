"""Build a fuser by its CLI/wire name (an explicit choice, not a registry).

The edge of fusion: the learned fuser's checkpoint file is read and torch's process-wide
thread count is set here, so ``fusion.learned`` stays pure.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from egcvmap_stream.fusion.base import Fuser

if TYPE_CHECKING:
    from egcvmap_stream.fusion.learned import LearnedFuser

#: The names :func:`make_fuser` accepts.
FUSER_NAMES: tuple[str, ...] = ("single-trip", "baseline", "classical", "learned")


def load_learned_fuser(
    checkpoint_path: str | Path | None = None, num_threads: int | None = 1, **options: Any
) -> LearnedFuser:
    """The learned fuser with the checkpoint at ``checkpoint_path`` (default: ``weights.DEFAULT_CHECKPOINT``).

    ``num_threads`` sets torch's intra-op threads for this process (``None``: leave them);
    ``options`` go to :class:`~egcvmap_stream.fusion.learned.LearnedFuser`.
    """
    import torch

    from egcvmap_stream.fusion.learned import LearnedFuser
    from egcvmap_stream.weights import read_checkpoint

    if num_threads is not None:
        torch.set_num_threads(num_threads)
    payload, _ = read_checkpoint(checkpoint_path)
    return LearnedFuser(payload, **options)


def make_fuser(name: str, **options: Any) -> Fuser:
    """``single-trip``, ``baseline`` (``config=BaselineConfig``), ``classical``
    (``config=ClassicalConfig``) or ``learned`` (:func:`load_learned_fuser`'s options).

    The learned fuser is imported only when asked for, so the baselines never load torch.
    """
    if name == "single-trip":
        if options:
            raise ValueError(f"single-trip takes no options, got {sorted(options)}")
        from egcvmap_stream.fusion.single_trip import SingleTripFuser

        return SingleTripFuser()
    if name == "baseline":
        from egcvmap_stream.fusion.baseline import BaselineFuser

        return BaselineFuser(**options)
    if name == "classical":
        from egcvmap_stream.fusion.classical import ClassicalFuser

        return ClassicalFuser(**options)
    if name == "learned":
        return load_learned_fuser(**options)
    raise ValueError(f"unknown fuser {name!r}; choose one of {', '.join(FUSER_NAMES)}")
