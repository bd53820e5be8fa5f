"""TransCamP variants: shapes, padding, masking, gradients, config, scripting."""

from __future__ import annotations

import pytest
import torch
from helpers import random_batch

from transcamp.errors import TransCampError
from transcamp.model import VARIANTS, ModelConfig, TransCamP, build_model
from transcamp.poses import relative_qt

C = 24




def small_model(variant="transcamp", **kw):
    torch.manual_seed(0)
    cfg = dict(backbone="none", feature_dim=C, hidden_dim=32, heads=4)
    cfg.update(kw)
    return build_model(variant, **cfg).eval()


def slice_window(batch, b, n):
    """Window ``b`` of a batch, cut to its ``n`` real nodes, as a batch of one."""
    out = {}
    for k, v in batch.items():
        v = v[b:b + 1]
        if k in ("features", "node_mask", "order", "q_gt", "t_gt"):
            v = v[:, :n]
        else:
            v = v[:, :n, :n]
        out[k] = v.clone()
    return out


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("scope", ["edges", "global"])
def test_output_shapes_and_unit_quaternions(variant, scope):
    batch = random_batch()
    out = small_model(variant, attention_scope=scope)(batch)
    B, N = 2, 5
    assert set(out) == {"q", "t", "edge_q", "edge_t", "attention"}
    assert out["q"].shape == (B, N, 4) and out["t"].shape == (B, N, 3)
    assert out["edge_q"].shape == (B, N, N, 4) and out["edge_t"].shape == (B, N, N, 3)
    assert out["attention"].shape == (B, N, N)
    for q in (out["q"], out["edge_q"]):
        assert torch.allclose(q.norm(dim=-1), torch.ones(q.shape[:-1]), atol=1e-5)
        assert (q[..., 0] >= 0).all()
    assert all(torch.isfinite(v).all() for v in out.values())


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("scope", ["edges", "global"])
def test_padding_does_not_change_real_nodes(variant, scope):
    batch = random_batch(sizes=(4, 7), N=7, seed=1)
    model = small_model(variant, attention_scope=scope)
    padded = model(batch)
    alone = model(slice_window(batch, 0, 4))
    for key in ("q", "t"):
        assert torch.allclose(padded[key][0, :4], alone[key][0], atol=1e-5), key
    for key in ("edge_q", "edge_t", "attention"):
        assert torch.allclose(padded[key][0, :4, :4], alone[key][0], atol=1e-5), key


@pytest.mark.parametrize("scope", ["edges", "global"])
def test_padded_nodes_get_no_attention(scope):
    batch = random_batch(sizes=(3, 6), N=6, seed=2)
    att = small_model("graph", attention_scope=scope)(batch)["attention"]
    assert att[0, :, 3:].abs().max() == 0 and att[0, 3:, :].abs().max() == 0
    rows = att[0, :3, :3].sum(-1)
    assert torch.allclose(rows, torch.ones(3), atol=1e-5)


def test_edges_scope_nothing_flows_along_non_edges():
    comps = [[0, 1, 2], [3, 4]]
    batch = random_batch(sizes=(5,), components=comps, seed=3)
    model = small_model("graph", attention_scope="edges")
    base = model(batch)["q"][0, 0]
    far = {k: v.clone() for k, v in batch.items()}
    far["features"][0, 3] += 5.0
    assert torch.allclose(model(far)["q"][0, 0], base, atol=1e-6)
    near = {k: v.clone() for k, v in batch.items()}
    near["features"][0, 1] += 5.0
    assert not torch.allclose(model(near)["q"][0, 0], base, atol=1e-4)


def test_global_scope_lets_information_cross_non_edges():
    batch = random_batch(sizes=(5,), components=[[0, 1, 2], [3, 4]], seed=3)
    model = small_model("no-mpnn", attention_scope="global", temporal_layers=0)
    base = model(batch)["q"][0, 0]
    far = {k: v.clone() for k, v in batch.items()}
    far["features"][0, 3] += 5.0
    assert not torch.allclose(model(far)["q"][0, 0], base, atol=1e-5)


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("scope", ["edges", "global"])
def test_gradients_reach_every_trainable_parameter(variant, scope):
    from transcamp.loss import GraphLoss

    model = small_model(variant, attention_scope=scope, norm="layer").train()
    batch = random_batch(seed=4)
    loss, _ = GraphLoss(edge_supervision="both")(model(batch), batch)
    loss.backward()
    missing = [n for n, p in model.named_parameters()
               if p.requires_grad and (p.grad is None or p.grad.abs().max() == 0)]
    assert not missing


def test_batch_norm_option_runs_and_respects_padding():
    model = small_model("graph", norm="batch")
    batch = random_batch(sizes=(4, 7), N=7, seed=5)
    padded, alone = model(batch), model(slice_window(batch, 0, 4))
    assert torch.allclose(padded["q"][0, :4], alone["q"][0], atol=1e-5)


def test_posenet_ignores_graph_inputs():
    model = small_model("posenet")
    batch = random_batch(seed=6)
    out = model(batch)
    other = dict(batch)
    other["adj"] = torch.rand_like(batch["adj"])
    other["edge_mask"] = torch.ones_like(batch["edge_mask"])
    other["rel_init"] = torch.randn_like(batch["rel_init"])
    other["order"] = batch["order"].flip(-1)
    other.pop("corr")
    other.pop("corr_mask")
    out2 = model(other)
    for k in out:
        assert torch.equal(out[k], out2[k])
    q, t = out["q"], out["t"]
    iq, it = relative_qt(q[:, :, None], t[:, :, None], q[:, None, :], t[:, None, :])
    iq = iq * torch.sign(iq[..., :1])
    assert torch.allclose(out["edge_q"], iq, atol=1e-5) and torch.allclose(out["edge_t"], it, atol=1e-5)


def test_corr_evidence_is_used_and_switchable():
    batch = random_batch(seed=7)
    other = {k: v.clone() for k, v in batch.items()}
    other["corr"] = other["corr"] * 0.5
    with_corr = small_model(use_corr=True)
    assert not torch.allclose(with_corr(batch)["q"], with_corr(other)["q"])
    no_corr = small_model(use_corr=False)
    assert torch.equal(no_corr(batch)["q"], no_corr(other)["q"])
    assert torch.isfinite(with_corr({k: v for k, v in batch.items() if not k.startswith("corr")})["q"]).all()


def test_config_round_trip_and_validation():
    cfg = ModelConfig(variant="graph", backbone="none", feature_dim=C, hidden_dim=32,
                      attention_scope="global")
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    m1 = TransCamP(cfg)
    m2 = TransCamP(ModelConfig.from_dict(cfg.to_dict()))
    m2.load_state_dict(m1.state_dict())
    batch = random_batch()
    assert torch.equal(m1.eval()(batch)["q"], m2.eval()(batch)["q"])
    with pytest.raises(TransCampError):
        ModelConfig(variant="nope")
    with pytest.raises(TransCampError):
        ModelConfig(backbone="none")
    with pytest.raises(TransCampError):
        ModelConfig.from_dict({"hidden": 3})
    assert ModelConfig().hidden_dim == 256 and ModelConfig().heads == 4


@pytest.mark.filterwarnings("ignore::FutureWarning")
@pytest.mark.parametrize("variant", ["transcamp", "posenet"])
def test_torchscript(variant):
    model = small_model(variant)
    batch = random_batch(seed=8)
    scripted = torch.jit.script(model)
    a, b = model(batch), scripted(batch)
    for k in a:
        assert torch.allclose(a[k], b[k], atol=1e-6)


def test_images_path_with_backbone_and_fmap_sampling():
    torch.manual_seed(0)
    with pytest.warns(UserWarning, match="RANDOM"):
        model = build_model("transcamp", backbone="efficientnet_lite0", backbone_weights="random",
                            hidden_dim=32, use_fmap=True).eval()
    batch = random_batch(sizes=(2, 1), N=2, seed=9)
    batch.pop("features")
    batch["images"] = torch.randn(2, 2, 3, 64, 80)
    out = model(batch)
    assert out["q"].shape == (2, 2, 4) and torch.isfinite(out["t"]).all()
    feats, fmap = model.image_features(batch["images"])
    assert feats.shape == (2, 2, 1280) and fmap.shape == (2, 2, 112, 4, 5)
    assert not any(p.requires_grad for p in model.backbone.parameters())


def test_restore_without_backbone_weights_is_silent(recwarn):
    cfg = ModelConfig(backbone="efficientnet_lite0", hidden_dim=32)
    model = TransCamP(cfg, load_backbone_weights=False)
    assert model.backbone is not None and not [w for w in recwarn if "RANDOM" in str(w.message)]


@pytest.mark.filterwarnings("ignore::FutureWarning")
def test_l2_input_norm_sees_only_the_descriptor_direction():
    model = small_model("transcamp", input_norm="l2")
    batch = random_batch(sizes=(4, 5), N=5, seed=9)
    scaled = dict(batch, features=batch["features"] * 3.0)
    a, b = model(batch), model(scaled)
    assert torch.allclose(a["q"], b["q"], atol=1e-5) and torch.allclose(a["t"], b["t"], atol=1e-5)
    plain = small_model("transcamp")(scaled)
    assert not torch.allclose(plain["t"], b["t"], atol=1e-3)
    alone = model(slice_window(batch, 0, 4))
    assert torch.allclose(a["t"][0, :4], alone["t"][0], atol=1e-5)  # padding still inert
    scripted = torch.jit.script(model)
    assert torch.allclose(scripted(batch)["t"], a["t"], atol=1e-6)
    with pytest.raises(TransCampError, match="input_norm"):
        ModelConfig(input_norm="batch")
