"""The one localizer: engine decided once, the same poses for localize, eval and images in memory."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import copy_test_images, tiny_run

from transcamp import localizer as localizer_module
from transcamp.batch import window_batch
from transcamp.cliargs import RefineRequest
from transcamp.embeddings import embed
from transcamp.errors import TransCampError
from transcamp.evaluate import evaluate_run
from transcamp.exported import read_exported_run
from transcamp.graph.prepare import prepare_graph_cache
from transcamp.io import read_rgb
from transcamp.localize import localize
from transcamp.localizer import Localizer, query_frames
from transcamp.predict import TorchEngine, plan_windows
from transcamp.runs import load_run

ANCHORED = ("model.anchor=retrieval", "model.anchor_geometry=true", "model.anchor_triangulate=3",
            "model.anchor_frame=camera", "train.anchor_exclude=1")


@pytest.fixture(scope="module")
def query_folder(tmp_path_factory, synth_scene) -> Path:
    """Six test-walk images and a blank one that matches nothing."""
    folder = copy_test_images(tmp_path_factory.mktemp("localizer-query"), synth_scene, 6)
    cv2.imwrite(str(folder / "zz-blank.png"), np.full((256, 341, 3), 128, np.uint8))
    return folder


def test_the_engine_is_decided_once(run_dir, query_folder, tmp_path, monkeypatch):
    """``exported.why_not`` is asked once per localize (it was asked 3-4 times), never by eval,
    which predicts in PyTorch."""
    calls = []
    real = localizer_module.why_not

    def counted(*args, **kwargs):
        calls.append(args)
        return real(*args, **kwargs)

    monkeypatch.setattr(localizer_module, "why_not", counted)
    result = localize(run_dir, query_folder, tmp_path / "p.txt", sequential=True, device="cpu", progress=False)
    assert len(calls) == 1 and result.engine == "onnxruntime"
    assert "engine onnxruntime)" in (tmp_path / "p.txt").read_text().splitlines()[0]
    evaluate_run(run_dir, out_dir=tmp_path / "eval", device="cpu", graph_plot=False, progress=False)
    assert len(calls) == 1


@pytest.mark.parametrize("label", ["transcamp", "anchor-geometry"])
def test_localize_and_eval_give_the_same_poses(label, tmp_path_factory, synth_scene, tmp_path):
    """Localize of the test walk's images in PyTorch gives eval's poses exactly, a run that
    matches its anchors included (the same windows, graphs, features and anchors)."""
    run_dir = tiny_run(tmp_path_factory, synth_scene, "transcamp", *(ANCHORED if label != "transcamp" else ()),
                       label=label)
    ev = evaluate_run(run_dir, out_dir=tmp_path / "eval", device="cpu", graph_plot=False, progress=False)
    loc = localize(run_dir, synth_scene, tmp_path / "loc.txt", sequential=True, pattern="seq-03/*.color.png",
                   device="cpu", intrinsics=synth_scene / "intrinsics.txt", progress=False, engine="torch")
    assert loc.names == ev.names and loc.engine == "pytorch"
    np.testing.assert_allclose(loc.t, ev.t, rtol=0, atol=1e-9)
    np.testing.assert_allclose(loc.q, ev.q, rtol=0, atol=1e-9)


@pytest.mark.parametrize("sequential", [True, False])
def test_images_in_memory_are_localized_as_their_png_files(run_dir, query_folder, tmp_path, sequential):
    """``localize_images`` of the RGB arrays gives the poses and no-edge flags ``localize`` gives
    for the files, with per-frame inliers (none for the blank image), windows and stage timings."""
    ref = localize(run_dir, query_folder, tmp_path / "p.txt", sequential=sequential, device="cpu", progress=False)
    loc = Localizer.from_run(run_dir, device="cpu")
    images = [(p.name, read_rgb(p)) for p in sorted(query_folder.iterdir())]
    got = loc.localize_images(images, sequential=sequential)
    assert got.names == ref.names and got.engine == "onnxruntime"
    np.testing.assert_allclose(got.t, ref.t, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.q, ref.q, rtol=0, atol=1e-9)
    assert got.no_edge.tolist() == ref.no_edge.tolist() == [False] * 6 + [True]
    assert (got.inliers[:6] > 0).all() and got.inliers[6] == 0 and got.paths == [None] * 7
    assert all(name in window for name, window in zip(got.names, got.windows))
    assert len(got.windows[0]) == 4 and {"embeddings", "graph", "network", "total"} <= set(got.timings)
    with pytest.raises(TransCampError, match="expected RGB uint8"):
        loc.localize_images([("a.png", np.zeros((8, 8), np.uint8))])
    with pytest.raises(TransCampError, match="not unique"):
        loc.localize_images([images[0], images[0]])


def test_a_refined_localization_names_each_path(run_dir, query_folder):
    """With a refinement and no intrinsics, the training views' camera: each frame says its path,
    and a refined frame's inliers are its PnP's."""
    loc = Localizer.from_run(run_dir, device="cpu", refine=RefineRequest())
    assert loc.engine.name == "pytorch"  # (--refine predicts in PyTorch: exported.why_not)
    got = loc.localize_images([(p.name, read_rgb(p)) for p in sorted(query_folder.iterdir())[:3]])
    assert all(p is not None for p in got.paths) and got.paths.count("prior") < 3
    assert all(n > 0 for n, p in zip(got.inliers, got.paths) if p != "prior")


def test_both_engines_answer_the_same_window_batch(run_dir, query_folder, tmp_path):
    """PyTorch and ONNX Runtime behind one protocol: the same ``WindowBatch`` -> the same poses
    (the export folds the normaliser in: world units; PyTorch's are normalised), and the
    localizer's are the engine's."""
    localize(run_dir, query_folder, tmp_path / "p.txt", sequential=True, device="cpu", progress=False)  # (exports)
    run = load_run(run_dir)
    onnx = read_exported_run(run_dir, run.config).model
    frames = query_frames(sorted(query_folder.iterdir())[:4], query_folder, True)
    emb = embed(frames, tmp_path, run.config["backbone"], "cpu", progress=False, as_numpy=True)[0]
    graph = prepare_graph_cache(frames, tmp_path, run.config["graph"], progress=False, summary=False)
    plan = plan_windows(frames, 4)
    batch = window_batch(frames, plan.windows, graph, [emb[w] for w in plan.windows])
    a, b = TorchEngine(run.model).predict(batch), onnx.predict(batch)
    assert not a.world and b.world and a.q.shape == b.q.shape == (1, 4, 4)
    world = run.normalizer.denormalize(a.t.astype(np.float64))
    np.testing.assert_allclose(a.q, b.q, atol=1e-4)
    np.testing.assert_allclose(world, b.t, atol=1e-4)
    np.testing.assert_allclose(Localizer(run).predict(frames, tmp_path).t, world[0], rtol=0, atol=1e-9)


def test_engine_choices_are_checked(run_dir):
    with pytest.raises(TransCampError, match="--engine 'gpu': choose auto, torch, onnx"):
        Localizer.from_run(run_dir, engine="gpu")
    with pytest.raises(TransCampError, match="--engine onnx: .*--refine"):
        Localizer.from_run(run_dir, engine="onnx", device="cpu", refine=RefineRequest())
    assert Localizer.from_run(run_dir, engine="torch", device="cpu").engine.name == "pytorch"
    assert RefineRequest.of(True) == RefineRequest() and RefineRequest.of(False) is None
    assert RefineRequest.of(RefineRequest({"views": 3})).settings == {"views": 3}
