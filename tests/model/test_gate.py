"""The learned correction gate (model.correction_gate: learned): start ⊕ g·Δ with g in [0, 1] per node."""

from __future__ import annotations

import csv
import runpy
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import assert_localize_matches_eval, random_batch, tiny_run

from transcamp.config import load_config
from transcamp.errors import TransCampError
from transcamp.model import ModelConfig, build_model

C = 24
TRIANGULATED = {"anchor_frame": "camera", "anchor_geometry": True, "anchor_triangulate": 3, "anchor_votes": 2}
RUN_OVERRIDES = ("model.anchor=retrieval", "model.anchor_geometry=true", "model.anchor_triangulate=3",
                 "model.anchor_frame=camera", "train.anchor_exclude=1", "model.correction_gate=learned",
                 "model.correction_scale=1")   # (synth.yaml predicts with the start alone: scale 0)


def gated(gate: str = "learned", seed: int = 0, **kw):
    torch.manual_seed(seed)
    model = build_model("transcamp", backbone="none", feature_dim=C, hidden_dim=32, heads=4, anchor="retrieval",
                        correction_gate=gate, **{**TRIANGULATED, **kw}).eval()
    g = torch.Generator().manual_seed(seed + 100)
    q = torch.nn.functional.normalize(torch.randn(12, 4, generator=g), dim=-1)
    model.set_anchors(torch.randn(12, C, generator=g), q, torch.randn(12, 3, generator=g))
    torch.nn.init.normal_(model.abs_head.mlp[2].weight, std=0.3)   # a correction large enough to see
    return model


def feed(sizes=(4, 2), N=None, seed=8):
    batch = random_batch(sizes=sizes, N=N, seed=seed)
    B, N = batch["node_mask"].shape
    g = torch.Generator().manual_seed(seed)
    idx = torch.randint(0, 12, (B, N, 3), generator=g)
    direction = torch.nn.functional.normalize(torch.randn(B, N, 3, 3, generator=g), dim=-1)
    geom = torch.cat((torch.tensor([1.0, 0, 0, 0]).expand(B, N, 3, 4), direction,
                      torch.rand(B, N, 3, 1, generator=g)), -1)
    return dict(batch, anchor_index=idx, anchor_geom=geom)


def set_gate(model, value: float) -> None:
    """Force every node's gate to ``value`` 0 or 1 (the head's last layer: zero weights, a saturating bias)."""
    torch.nn.init.zeros_(model.gate_head.mlp[2].weight)
    torch.nn.init.constant_(model.gate_head.mlp[2].bias, 1e4 if value else -1e4)


def test_gate_shapes_range_masks_and_gradients():
    """``gate [B,N]`` in [0, 1], zero on padded nodes; the loss reaches the gate head and the correction head."""
    model = gated()
    torch.nn.init.normal_(model.gate_head.mlp[2].weight, std=1.0)
    batch = feed()
    out = model(batch)
    gate = out["gate"]
    assert gate.shape == batch["node_mask"].shape
    real = batch["node_mask"]
    assert ((gate[real] > 0) & (gate[real] < 1)).all() and (gate[~real] == 0).all()
    assert gate[real].std() > 0   # per node, not one constant
    model.train()
    model.zero_grad()
    out = model(batch)
    out["t"][real].abs().sum().backward()
    assert model.gate_head.mlp[0].weight.grad.abs().sum() > 0
    assert model.abs_head.mlp[2].weight.grad.abs().sum() > 0
    assert "gate" not in gated("none")(batch)   # without the gate: the outputs of before


def test_closed_gate_is_the_start_and_open_gate_the_full_correction():
    """g = 0 gives exactly the anchors' start (as the head at zero does), in training too; g = 1 the
    ungated network with the same weights; ``correction_scale`` still shrinks the gated correction."""
    model, plain = gated(), gated("none")
    plain.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("gate_head.")})
    batch = feed()
    start = gated("none")
    start.load_state_dict(plain.state_dict())
    torch.nn.init.zeros_(start.abs_head.mlp[2].weight)
    torch.nn.init.zeros_(start.abs_head.mlp[2].bias)
    set_gate(model, 0.0)
    for mode in (False, True):
        model.train(mode)
        start.train(mode)
        ref = start(batch)
        out = model(batch)
        assert torch.equal(out["q"], ref["q"]) and torch.equal(out["t"], ref["t"])
    model.eval()
    set_gate(model, 1.0)
    out, full = model(batch), plain(batch)
    assert torch.equal(out["q"], full["q"]) and torch.equal(out["t"], full["t"])
    assert not torch.allclose(out["t"], ref["t"], atol=1e-3)
    model.correction_scale = plain.correction_scale = 0.5
    assert torch.allclose(model(batch)["t"], plain(batch)["t"], atol=1e-6)


def test_gate_of_a_regressed_centre_gates_the_rotation_only():
    """``anchor_translation: regressed``: g = 0 keeps the start's rotation and the regressed centre."""
    kw = {"anchor_geometry": True, "anchor_triangulate": 0, "anchor_translation": "regressed", "anchor_votes": 1}
    model, plain = gated(**kw), gated("none", **kw)
    plain.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("gate_head.")})
    set_gate(model, 0.0)
    plain.correction_scale = 0.0
    batch = feed()
    out, ref = model(batch), plain(batch)
    assert torch.equal(out["q"], ref["q"]) and torch.equal(out["t"], ref["t"])


def test_padded_nodes_do_not_change_real_nodes_or_their_gates():
    """More padding, and other features on padded nodes, leave the real nodes' gates and poses alone."""
    model = gated()
    torch.nn.init.normal_(model.gate_head.mlp[2].weight, std=1.0)
    small, large = feed(N=4), feed(N=7)
    for key in ("features", "anchor_index", "anchor_geom"):
        large[key][:, :4] = small[key]
    for key in ("adj", "edge_mask", "rel_init"):
        large[key][:, :4, :4] = small[key]
    large["features"][:, 4:] = 50.0
    for key in ("corr", "corr_mask"):
        if key in large:
            large[key][:, :4, :4] = small[key]
    for key in ("node_mask", "order"):
        large[key][:, :4] = small[key]
    a, b = model(small), model(large)
    real = small["node_mask"]
    assert torch.allclose(a["gate"][real], b["gate"][:, :4][real], atol=1e-6)
    assert torch.allclose(a["t"][real], b["t"][:, :4][real], atol=1e-5)
    assert (b["gate"][:, 4:] == 0).all()


@pytest.mark.filterwarnings("ignore::FutureWarning")
def test_gated_model_scripts():
    model = gated()
    torch.nn.init.normal_(model.gate_head.mlp[2].weight, std=1.0)
    batch = feed()
    out = model(batch)
    scripted = torch.jit.script(model)(batch)
    assert torch.allclose(scripted["gate"], out["gate"]) and torch.allclose(scripted["t"], out["t"], atol=1e-6)


def test_the_gate_key_is_checked():
    with pytest.raises(TransCampError, match="correction_gate must be one of none, learned"):
        ModelConfig(anchor="retrieval", correction_gate="yes")
    with pytest.raises(TransCampError, match="correction_gate needs model.anchor"):
        ModelConfig(correction_gate="learned")
    with pytest.raises(TransCampError, match="correction_gate"):
        load_config("synth", ["model.correction_gate=open"])
    assert ModelConfig().correction_gate == "none"


@pytest.mark.filterwarnings("ignore::FutureWarning")
def test_gated_run_trains_evaluates_and_localizes(tmp_path_factory, synth_scene, tmp_path, capsys):
    """A tiny gated run records each frame's gate in per_frame.csv, localizes with eval's poses, and the
    calibration script plots it."""
    run_dir = tiny_run(tmp_path_factory, synth_scene, "transcamp", *RUN_OVERRIDES, label="gated")
    assert_localize_matches_eval(run_dir, synth_scene, tmp_path)
    with open(tmp_path / "eval" / "per_frame.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    gates = np.array([float(r["gate"]) for r in rows])
    assert len(rows) > 0 and ((gates >= 0) & (gates <= 1)).all()
    script = Path(__file__).resolve().parents[2] / "scripts" / "gate_calibration.py"
    main = runpy.run_path(str(script), run_name="gate_calibration")["main"]
    png = tmp_path / "calibration.png"
    main([str(run_dir), "--out", str(png)])
    assert png.read_bytes()[:4] == b"\x89PNG" and "mean gate on the worst fifth" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main([str(tiny_run(tmp_path_factory, synth_scene, "transcamp", "model.anchor=retrieval",
                           "model.anchor_geometry=true", "model.anchor_triangulate=3", "model.anchor_frame=camera",
                           "train.anchor_exclude=1", label="anchor-geometry")), "--out", str(png)])
