"""Fusers: turn a window of trips over one tile into one scored map (pure)."""

from egcvmap_stream.fusion.base import Fuser

__all__ = ["Fuser"]
