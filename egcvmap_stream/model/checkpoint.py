"""Checkpoint payloads (pure): a model, its configuration and its model card as plain values.

A payload is a dict of tensors, numbers, strings, lists and dicts only, so it round-trips
through ``torch.save`` / ``torch.load(..., weights_only=True)``. Reading and writing files
is the edge's job (``egcvmap_stream.weights``).
"""

from __future__ import annotations

import hashlib
import io
from typing import Any

import torch

from egcvmap_stream.errors import ModelError
from egcvmap_stream.model.config import ModelConfig
from egcvmap_stream.model.network import TripAwareTransformer

FORMAT = "egcvmap-trip-aware/1"


def make_payload(
    model: TripAwareTransformer, name: str, card: dict[str, Any], extra: dict[str, Any] | None = None
) -> dict[str, Any]:
    """``extra`` carries anything else plain (anchor clustering parameters, training state)."""
    payload: dict[str, Any] = {
        "format": FORMAT,
        "name": name,
        "model_config": model.config.to_dict(),
        "state_dict": {k: v.detach().clone() for k, v in model.state_dict().items()},
        "card": card,
    }
    payload.update(extra or {})
    return payload


def model_from_payload(payload: dict[str, Any]) -> TripAwareTransformer:
    """Rebuild the model a payload describes, in eval mode."""
    if payload.get("format") != FORMAT:
        raise ModelError(f"not a Trip-Aware Transformer checkpoint (format {payload.get('format')!r})")
    try:
        config = ModelConfig.from_dict(payload["model_config"])
        model = TripAwareTransformer(config)
        model.load_state_dict(payload["state_dict"])
    except (KeyError, TypeError, RuntimeError) as exc:
        raise ModelError(f"checkpoint does not match its configuration: {exc}") from exc
    return model.eval()


def weights_hash(model: TripAwareTransformer) -> str:
    """A short hash of the weights, independent of how they were stored."""
    digest = hashlib.sha256()
    for key, value in sorted(model.state_dict().items()):
        digest.update(key.encode())
        buffer = io.BytesIO()
        buffer.write(value.detach().contiguous().numpy().tobytes())
        digest.update(buffer.getvalue())
    return digest.hexdigest()[:12]


def to_bytes(payload: dict[str, Any]) -> bytes:
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    return buffer.getvalue()


def from_bytes(data: bytes) -> dict[str, Any]:
    try:
        payload = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several unrelated types for a corrupt file
        raise ModelError(f"not a checkpoint file (torch cannot load it: {exc})") from exc
    if not isinstance(payload, dict):
        raise ModelError("checkpoint is not a dict payload")
    return payload
