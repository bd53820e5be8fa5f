"""Graph loss (paper §4.4): zero at the truth, the edge-supervision switch, gradients, overfit."""

from __future__ import annotations

import pytest
import torch
from helpers import random_batch

from transcamp.loss import TERMS, GraphLoss, describe_terms, nonfinite_terms, robust
from transcamp.poses import random_rotation_quat, relative_qt


def poses_batch(B=2, N=4, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    q = random_rotation_quat(B * N, generator=g, dtype=dtype).reshape(B, N, 4)
    t = torch.randn(B, N, 3, generator=g, dtype=dtype)
    node_mask = torch.ones(B, N, dtype=torch.bool)
    node_mask[B - 1, N - 1] = False
    edge_mask = torch.ones(B, N, N, dtype=torch.bool) & node_mask[:, :, None] & node_mask[:, None, :]
    edge_mask[0, 0, N - 1] = edge_mask[0, N - 1, 0] = False
    return {"q_gt": q, "t_gt": t, "node_mask": node_mask, "edge_mask": edge_mask}


def perfect(batch):
    q, t = batch["q_gt"], batch["t_gt"]
    eq, et = relative_qt(q[:, :, None], t[:, :, None], q[:, None, :], t[:, None, :])
    return {"q": q.clone(), "t": t.clone(), "edge_q": eq, "edge_t": et}


def perturbed(batch, seed=1, scale=0.3):
    g = torch.Generator().manual_seed(seed)
    out = perfect(batch)
    return {k: v + scale * torch.randn(v.shape, generator=g, dtype=v.dtype) for k, v in out.items()}


@pytest.mark.parametrize("rho", ["huber", "l1", "l2"])
@pytest.mark.parametrize("rot", ["geodesic", "chordal", "quat"])
@pytest.mark.parametrize("sup", ["consistency", "gt", "both"])
def test_zero_at_truth_positive_otherwise(rho, rot, sup):
    batch = poses_batch()
    loss = GraphLoss(rho=rho, rot_distance=rot, edge_supervision=sup)
    total, terms = loss(perfect(batch), batch)
    assert set(terms) == set(TERMS)
    assert float(total) < 1e-6
    total, terms = loss(perturbed(batch), batch)
    assert float(total) > 1e-3 and all(float(v) > 0 for v in terms.values())


def test_padding_and_non_edges_are_ignored():
    batch = poses_batch()
    out = perfect(batch)
    out["q"][1, 3] = torch.tensor([0.0, 1.0, 0.0, 0.0], dtype=torch.float64)   # padded node
    out["t"][1, 3] += 100
    out["edge_t"][0, 0, 3] += 100                                              # non-edge
    out["edge_t"][0, 2, 2] += 100                                              # self loop
    total, _ = GraphLoss(edge_supervision="gt")(out, batch)
    assert float(total) < 1e-6


def test_edge_supervision_switch():
    batch = poses_batch()
    out = perfect(batch)
    out["q"] = out["q"].roll(1, dims=1)      # wrong absolute poses, edges equal to the truth
    out["t"] = out["t"] + 1.0                 # (a shift keeps the implied relative translations)
    _, gt = GraphLoss(edge_supervision="gt")(out, batch)
    _, cons = GraphLoss(edge_supervision="consistency")(out, batch)
    _, both = GraphLoss(edge_supervision="both")(out, batch)
    assert float(gt["rel_rot"]) < 1e-6 and float(gt["rel_trans"]) < 1e-6
    assert float(cons["rel_rot"]) > 0.1
    assert torch.allclose(both["rel_rot"], 0.5 * (gt["rel_rot"] + cons["rel_rot"]))


def test_consistency_gradients_flow_to_nodes_and_edges():
    batch = poses_batch()
    out = {k: v.requires_grad_() for k, v in perturbed(batch).items()}
    _, terms = GraphLoss(edge_supervision="consistency")(out, batch)
    (terms["rel_rot"] + terms["rel_trans"]).backward()
    assert all(out[k].grad.abs().sum() > 0 for k in ("q", "t", "edge_q", "edge_t"))


def test_weights_and_mean_scaling():
    batch = poses_batch()
    out = perturbed(batch)
    total, terms = GraphLoss(alpha=2, alpha_t=0, beta=3, beta_t=0.5)(out, batch)
    ref = 2 * terms["rel_rot"] + 3 * terms["abs_rot"] + 0.5 * terms["abs_trans"]
    assert torch.allclose(total, ref)
    big = {k: torch.cat([v, v]) for k, v in batch.items()}
    out2 = {k: torch.cat([v, v]) for k, v in out.items()}
    assert torch.allclose(GraphLoss()(out2, big)[0], GraphLoss()(out, batch)[0])


@pytest.mark.parametrize("term", TERMS)
@pytest.mark.parametrize("rho,rot", [("huber", "geodesic"), ("l1", "chordal"), ("l2", "quat")])
def test_gradcheck(term, rho, rot):
    batch = poses_batch(B=1, N=3)
    base = perturbed(batch, scale=0.2)
    loss = GraphLoss(rho=rho, rot_distance=rot, edge_supervision="both", huber_delta=0.5)
    keys = ("q", "t", "edge_q", "edge_t")

    def fn(*tensors):
        return loss(dict(zip(keys, tensors)), batch)[1][term]

    inputs = tuple(base[k].clone().requires_grad_() for k in keys)
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5, fast_mode=True)


def test_robust_costs():
    x = torch.tensor([0.0, 0.5, 2.0])
    assert torch.allclose(robust(x, "huber", 1.0), torch.tensor([0.0, 0.125, 1.5]))
    assert torch.allclose(robust(x, "l1"), x) and torch.allclose(robust(x, "l2"), 0.5 * x * x)
    with pytest.raises(ValueError):
        GraphLoss(rho="cauchy")


def test_nonfinite_check():
    ok = {k: torch.tensor(1.0) for k in TERMS}
    assert nonfinite_terms(torch.tensor(4.0), ok) == []
    bad = dict(ok, abs_trans=torch.tensor(float("nan")))
    assert nonfinite_terms(torch.tensor(float("nan")), bad) == ["abs_trans", "total"]
    assert describe_terms(torch.tensor(float("nan")), bad, ["abs_trans", "total"]) == "abs_trans=nan, total=nan"


def test_tiny_overfit():
    from transcamp.model import build_model

    torch.manual_seed(0)
    batch = random_batch(sizes=(6, 4), seed=11)
    model = build_model("transcamp", backbone="none", feature_dim=24, hidden_dim=32, heads=4,
                        mpnn_layers=1, graph_layers=1, temporal_layers=1)
    loss = GraphLoss(edge_supervision="both")
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    first = float(loss(model(batch), batch)[0].detach())
    for _ in range(60):
        opt.zero_grad()
        total, terms = loss(model(batch), batch)
        assert nonfinite_terms(total, terms) == []
        total.backward()
        opt.step()
    assert float(total.detach()) < 0.1 * first
