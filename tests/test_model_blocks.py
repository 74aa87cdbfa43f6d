"""Attention and its stacked projections against the plain formulas, bit for bit where promised."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from egcvmap_stream.model.blocks import Attention, StackedLinear, key_padding_mask

torch.set_num_threads(1)


def _layers(n: int, d_in: int, d_out: int, seed: int) -> list[nn.Linear]:
    torch.manual_seed(seed)
    return [nn.Linear(d_in, d_out) for _ in range(n)]


@pytest.mark.parametrize("rows", [1, 62, 240, 2330])
def test_stacked_linear_is_each_linear_bit_for_bit(rows: int) -> None:
    """At the model's widths (64 inputs, 64 outputs per layer); a BLAS may round narrower
    layers differently once stacked."""
    layers = _layers(3, 64, 64, seed=rows)
    x = torch.randn(rows, 64)
    with torch.no_grad():
        stacked = StackedLinear(*layers)(x)
        separate = torch.cat([layer(x) for layer in layers], dim=-1)
    assert torch.equal(stacked, separate)


def test_stacked_linear_follows_changed_weights() -> None:
    """The kept concatenation is rebuilt after an in-place update or a loaded state."""
    layers = _layers(2, 8, 4, seed=0)
    stacked = StackedLinear(*layers)
    x = torch.randn(5, 8)
    with torch.no_grad():
        first = stacked(x)
        layers[1].weight.add_(1.0)
        after_update = stacked(x)
        expected_update = torch.cat([layers[0](x), layers[1](x)], dim=-1)
        fresh = _layers(2, 8, 4, seed=7)
        layers[0].load_state_dict(fresh[0].state_dict())
        after_load = stacked(x)
        expected_load = torch.cat([fresh[0](x), layers[1](x)], dim=-1)
    torch.testing.assert_close(after_update, expected_update)
    assert not torch.allclose(after_update, first)
    torch.testing.assert_close(after_load, expected_load)


def test_stacked_linear_gradients_reach_every_layer() -> None:
    layers = _layers(2, 6, 3, seed=1)
    x = torch.randn(4, 6)
    StackedLinear(*layers)(x).pow(2).sum().backward()
    stacked_grads = [(layer.weight.grad.clone(), layer.bias.grad.clone()) for layer in layers]  # type: ignore[union-attr]
    for layer in layers:
        layer.zero_grad()
    torch.cat([layer(x) for layer in layers], dim=-1).pow(2).sum().backward()
    for layer, (weight_grad, bias_grad) in zip(layers, stacked_grads, strict=True):
        torch.testing.assert_close(weight_grad, layer.weight.grad)
        torch.testing.assert_close(bias_grad, layer.bias.grad)


def test_key_padding_mask() -> None:
    assert key_padding_mask(torch.ones(2, 3, dtype=torch.bool), torch.float32) is None
    real = torch.tensor([[True, False, True], [True, True, True]])
    mask = key_padding_mask(real, torch.float32)
    assert mask is not None and mask.shape == (2, 1, 1, 3)
    expected = torch.tensor([[0.0, -math.inf, 0.0], [0.0, 0.0, 0.0]])
    assert torch.equal(mask[:, 0, 0], expected)


def _reference(
    attention: Attention,
    x: torch.Tensor,
    memory: torch.Tensor | None,
    real: torch.Tensor | None,
    query_pos: torch.Tensor | None,
    key_pos: torch.Tensor | None,
) -> torch.Tensor:
    """Multi-head attention written out: softmax(q k^T / sqrt(d_h)) v over the real keys."""
    h = attention.n_heads
    xn = attention.norm(x)
    mem = xn if memory is None else memory
    q = attention.q(xn if query_pos is None else xn + query_pos)
    k = attention.k(mem if key_pos is None else mem + key_pos)
    v = attention.v(mem)
    n, length, d = q.shape
    s = k.shape[1]
    qh = q.view(n, length, h, d // h).transpose(1, 2)
    kh = k.view(n, s, h, d // h).transpose(1, 2)
    vh = v.view(n, s, h, d // h).transpose(1, 2)
    logits = qh @ kh.transpose(-1, -2) / math.sqrt(d // h)
    if real is not None:
        logits = logits.masked_fill(~real[:, None, None, :], -math.inf)
    out = (logits.softmax(-1) @ vh).transpose(1, 2).reshape(n, length, d)
    return x + attention.out(out)


@pytest.mark.parametrize("case", ["self", "self with positions", "cross", "cross with key positions"])
def test_attention_matches_the_written_out_formula(case: str) -> None:
    torch.manual_seed(3)
    attention = Attention(16, 4, 0.0).eval()
    x = torch.randn(2, 5, 16)
    memory = torch.randn(2, 7, 16) if case.startswith("cross") else None
    pos = torch.randn(2, 5, 16) if case == "self with positions" else None
    key_pos = pos if memory is None else (torch.randn(2, 7, 16) if "key" in case else None)
    query_pos = pos if memory is None else torch.randn(2, 5, 16)
    s = 5 if memory is None else 7
    real = torch.ones(2, s, dtype=torch.bool)
    real[1, 2:4] = False
    with torch.no_grad():
        got = attention(x, memory, key_padding_mask(real, x.dtype), query_pos=query_pos, key_pos=key_pos)
        expected = _reference(attention, x, memory, real, query_pos, key_pos)
        unmasked = attention(x, memory, None, query_pos=query_pos, key_pos=key_pos)
        expected_unmasked = _reference(attention, x, memory, None, query_pos, key_pos)
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(unmasked, expected_unmasked, atol=1e-5, rtol=1e-5)
    assert not torch.allclose(got[1], unmasked[1], atol=1e-3)  # the padding mattered
