"""Learned ray weights (model.anchor_ray_weights: learned): the graph weighs each anchor's ray where the
triangulated start's rays meet."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import random_batch

from transcamp.config import load_config
from transcamp.errors import TransCampError
from transcamp.loss import GraphLoss
from transcamp.model import ModelConfig, build_model
from transcamp.model.rays import RAY_INPUTS, ray_inputs
from transcamp.poses import intersect_rays

C, K = 24, 4
TRIANGULATED = {"anchor_frame": "camera", "anchor_geometry": True, "anchor_triangulate": K, "anchor_votes": 2,
                "anchor_ray_sigma_deg": 1.0}


def weighted(weights: str = "learned", seed: int = 0):
    torch.manual_seed(seed)
    model = build_model("transcamp", backbone="none", feature_dim=C, hidden_dim=32, heads=4, anchor="retrieval",
                        anchor_ray_weights=weights, correction_scale=0.0, **TRIANGULATED).eval()
    g = torch.Generator().manual_seed(seed + 100)
    q = torch.nn.functional.normalize(torch.randn(12, 4, generator=g), dim=-1)
    model.set_anchors(torch.randn(12, C, generator=g), q, torch.randn(12, 3, generator=g) * 3.0)
    return model


def feed(model, sizes=(4, 2), N=None, seed=8, noise=0.02):
    """A batch whose anchors' directions point at a true centre per node, with noise (one ray in four wrong)."""
    batch = random_batch(sizes=sizes, N=N, seed=seed)
    B, N = batch["node_mask"].shape
    g = torch.Generator().manual_seed(seed)
    idx = torch.stack([torch.randperm(12, generator=g)[:K] for _ in range(B * N)]).reshape(B, N, K)
    truth = torch.randn(B, N, 3, generator=g)
    pose = model.anchor_pose[idx]
    world = truth.unsqueeze(-2) - pose[..., 4:]
    world = world + noise * world.norm(dim=-1, keepdim=True) * torch.randn(world.shape, generator=g)
    world[..., -1, :] = torch.randn(B, N, 3, generator=g)   # a wrong ray
    from transcamp.model.network import _quat_conj, _quat_rotate
    direction = torch.nn.functional.normalize(_quat_rotate(_quat_conj(pose[..., :4]), world), dim=-1)
    geom = torch.cat((torch.tensor([1.0, 0, 0, 0]).expand(B, N, K, 4), direction,
                      0.5 + 0.5 * torch.rand(B, N, K, 1, generator=g)), -1)
    return dict(batch, anchor_index=idx, anchor_geom=geom, t_gt=truth, q_gt=pose[..., 0, :4]), truth


def test_weights_start_at_one_so_the_start_is_the_fixed_meeting_point():
    """At initialisation every ray weighs 1: the same poses as the fixed weights, in training and in prediction,
    and the same centre as the numpy intersection of the rays."""
    model, fixed = weighted(), weighted("fixed")
    fixed.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("ray_head.")})
    batch, _ = feed(model)
    for mode in (False, True):
        model.train(mode)
        fixed.train(mode)
        torch.manual_seed(1)
        out = model(batch)
        torch.manual_seed(1)
        ref = fixed(batch)
        assert torch.allclose(out["t"], ref["t"], atol=1e-5) and torch.allclose(out["q"], ref["q"], atol=1e-6)
    model.eval()
    origins, rays, valid = model._rays(batch["anchor_index"], batch["anchor_geom"])
    b, n = 0, 1
    point = intersect_rays(origins[b, n].numpy(), rays[b, n].numpy(), valid[b, n].numpy(), model.ray_sigma)[0]
    out = model(batch)
    assert np.allclose(out["t"][b, n].detach().numpy(), point, atol=1e-4)


def test_ray_inputs_shapes_masks_and_gradients():
    """``[B,N,k,RAY_INPUTS]`` inputs, zero for invalid rays; the loss reaches the ray head through the solve,
    with ``start_t`` in training only, supervised in ``abs_trans``."""
    model = weighted()
    batch, _ = feed(model)
    batch["anchor_geom"][0, 0, 1, 7] = 0.0    # an unverified pair: its ray is not valid
    origins, rays, valid = model._rays(batch["anchor_index"], batch["anchor_geom"])
    point = model._triangulated(batch["anchor_index"], batch["anchor_geom"])[0]
    idx, geom = batch["anchor_index"], batch["anchor_geom"]
    inputs = ray_inputs(batch["features"], model.anchor_feat[idx], geom[..., 7], origins, rays, valid, point,
                        model.ray_sigma)
    B, N = batch["node_mask"].shape
    assert inputs.shape == (B, N, K, RAY_INPUTS) and torch.isfinite(inputs).all()
    assert (inputs[0, 0, 1] == 0).all() and inputs[0, 0, 0, 0] == 1
    assert "start_t" not in model(batch)
    model.train()
    torch.nn.init.normal_(model.ray_head.mlp[2].weight, std=0.5)
    out = model(batch)
    assert out["start_t"].shape == (B, N, 3) and (out["start_t"][~batch["node_mask"]] == 0).all()
    total, terms = GraphLoss()(out, batch)
    without = GraphLoss()({k: v for k, v in out.items() if k != "start_t"}, batch)[1]
    assert terms["abs_trans"] > without["abs_trans"]
    total.backward()
    assert model.ray_head.mlp[0].weight.grad.abs().sum() > 0 and model.ray_head.node.weight.grad.abs().sum() > 0


def test_padded_nodes_do_not_change_real_nodes():
    model = weighted()
    torch.nn.init.normal_(model.ray_head.mlp[2].weight, std=0.5)
    small, _ = feed(model, N=4)
    large = dict(small)
    B = small["node_mask"].shape[0]
    pad = 3
    for key, fill in (("features", 50.0), ("anchor_index", 0), ("anchor_geom", 0.3), ("node_mask", False),
                      ("order", 0), ("t_gt", 0.0), ("q_gt", 0.0)):
        v = small[key]
        extra = torch.full((B, pad, *v.shape[2:]), fill, dtype=v.dtype)
        large[key] = torch.cat((v, extra), 1)
    for key in ("adj", "edge_mask", "rel_init", "corr", "corr_mask"):
        if key in small:
            v = small[key]
            grown = torch.zeros((B, 4 + pad, 4 + pad, *v.shape[3:]), dtype=v.dtype)
            grown[:, :4, :4] = v
            large[key] = grown
    a, b = model(small), model(large)
    real = small["node_mask"]
    assert torch.allclose(a["t"][real], b["t"][:, :4][real], atol=1e-5)


def test_learned_weights_can_drop_the_wrong_ray():
    """Trained on its own batch for a few steps, the weighted start moves closer to the truth than the fixed
    robust meeting point (the fourth ray is wrong, the rays' inputs say so)."""
    model = weighted()
    batch, truth = feed(model, noise=0.05)
    real = batch["node_mask"]
    before = (model(batch)["t"] - truth)[real].norm(dim=-1).mean()
    opt = torch.optim.Adam(model.ray_head.parameters(), lr=3e-2)
    model.train()
    for _ in range(60):
        opt.zero_grad()
        out = model(batch)
        (out["start_t"] - truth)[real].norm(dim=-1).mean().backward()
        opt.step()
    model.eval()
    after = (model(batch)["t"] - truth)[real].norm(dim=-1).mean()
    assert after < 0.8 * before


@pytest.mark.filterwarnings("ignore::FutureWarning")
def test_ray_weighted_model_scripts():
    model = weighted()
    torch.nn.init.normal_(model.ray_head.mlp[2].weight, std=0.5)
    batch, _ = feed(model)
    out = model(batch)
    scripted = torch.jit.script(model)(batch)
    assert torch.allclose(scripted["t"], out["t"], atol=1e-6)


def test_the_option_is_checked():
    with pytest.raises(TransCampError, match="anchor_ray_weights must be one of fixed, learned"):
        ModelConfig(anchor="retrieval", anchor_ray_weights="yes")
    with pytest.raises(TransCampError, match="anchor_ray_weights: learned weighs the rays"):
        ModelConfig(backbone="none", feature_dim=8, anchor="retrieval", anchor_geometry=True,
                    anchor_ray_weights="learned")
    with pytest.raises(TransCampError, match="anchor_ray_weights"):
        load_config("synth", ["model.anchor_ray_weights=open"])
    assert ModelConfig().anchor_ray_weights == "fixed"


def test_start_distributions_script(tmp_path_factory, synth_scene, tmp_path, capsys):
    """scripts/start_distributions.py: the training frames' starts as training draws their anchors, beside the
    predicted frames' (one row each), and a plot; a run without triangulation is one line and exit 2."""
    import runpy
    from pathlib import Path

    from helpers import tiny_run

    from transcamp.evaluate import evaluate_run

    script = Path(__file__).resolve().parents[2] / "scripts" / "start_distributions.py"
    main = runpy.run_path(str(script), run_name="start_distributions")["main"]
    run = tiny_run(tmp_path_factory, synth_scene, "transcamp", "model.anchor=retrieval", "model.anchor_geometry=true",
                   "model.anchor_triangulate=3", "train.anchor_exclude=1", "model.anchor_ray_sigma_deg=1.0",
                   label="triangulated")
    evaluate_run(run, out_dir=run / "eval-test", device="cpu", graph_plot=False, progress=False, force=True,
                 correction={"scale": 0.0})
    assert main([str(run), "--out", str(tmp_path / "d.png")]) == 0
    lines = capsys.readouterr().out.splitlines()
    rows = [line.split() for line in lines if " training " in line or " predicted " in line]
    assert [r[1] for r in rows] == ["training", "predicted"] and int(rows[0][2]) > int(rows[1][2]) > 0
    assert all(float(v) >= 0 for r in rows for v in r[3:]) and (tmp_path / "d.png").stat().st_size > 0
    assert main([str(tiny_run(tmp_path_factory, synth_scene, "posenet"))]) == 2
    err = capsys.readouterr().err.strip()
    assert "not a triangulating anchored run" in err and len(err.splitlines()) == 1
