"""Pose heads: unit quaternions with w >= 0, identity start, float64 gradients."""

from __future__ import annotations

import pytest
import torch
from torch.autograd import gradcheck

from transcamp.model.heads import AbsolutePoseHead, RelativePoseHead, unit_canonical
from transcamp.poses import quat_canonical, quat_normalize

D = 16


def test_heads_unit_quaternions_and_identity_start():
    torch.manual_seed(0)
    h = torch.randn(2, 3, D)
    p = torch.zeros(2, 3, 7)
    p[..., 0] = 1
    q, t = AbsolutePoseHead(D)(h, p)
    assert torch.allclose(q.norm(dim=-1), torch.ones(2, 3)) and (q[..., 0] >= 0).all()
    assert (q - p[..., :4]).abs().max() < 0.2       # small initial refinement of the identity
    e = torch.randn(2, 3, 3, D)
    pe = torch.zeros(2, 3, 3, 7)
    pe[..., 0] = 1
    for mode in ("edge", "nodes"):
        eq, et = RelativePoseHead(D, mode)(h, e, pe)
        assert eq.shape == (2, 3, 3, 4) and et.shape == (2, 3, 3, 3)
    raw = torch.randn(100, 4)
    assert torch.allclose(unit_canonical(raw), quat_canonical(quat_normalize(raw)), atol=1e-6)



@pytest.mark.parametrize("mode", ["edge", "nodes"])
def test_heads_gradcheck_float64(mode):
    torch.manual_seed(0)
    h = torch.randn(1, 3, D, dtype=torch.float64, requires_grad=True)
    p = torch.zeros(1, 3, 7, dtype=torch.float64)
    p[..., 0] = 1
    e = torch.randn(1, 3, 3, D, dtype=torch.float64, requires_grad=True)
    pe = torch.zeros(1, 3, 3, 7, dtype=torch.float64)
    pe[..., 0] = 1
    head = AbsolutePoseHead(D).double()
    assert gradcheck(lambda h: head(h, p), (h,), eps=1e-6, atol=1e-5)
    rel = RelativePoseHead(D, mode).double()
    assert gradcheck(lambda h, e: rel(h, e, pe), (h, e), eps=1e-6, atol=1e-5)
