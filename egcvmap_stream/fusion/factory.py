"""Build a fuser by its CLI/wire name (an explicit choice, not a registry)."""

from __future__ import annotations

from typing import Any

from egcvmap_stream.fusion.base import Fuser

#: The names :func:`make_fuser` accepts.
FUSER_NAMES: tuple[str, ...] = ("single-trip", "baseline", "classical", "learned")


def make_fuser(name: str, **options: Any) -> Fuser:
    """``single-trip``, ``baseline`` (``config=BaselineConfig``), ``classical``
    (``config=ClassicalConfig``) or ``learned`` (its options).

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
        from egcvmap_stream.fusion.learned import LearnedFuser  # type: ignore[import-not-found,unused-ignore]

        return LearnedFuser(**options)  # type: ignore[no-any-return,unused-ignore]
    raise ValueError(f"unknown fuser {name!r}; choose one of {', '.join(FUSER_NAMES)}")
