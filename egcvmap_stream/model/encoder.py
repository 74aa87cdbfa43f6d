"""The Trip-Aware encoder: one token per element of every trip, then self-attention.

Each token concatenates a class MLP (semantics), a positional encoding of the element's
resampled geometry, and (``trip_encoding``) explicit embeddings of the trip index and of
the element's position inside its trip; an MLP projects the concatenation to ``d_model``.
A learned null token is always present, so a tile without elements still has memory.
"""

from __future__ import annotations

from typing import NamedTuple, cast

import torch
from torch import nn

from egcvmap_stream.model.blocks import MLP, Attention, FeedForward, key_padding_mask, sinusoidal
from egcvmap_stream.model.config import ModelConfig
from egcvmap_stream.model.features import TripTensors


class EncodedElements(NamedTuple):
    """``tokens`` (B, 1 + L, d): the null token, then the tile's real elements (trip by trip),
    padded to the most real elements of a tile in the batch; ``mask`` (B, 1 + L) real tokens."""

    tokens: torch.Tensor
    mask: torch.Tensor


class TripAwareEncoder(nn.Module):
    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        d = config.d_model
        geo_in = config.n_points * 2 * 2 * config.pe_frequencies
        self.semantics = MLP([config.n_classes, d // 2, d // 2])
        self.geometry = MLP([geo_in, d, d])
        parts = d // 2 + d
        if config.trip_encoding:
            self.trip_embedding = nn.Embedding(config.max_trips, d // 4)
            self.element_embedding = nn.Embedding(config.max_elements, d // 4)
            parts += d // 2
        self.project = MLP([parts, d, d])
        self.null = nn.Parameter(torch.zeros(1, 1, d))
        self.layers = nn.ModuleList(
            nn.ModuleList(
                [Attention(d, config.n_heads, config.dropout), FeedForward(d, config.ffn_dim, config.dropout)]
            )
            for _ in range(config.encoder_layers)
        )
        self.norm = nn.LayerNorm(d)

    def forward(self, trips: TripTensors) -> EncodedElements:
        b, t, e, p, _ = trips.points.shape
        # Only real elements become tokens (trips are padded to the tile's busiest one):
        # per tile the real ones first, in trip then element order, padded to the most real.
        real = trips.element_mask.reshape(b, t * e)
        width = max(int(real.sum(dim=1).max()), 1) if b else 1
        order = torch.argsort((~real).to(torch.int8), dim=1, stable=True)[:, :width]  # (B, L)
        mask = torch.gather(real, 1, order)
        flat = trips.points.reshape(b, t * e, p * 2)
        points = torch.gather(flat, 1, order[..., None].expand(b, width, p * 2))
        classes = torch.gather(trips.classes.reshape(b, t * e), 1, order)
        onehot = nn.functional.one_hot(classes, self.config.n_classes).to(points.dtype)
        geo = sinusoidal(points, self.config.pe_frequencies)
        parts = [self.semantics(onehot), self.geometry(geo)]
        if self.config.trip_encoding:
            trip_idx = torch.div(order, e, rounding_mode="floor").clamp_max(self.config.max_trips - 1)
            elem_idx = (order % e).clamp_max(self.config.max_elements - 1)
            parts.append(self.trip_embedding(trip_idx))
            parts.append(self.element_embedding(elem_idx))
        x = self.project(torch.cat(parts, dim=-1))
        x = torch.cat([self.null.expand(b, 1, -1), x], dim=1)
        mask = torch.cat([torch.ones((b, 1), dtype=torch.bool, device=x.device), mask], dim=1)
        attention_mask = key_padding_mask(mask, x.dtype)
        for layer in cast(list[nn.ModuleList], self.layers):
            attention, ffn = cast(Attention, layer[0]), cast(FeedForward, layer[1])
            x = ffn(attention(x, mask=attention_mask))
        return EncodedElements(self.norm(x), mask)
