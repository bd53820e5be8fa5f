"""Graph-transformer layer with edge features (paper eqs. 4-7): scopes, the attention equation,
masked batch norm, float64 gradients."""

from __future__ import annotations

import pytest
import torch
from helpers import layer_graph as graph
from torch.autograd import gradcheck

from transcamp.model.graph_transformer import GraphTransformerLayer, MaskedBatchNorm

D = 16


@pytest.mark.parametrize("norm", ["layer", "batch"])
def test_graph_transformer_edges_scope(norm):
    h, e, adj, em, nm = graph()
    layer = GraphTransformerLayer(D, heads=4, scope="edges", norm=norm).eval()
    h1, e1, att = layer(h, e, adj, em, nm)
    assert h1.shape == h.shape and e1.shape == e.shape and att.shape == adj.shape
    assert (att[~em] == 0).all() and (e1[~em] == 0).all()
    assert torch.allclose(att.sum(-1), torch.ones(1, 5), atol=1e-5)
    h2 = h.clone()
    h2[:, 3] += 3.0                      # node 3 is not a neighbour of 0, 1, 2
    assert torch.allclose(layer(h2, e, adj, em, nm)[0][:, :3], h1[:, :3], atol=1e-6)
    e2 = e.clone()
    e2[:, 0, 3] += 3.0                   # a non-edge feature changes nothing
    assert torch.allclose(layer(h, e2, adj, em, nm)[0], h1, atol=1e-6)
    h3 = h.clone()
    h3[:, 1] += 3.0
    assert not torch.allclose(layer(h3, e, adj, em, nm)[0][:, 0], h1[:, 0], atol=1e-4)


def test_graph_transformer_attention_equation():
    h, e, adj, em, nm = graph(N=3, edges=((0, 1), (0, 2)))
    layer = GraphTransformerLayer(D, heads=2, scope="edges").eval()
    _, _, att = layer(h, e, adj, em, nm)
    q, k = layer.Q(h).view(1, 3, 2, 8), layer.K(h).view(1, 3, 2, 8)
    s = torch.stack([(q[0, 0] * k[0, j] / 8 ** 0.5 * layer.E(e[0, 0, j]).view(2, 8)).sum(-1)
                     for j in range(3)])
    w = torch.softmax(s.clamp(-5, 5), dim=0)        # node 0 sees all three
    assert torch.allclose(att[0, 0], w.mean(-1), atol=1e-6)


def test_graph_transformer_global_scope_masks_padding():
    h, e, adj, em, nm = graph(N=6, edges=((0, 1),), real=4)
    layer = GraphTransformerLayer(D, heads=4, scope="global").eval()
    h1, e1, att = layer(h, e, adj, em, nm)
    assert att[:, :4, :4].gt(0).all()            # non-edges among real nodes get attention
    assert att[:, 4:].abs().max() == 0 and att[:, :, 4:].abs().max() == 0
    assert h1[:, 4:].abs().max() == 0
    h2 = h.clone()
    h2[:, 4:] = torch.randn(1, 2, D) * 100
    assert torch.allclose(layer(h2, e, adj, em, nm)[0][:, :4], h1[:, :4], atol=1e-6)


def test_masked_batch_norm_ignores_masked_entries():
    bn = MaskedBatchNorm(3).train()
    x = torch.randn(10, 3)
    mask = torch.zeros(10, dtype=torch.bool)
    mask[:6] = True
    y = bn(x, mask)
    assert torch.allclose(y[:6].mean(0), torch.zeros(3), atol=1e-5)
    x2 = x.clone()
    x2[6:] = 1e3
    assert torch.allclose(MaskedBatchNorm(3).train()(x2, mask)[:6], y[:6], atol=1e-5)



@pytest.mark.parametrize("scope", ["edges", "global"])
def test_graph_transformer_gradcheck_float64(scope):
    h, e, adj, em, nm = graph(N=4, edges=((0, 1), (2, 3)), real=4)
    layer = GraphTransformerLayer(D, heads=2, scope=scope).double().eval()
    h, e = h.double().requires_grad_(), e.double().requires_grad_()
    adj = adj.double()

    def f(h, e):
        h1, e1, att = layer(h, e, adj, em, nm)
        return h1, e1, att

    assert gradcheck(f, (h, e), eps=1e-6, atol=1e-5)
