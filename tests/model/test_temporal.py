"""Temporal transformer encoder: padding, frame order, positional encoding, float64 gradients."""

from __future__ import annotations

import math

import torch
from torch.autograd import gradcheck

from transcamp.model.temporal import TemporalEncoder, sinusoidal_encoding

D = 16


def test_temporal_encoder_padding_and_order():
    torch.manual_seed(0)
    enc = TemporalEncoder(D, heads=4, layers=2).eval()
    h = torch.randn(1, 6, D)
    nm = torch.tensor([[True] * 4 + [False] * 2])
    order = torch.arange(6)[None]
    out = enc(h, order, nm)
    h2 = h.clone()
    h2[:, 4:] = 50.0
    assert torch.allclose(enc(h2, order, nm)[:, :4], out[:, :4], atol=1e-5)
    assert out[:, 4:].abs().max() == 0
    assert not torch.allclose(enc(h, order.flip(-1), nm)[:, :4], out[:, :4], atol=1e-4)
    pe = sinusoidal_encoding(torch.tensor([[0, 3]]), 8)
    assert torch.allclose(pe[0, 0], torch.tensor([0.0, 1.0] * 4))
    assert torch.allclose(pe[0, 1, :2], torch.tensor([math.sin(3.0), math.cos(3.0)]))



def test_temporal_encoder_gradcheck_float64():
    torch.manual_seed(0)
    enc = TemporalEncoder(D, heads=2, layers=1).double().eval()
    h = torch.randn(1, 4, D, dtype=torch.float64, requires_grad=True)
    nm = torch.tensor([[True, True, True, False]])
    assert gradcheck(lambda h: enc(h, torch.arange(4)[None], nm), (h,), eps=1e-6, atol=1e-5)
