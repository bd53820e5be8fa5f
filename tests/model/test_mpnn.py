"""MPNN layer (paper eq. 3) and the correspondence encoder: equation, masks, float64 gradients."""

from __future__ import annotations

import torch
from helpers import layer_graph as graph
from torch.autograd import gradcheck

from transcamp.model.mpnn import CorrespondenceEncoder, MPNNLayer, corr_statistics, sample_fmap_at_corr

D = 16


def test_mpnn_matches_equation_and_masks():
    z, _, adj, em, nm = graph()
    layer = MPNNLayer(D).eval()
    out = layer(z, adj, em, nm)
    # node 1 has neighbours 0 and 2 with equal m_ij -> message is their mean
    msg = 0.5 * (layer.message(z[:, 0]) + layer.message(z[:, 2]))
    ref = layer.norm(z[:, 1] + layer.update(torch.cat((z[:, 1], msg), -1)))
    assert torch.allclose(out[:, 1], ref, atol=1e-6)
    z2 = z.clone()
    z2[:, 3] += 3.0
    assert torch.allclose(layer(z2, adj, em, nm)[:, :3], out[:, :3], atol=1e-6)


def test_mpnn_isolated_and_padded_nodes():
    z, _, adj, em, nm = graph(N=6, edges=((0, 1),), real=4)
    out = MPNNLayer(D)(z, adj, em, nm)
    assert torch.isfinite(out).all() and out[:, 4:].abs().max() == 0


def test_corr_statistics_and_fmap_sampling():
    corr = torch.zeros(1, 2, 2, 3, 4)
    corr[0, 0, 1, :, :] = torch.tensor([[0.0, 0.0, 0.5, 0.0], [0.2, 0.2, 0.7, 0.2], [9, 9, 9, 9]])
    mask = torch.zeros(1, 2, 2, 3, dtype=torch.bool)
    mask[0, 0, 1, :2] = True
    s = corr_statistics(corr, mask)
    assert torch.allclose(s[0, 0, 1, :2], torch.tensor([0.5, 0.0]))
    assert torch.allclose(s[0, 0, 1, 2:4], torch.zeros(2), atol=1e-5)
    assert torch.allclose(s[0, 0, 1, 8], torch.tensor(2 / 3))
    assert s[0, 1, 0].abs().max() == 0
    # constant feature maps: sampled means are the constants of image i and image j
    fmap = torch.stack((torch.full((4, 6, 6), 1.0), torch.full((4, 6, 6), 2.0)))[None]
    f = sample_fmap_at_corr(fmap, corr, mask)
    assert torch.allclose(f[0, 0, 1], torch.tensor([1.0] * 4 + [2.0] * 4), atol=1e-5)
    enc = CorrespondenceEncoder(8, fmap_dim=4)
    em = torch.ones(1, 2, 2, dtype=torch.bool)
    assert enc(corr, mask, em, fmap).shape == (1, 2, 2, 8)
    assert enc(corr, mask, em, None).shape == (1, 2, 2, 8)



def test_mpnn_gradcheck_float64():
    z, _, adj, em, nm = graph(N=4, edges=((0, 1), (1, 2)), real=3)
    layer = MPNNLayer(D).double().eval()
    z = z.double().requires_grad_()
    adj = adj.double().requires_grad_()
    assert gradcheck(lambda z, a: layer(z, a, em, nm), (z, adj), eps=1e-6, atol=1e-5)


def test_correspondence_encoder_gradcheck_float64():
    torch.manual_seed(1)
    corr = (torch.rand(1, 3, 3, 4, 4, dtype=torch.float64) * 2 - 1).requires_grad_()
    mask = torch.rand(1, 3, 3, 4) > 0.3
    em = torch.ones(1, 3, 3, dtype=torch.bool)
    fmap = torch.randn(1, 3, 4, 5, 5, dtype=torch.float64, requires_grad=True)
    enc = CorrespondenceEncoder(8, fmap_dim=4).double().eval()
    assert gradcheck(lambda c, f: enc(c, mask, em, f), (corr, fmap), eps=1e-6, atol=1e-5)
