"""Hierarchical-query decoder (the paper's configuration) and the segmentation branch.

Queries are instance queries plus point queries shared across instances: query (i, j) is
``instance[i] + point[j]``. Each cascaded layer runs self-attention among instances (per
point index), cross-attention to the encoded elements (and foreground tokens), and
intra-instance self-attention among one instance's points, then a feed-forward block.
Shared heads predict class logits per instance and refine points per layer (iterative
refinement in logit space). Foreground queries, one per BEV cell group, cross-attend to
the encoded elements and predict the tile's foreground mask; their tokens join the memory
the instance queries attend to.
"""

from __future__ import annotations

from typing import NamedTuple, cast

import torch
from torch import nn

from egcvmap_stream.model.blocks import MLP, Attention, FeedForward, key_padding_mask, sinusoidal
from egcvmap_stream.model.config import ModelConfig
from egcvmap_stream.model.encoder import EncodedElements


class LayerPrediction(NamedTuple):
    """One decoder layer's output: ``points`` (B, Q, P, 2) normalised, ``logits`` (B, Q, K)."""

    points: torch.Tensor
    logits: torch.Tensor


class Predictions(NamedTuple):
    """Model output. ``layers[-1]`` is final; ``query_mask`` (B, Q) marks real queries;
    ``corners`` (B, Q, 4, 2) crosswalk corners where the model predicts them;
    ``seg_logits`` (B, S, S) foreground logits where the branch is on; ``support`` (B, Q)
    trips behind each query where known (anchored)."""

    layers: tuple[LayerPrediction, ...]
    query_mask: torch.Tensor
    corners: torch.Tensor | None
    seg_logits: torch.Tensor | None
    support: torch.Tensor | None

    @property
    def final(self) -> LayerPrediction:
        return self.layers[-1]


def inverse_sigmoid(x: torch.Tensor, eps: float = 1e-4) -> torch.Tensor:
    x = x.clamp(eps, 1.0 - eps)
    return torch.log(x / (1.0 - x))


class SegmentationBranch(nn.Module):
    """Foreground queries -> (B, S, S) logits, plus their tokens for the instance decoder."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        d, g, u = config.d_model, config.seg_grid, config.seg_upsample
        self.grid, self.up = g, u
        self.queries = nn.Parameter(torch.randn(g * g, d) * 0.02)
        centres = (torch.arange(g, dtype=torch.float32) + 0.5) / g
        gy, gx = torch.meshgrid(centres, centres, indexing="ij")
        self.cells: torch.Tensor
        self.register_buffer("cells", torch.stack([gx, gy], dim=-1).reshape(g * g, 2), persistent=False)
        self.cell_pos = MLP([2 * 2 * config.pe_frequencies, d, d])
        self.frequencies = config.pe_frequencies
        self.layers = nn.ModuleList(
            nn.ModuleList(
                [
                    Attention(d, config.n_heads, config.dropout),
                    Attention(d, config.n_heads, config.dropout),
                    FeedForward(d, config.ffn_dim, config.dropout),
                ]
            )
            for _ in range(config.seg_decoder_layers)
        )
        self.norm = nn.LayerNorm(d)
        self.head = MLP([d, d, u * u])

    def forward(self, memory: EncodedElements) -> tuple[torch.Tensor, torch.Tensor]:
        b = memory.tokens.shape[0]
        pos = self.cell_pos(sinusoidal(self.cells, self.frequencies))[None].expand(b, -1, -1)
        x = self.queries[None].expand(b, -1, -1)
        memory_mask = key_padding_mask(memory.mask, x.dtype)
        for layer in cast(list[nn.ModuleList], self.layers):
            self_attention, cross_attention = cast(Attention, layer[0]), cast(Attention, layer[1])
            ffn = cast(FeedForward, layer[2])
            x = self_attention(x, query_pos=pos, key_pos=pos)
            x = ffn(cross_attention(x, memory.tokens, memory_mask, query_pos=pos))
        x = self.norm(x)
        g, u = self.grid, self.up
        logits = self.head(x).reshape(b, g, g, u, u).permute(0, 1, 3, 2, 4).reshape(b, g * u, g * u)
        return logits, x + pos


class HierarchicalDecoderLayer(nn.Module):
    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        d, h, p = config.d_model, config.n_heads, config.dropout
        self.inter = Attention(d, h, p)
        self.cross = Attention(d, h, p)
        self.intra = Attention(d, h, p)
        self.ffn = FeedForward(d, config.ffn_dim, p)

    def forward(
        self, q: torch.Tensor, pos: torch.Tensor, memory: torch.Tensor, memory_mask: torch.Tensor | None
    ) -> torch.Tensor:
        """``memory_mask``: :func:`~egcvmap_stream.model.blocks.key_padding_mask` of the memory."""
        b, n_q, n_p, d = q.shape
        x = q.transpose(1, 2).reshape(b * n_p, n_q, d)
        pos_t = pos.transpose(1, 2).reshape(b * n_p, n_q, d)
        x = self.inter(x, query_pos=pos_t, key_pos=pos_t)
        x = x.reshape(b, n_p, n_q, d).transpose(1, 2).reshape(b, n_q * n_p, d)
        x = self.cross(x, memory, memory_mask, query_pos=pos.reshape(b, n_q * n_p, d))
        x = x.reshape(b * n_q, n_p, d)
        pos_i = pos.reshape(b * n_q, n_p, d)
        x = self.intra(x, query_pos=pos_i, key_pos=pos_i)
        return self.ffn(x).reshape(b, n_q, n_p, d)


class HierarchicalDecoder(nn.Module):
    """Learned instance and point queries, as the paper describes."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        d = config.d_model
        self.config = config
        self.instance_queries = nn.Parameter(torch.randn(config.num_instance_queries, d) * 0.02)
        self.point_queries = nn.Parameter(torch.randn(config.n_points, d) * 0.02)
        self.reference = nn.Linear(d, 2)
        self.point_pos = MLP([2 * 2 * config.pe_frequencies, d, d])
        self.layers = nn.ModuleList(HierarchicalDecoderLayer(config) for _ in range(config.decoder_layers))
        self.norm = nn.LayerNorm(d)
        self.class_head = MLP([d, d, config.n_classes])
        self.point_head = MLP([d, d, 2])
        last = cast(nn.Linear, self.point_head[-1])
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        nn.init.constant_(cast(nn.Linear, self.class_head[-1]).bias, -2.0)

    def forward(self, memory: torch.Tensor, memory_mask: torch.Tensor) -> tuple[LayerPrediction, ...]:
        b = memory.shape[0]
        q = (self.instance_queries[:, None] + self.point_queries[None])[None].expand(b, -1, -1, -1)
        ref = self.reference(q).sigmoid()
        attention_mask = key_padding_mask(memory_mask, memory.dtype)
        outputs = []
        for i, layer in enumerate(self.layers):
            base = ref if i == 0 else ref.detach()  # the first layer trains the reference head
            pos = self.point_pos(sinusoidal(ref.detach(), self.config.pe_frequencies))
            q = layer(q, pos, memory, attention_mask)
            qn = self.norm(q)
            ref = (inverse_sigmoid(base) + self.point_head(qn)).sigmoid()
            outputs.append(LayerPrediction(ref, self.class_head(qn.mean(dim=2))))
        return tuple(outputs)
