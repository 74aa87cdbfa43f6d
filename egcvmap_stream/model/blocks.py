"""Building blocks shared by encoder and decoders: sinusoidal encodings, MLPs, attention."""

from __future__ import annotations

import math

import torch
from torch import nn


def sinusoidal(coords: torch.Tensor, frequencies: int) -> torch.Tensor:
    """(..., k) coordinates in about [0, 1] -> (..., k * 2 * frequencies) sin/cos features."""
    scales = (2.0 ** torch.arange(frequencies, dtype=coords.dtype, device=coords.device)) * math.pi
    angles = coords.unsqueeze(-1) * scales  # (..., k, F)
    return torch.cat([angles.sin(), angles.cos()], dim=-1).flatten(-2)


class MLP(nn.Sequential):
    """Linear layers with ReLU between them (none after the last)."""

    def __init__(self, dims: list[int]) -> None:
        layers: list[nn.Module] = []
        for i in range(len(dims) - 1):
            layers.append(nn.Linear(dims[i], dims[i + 1]))
            if i < len(dims) - 2:
                layers.append(nn.ReLU())
        super().__init__(*layers)


class FeedForward(nn.Module):
    """Pre-norm residual feed-forward block."""

    def __init__(self, d_model: int, ffn_dim: int, dropout: float) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(d_model)
        self.net = nn.Sequential(
            nn.Linear(d_model, ffn_dim), nn.ReLU(), nn.Dropout(dropout), nn.Linear(ffn_dim, d_model)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.net(self.norm(x))


class Attention(nn.Module):
    """Pre-norm residual multi-head attention of ``x`` (N, L, d) over ``memory`` (N, S, d).

    ``memory=None`` is self-attention. ``key_mask`` (N, S) marks real keys (True); every row
    must have at least one. ``bias`` (N, heads, L, S) is added to the attention logits.
    """

    def __init__(self, d_model: int, n_heads: int, dropout: float) -> None:
        super().__init__()
        self.n_heads = n_heads
        self.norm = nn.LayerNorm(d_model)
        self.q = nn.Linear(d_model, d_model)
        self.k = nn.Linear(d_model, d_model)
        self.v = nn.Linear(d_model, d_model)
        self.out = nn.Linear(d_model, d_model)
        self.dropout = dropout

    def forward(
        self,
        x: torch.Tensor,
        memory: torch.Tensor | None = None,
        key_mask: torch.Tensor | None = None,
        query_pos: torch.Tensor | None = None,
        key_pos: torch.Tensor | None = None,
        bias: torch.Tensor | None = None,
    ) -> torch.Tensor:
        n, length, d = x.shape
        h = self.n_heads
        xn = self.norm(x)
        mem = xn if memory is None else memory
        q_in = xn if query_pos is None else xn + query_pos
        k_in = mem if key_pos is None else mem + key_pos
        q = self.q(q_in).view(n, length, h, d // h).transpose(1, 2)
        s = mem.shape[1]
        k = self.k(k_in).reshape(n, s, h, d // h).transpose(1, 2)
        v = self.v(mem).reshape(n, s, h, d // h).transpose(1, 2)
        mask: torch.Tensor | None = None
        if key_mask is not None:
            mask = torch.zeros((n, 1, 1, s), dtype=x.dtype, device=x.device)
            mask = mask.masked_fill(~key_mask[:, None, None, :], float("-inf"))
        if bias is not None:
            mask = bias if mask is None else mask + bias
        attn = nn.functional.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0
        )
        return x + self.out(attn.transpose(1, 2).reshape(n, length, d))
