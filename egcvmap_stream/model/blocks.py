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


def key_padding_mask(key_mask: torch.Tensor, dtype: torch.dtype) -> torch.Tensor | None:
    """(N, S) real keys (True) -> the (N, 1, 1, S) additive mask attention takes (``-inf`` at
    padding), or ``None`` when every key is real: a zero mask changes nothing, so one forward
    builds each mask once and a tile alone (no padding) attends without one."""
    if bool(key_mask.all()):
        return None
    n, s = key_mask.shape
    mask = torch.zeros((n, 1, 1, s), dtype=dtype, device=key_mask.device)
    return mask.masked_fill(~key_mask[:, None, None, :], float("-inf"))


class StackedLinear:
    """One matrix product for several ``nn.Linear`` of the same input: their weights and biases
    concatenated along the outputs. Each output column is the same dot product as in its own
    layer; at the model's widths (64 inputs, 64 outputs per layer) the BLAS rounds it the same
    as well (``tests/test_model_blocks.py``), though it may not for narrower layers. The layers
    keep their parameters (and checkpoint names). Without gradients the concatenation is kept
    until a parameter changes."""

    def __init__(self, *layers: nn.Linear) -> None:
        self.layers = layers
        self._key: tuple[int, ...] = ()
        self._stacked: tuple[torch.Tensor, torch.Tensor] | None = None

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        params = [p for layer in self.layers for p in (layer.weight, layer.bias)]
        if torch.is_grad_enabled():  # training: the gradient flows through the concatenation
            weight, bias = self._concatenate()
        else:
            key = tuple(v for p in params for v in (p._version, p.data_ptr()))
            if self._stacked is None or key != self._key:
                self._stacked, self._key = self._concatenate(), key
            weight, bias = self._stacked
        return nn.functional.linear(x, weight, bias)

    def _concatenate(self) -> tuple[torch.Tensor, torch.Tensor]:
        return (
            torch.cat([layer.weight for layer in self.layers]),
            torch.cat([layer.bias for layer in self.layers]),
        )


class Attention(nn.Module):
    """Pre-norm residual multi-head attention of ``x`` (N, L, d) over ``memory`` (N, S, d).

    ``memory=None`` is self-attention. ``mask`` is :func:`key_padding_mask` of the keys
    (every row must keep at least one real key). Projections whose inputs are one tensor
    (self-attention: queries and keys with the same positions, values too without positions;
    cross-attention: keys and values without key positions) run as one matrix product.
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
        self._qkv = StackedLinear(self.q, self.k, self.v)
        self._qk = StackedLinear(self.q, self.k)
        self._kv = StackedLinear(self.k, self.v)

    def forward(
        self,
        x: torch.Tensor,
        memory: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
        query_pos: torch.Tensor | None = None,
        key_pos: torch.Tensor | None = None,
    ) -> torch.Tensor:
        n, length, d = x.shape
        xn = self.norm(x)
        mem = xn if memory is None else memory
        q_in = xn if query_pos is None else xn + query_pos
        same_positions = memory is None and key_pos is query_pos
        k_in = q_in if same_positions else (mem if key_pos is None else mem + key_pos)
        if q_in is k_in and k_in is mem:
            q, k, v = self._qkv(q_in).split(d, dim=-1)
        elif q_in is k_in:
            q, k = self._qk(q_in).split(d, dim=-1)
            v = self.v(mem)
        elif k_in is mem:
            q = self.q(q_in)
            k, v = self._kv(mem).split(d, dim=-1)
        else:
            q, k, v = self.q(q_in), self.k(k_in), self.v(mem)
        attn = nn.functional.scaled_dot_product_attention(
            self._heads(q),
            self._heads(k),
            self._heads(v),
            attn_mask=mask,
            dropout_p=self.dropout if self.training else 0.0,
        )
        return x + self.out(attn.transpose(1, 2).reshape(n, length, d))

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        """(N, L, d) -> (N, heads, L, d / heads), a view."""
        n, length, d = x.shape
        return x.view(n, length, self.n_heads, d // self.n_heads).transpose(1, 2)
