"""`transcamp export`: TorchScript and ONNX give the PyTorch model's poses (atol 1e-4)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import tiny_run
from test_outputs import NO_SPACE, full_disk  # noqa: F401 - the fixture, for request.getfixturevalue

from transcamp import cli
from transcamp.export import (
    ATOL,
    build_exportable,
    example_inputs,
    export_run,
    feed,
    input_names,
    load_exported,
    reference_outputs,
)
from transcamp.localizer import Localizer
from transcamp.runs import load_run


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, synth_scene) -> Path:
    return tiny_run(tmp_path_factory, synth_scene)


def _real_batch(run_dir: Path):
    """The first test window of the run, as predict_frames builds it, with its world-unit poses."""
    from transcamp.batch import make_batch
    from transcamp.data import embed
    from transcamp.evaluate import load_run_dataset

    run = load_run(run_dir)
    ds, norm = load_run_dataset(run)
    frames = ds.split("test")
    pred = Localizer(run).predict(frames)
    q, t, extras = pred.q, pred.t, pred.extras
    windows = extras["windows"][:2]
    emb = embed(frames, run.cache_dir(), run.config["backbone"], "cpu", progress=False)[0]
    graph = run.graph_cache(frames, progress=False)
    batch = make_batch(frames, windows, graph, [emb[w] for w in windows])
    idx = [i for w in windows for i in w]
    return batch, q[idx], t[idx], windows


@pytest.mark.parametrize("fmt", ["torchscript", "onnx"])
def test_export_matches_pytorch(run_dir, tmp_path, fmt, capsys):
    out = tmp_path / f"model.{'pt' if fmt == 'torchscript' else 'onnx'}"
    assert cli.main(["export", "--run", str(run_dir), "--format", fmt, "--out", str(out)]) == 0
    assert "max |diff|" in capsys.readouterr().out
    fn = load_exported(out)

    batch, q_ref, t_ref, windows = _real_batch(run_dir)
    names = input_names(True, False)
    inputs = [batch[n] for n in names]
    q, t, att = fn(*inputs)
    sel = [(b, k) for b, w in enumerate(windows) for k in range(len(w))]
    got_q = np.stack([q[b, k] for b, k in sel])
    got_t = np.stack([t[b, k] for b, k in sel])
    np.testing.assert_allclose(got_q, q_ref, atol=ATOL)
    np.testing.assert_allclose(got_t, t_ref, atol=ATOL)
    assert att.shape == batch["adj"].shape

    other = example_inputs(3, 6, load_run(run_dir).feature_dim, 32, seed=7)
    net = build_exportable(load_run(run_dir))
    ref = reference_outputs(net, other)
    for r, g in zip(ref[:2], fn(*feed(other, net))[:2]):
        np.testing.assert_allclose(g, r, atol=ATOL)


@pytest.mark.parametrize("geometry", [False, True])
def test_export_of_an_anchored_run(tmp_path_factory, synth_scene, tmp_path, capsys, geometry):
    """Anchors without geometry: the bank is inside and the exported network retrieves them itself
    (and regresses the centre, model.anchor_translation regressed). With geometry and triangulation
    (synth.yaml's default) the anchors and their geometry are two more inputs, and the file names
    the training frames the indices point to; its correction is shrunk (model.correction_scale
    0.5) and its rays meet robustly (anchor_ray_sigma_deg 1), and the export agrees with the model."""
    per_node = 3 if geometry else 2
    run = tiny_run(tmp_path_factory, synth_scene, "transcamp", "model.anchor=retrieval", "train.anchor_exclude=1",
                   "model.anchor_votes=2", f"model.anchor_geometry={str(geometry).lower()}",
                   f"model.anchor_triangulate={3 if geometry else 0}",
                   f"model.correction_scale={0.5 if geometry else 1.0}",
                   f"model.anchor_ray_sigma_deg={1.0 if geometry else 0.0}",
                   f"model.anchor_translation={'start' if geometry else 'regressed'}", label=f"anchored-{geometry}")
    out = tmp_path / "anchored.onnx"
    assert cli.main(["export", "--run", str(run), "--format", "onnx", "--out", str(out)]) == 0
    capsys.readouterr()
    fn = load_exported(out)
    loaded = load_run(run)
    assert loaded.model.correction_scale == (0.5 if geometry else 1.0)   # the shrunk correction is exported
    assert loaded.model.regressed_translation == (not geometry)
    net = build_exportable(loaded)
    other = example_inputs(2, 5, loaded.feature_dim, 32, seed=3, bank=int(loaded.model.anchor_feat.shape[0]),
                           bank_pose=loaded.model.anchor_pose,
                           per_node=per_node)
    names = input_names(net.uses_corr, False, net.uses_anchors)
    assert ("anchor_index" in names) == geometry and len(feed(other, net)) == len(names)
    ref = reference_outputs(net, other)
    for r, g in zip(ref[:2], fn(*feed(other, net))[:2]):
        np.testing.assert_allclose(g, r, atol=ATOL)
    if geometry:   # another geometry moves the poses: the input is read
        moved = list(other)
        moved[-1] = moved[-1].flip(-2)
        assert not np.allclose(fn(*feed(moved, net))[1], ref[1], atol=1e-3)
        import onnx

        meta = json.loads({p.key: p.value for p in onnx.load(str(out)).metadata_props}["transcamp"])
        anchors = meta["anchors"]
        assert anchors["per_node"] == per_node and len(anchors["training_frames"]) == anchors["bank"]


def _exported_head_matches(run, head, fmt: str, out: Path, change) -> None:
    """``run`` exported to ``out`` gives PyTorch's poses with ``head`` (a last layer of the run's network) as it
    is; after ``change(head)`` the network gives other poses (the head is read)."""
    from transcamp.export import export_loaded

    meta = export_loaded(run, fmt, out)
    assert meta["max_abs_diff"] <= ATOL
    net = build_exportable(run)
    inputs = example_inputs(2, 5, run.feature_dim, meta["corr_per_edge"], seed=3, bank=meta["anchors"]["bank"],
                            bank_pose=run.model.anchor_pose, per_node=meta["anchors"]["per_node"])
    ref = reference_outputs(net, inputs)
    fn = load_exported(out)
    for r, g in zip(ref[:2], fn(*feed(inputs, net))[:2]):
        np.testing.assert_allclose(g, r, atol=ATOL)
    change(head)
    assert not np.allclose(reference_outputs(build_exportable(run), inputs)[1], ref[1], atol=1e-4)


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_export_of_a_gated_run(tmp_path_factory, synth_scene, tmp_path, fmt):
    """model.correction_gate learned: the gate is inside the exported network, whose poses match
    PyTorch's with gates that differ per node; a closed gate (the start alone) exports other poses."""
    from model.test_gate import RUN_OVERRIDES

    run = load_run(tiny_run(tmp_path_factory, synth_scene, "transcamp", *RUN_OVERRIDES, label="gated"))
    head = run.model.gate_head.mlp[2]
    torch.nn.init.normal_(head.weight, generator=torch.Generator().manual_seed(0))   # gates away from 0.5

    def close(layer):
        torch.nn.init.zeros_(layer.weight)
        torch.nn.init.constant_(layer.bias, -1e4)

    _exported_head_matches(run, head, fmt, tmp_path / f"gated.{fmt}", close)


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_export_of_a_run_with_learned_ray_weights(tmp_path_factory, synth_scene, tmp_path, fmt):
    """model.anchor_ray_weights learned: the weights and the second meeting of the rays are inside the export,
    whose poses match PyTorch's with weights that differ per ray; other weights export other poses."""
    run = load_run(tiny_run(tmp_path_factory, synth_scene, "transcamp", "model.anchor=retrieval",
                            "train.anchor_exclude=1", "model.anchor_votes=2", "model.anchor_geometry=true",
                            "model.anchor_triangulate=3", "model.anchor_ray_sigma_deg=1.0",
                            "model.anchor_ray_weights=learned", label="ray-weights"))
    head = run.model.ray_head.mlp[2]
    torch.nn.init.normal_(head.weight, generator=torch.Generator().manual_seed(0))   # weights away from 1
    _exported_head_matches(run, head, fmt, tmp_path / f"rays.{fmt}", lambda layer: torch.nn.init.normal_(
        layer.weight, std=3.0, generator=torch.Generator().manual_seed(1)))


def test_export_metadata_and_posenet(tmp_path_factory, synth_scene, tmp_path):
    run = tiny_run(tmp_path_factory, synth_scene, "posenet")
    meta = export_run(run, "onnx", tmp_path / "posenet.onnx")
    assert meta["inputs"] == ["features", "node_mask", "adj", "edge_mask", "rel_init", "order"]
    assert meta["max_abs_diff"] <= ATOL
    import onnx

    stored = {p.key: p.value for p in onnx.load(str(tmp_path / "posenet.onnx")).metadata_props}
    assert json.loads(stored["transcamp"])["variant"] == "posenet"
    meta = export_run(run, "torchscript", tmp_path / "posenet.pt")
    extra = {"transcamp.json": ""}
    torch.jit.load(str(tmp_path / "posenet.pt"), _extra_files=extra)
    assert json.loads(extra["transcamp.json"])["inputs"] == meta["inputs"]


@pytest.mark.slow
@pytest.mark.parametrize("fmt", ["torchscript", "onnx"])
def test_export_with_backbone(run_dir, tmp_path, fmt):
    meta = export_run(run_dir, fmt, tmp_path / f"full.{fmt}", with_backbone=True, image_size=(96, 64))
    assert meta["inputs"][0] == "images" and meta["max_abs_diff"] <= ATOL


def test_export_errors(tmp_path, capsys):
    assert cli.main(["export", "--run", str(tmp_path), "--format", "onnx", "--out", str(tmp_path / "m.onnx")]) == 2
    assert "--run" in capsys.readouterr().err


def test_export_replaces_its_out_only_once_checked(run_dir, tmp_path, monkeypatch, capsys, request):
    import transcamp.export as export

    fill = request.getfixturevalue("full_disk")

    out = tmp_path / "m.onnx"
    assert cli.main(["export", "--run", str(run_dir), "--format", "onnx", "--out", str(out), "--no-verify"]) == 0
    good = out.read_bytes()
    monkeypatch.setattr(export, "verify", lambda *a, **k: 1.0)  # the export disagrees with PyTorch
    assert cli.main(["export", "--run", str(run_dir), "--format", "onnx", "--out", str(out)]) == 2
    assert "nothing written" in capsys.readouterr().err

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(export, "verify", interrupted)
    assert cli.main(["export", "--run", str(run_dir), "--format", "onnx", "--out", str(out)]) == 130
    fill("m.onnx")
    assert cli.main(["export", "--run", str(run_dir), "--format", "onnx", "--out", str(out), "--no-verify"]) == 2
    assert capsys.readouterr().err.strip().endswith(f"error: cannot write {out}: {NO_SPACE}")
    assert out.read_bytes() == good and sorted(p.name for p in tmp_path.iterdir()) == ["m.onnx"]


def test_a_retrieval_run_is_refused_in_one_line(tmp_path_factory, synth_scene, tmp_path, capsys):
    run = tiny_run(tmp_path_factory, synth_scene, "retrieval")
    assert cli.main(["export", "--run", str(run), "--format", "onnx", "--out", str(tmp_path / "r.onnx")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "variant retrieval has no network to export" in lines[0], lines
    assert not list(tmp_path.iterdir())
