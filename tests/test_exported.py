"""`transcamp localize` from a run's cached ONNX export: same poses as PyTorch, no torch imported."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import copy_test_images, tiny_run

from transcamp import exported
from transcamp.config import load_config
from transcamp.localize import localize
from transcamp.posefile import read_poses

pytest.importorskip("onnxruntime")


@pytest.fixture(scope="module")
def query_folder(tmp_path_factory, synth_scene) -> Path:
    return copy_test_images(tmp_path_factory.mktemp("exported-query"), synth_scene, 8)


def test_why_not_names_each_reason(monkeypatch):
    cfg = load_config("synth", ["data.root=/x", "model.anchor=none"])
    assert exported.why_not(cfg, "cpu") is None
    changed = [("model", "variant", "retrieval", "retrieval"), ("backbone", "freeze", "partial", "fine-tuned"),
               ("backbone", "runtime", "torch", "runtime is torch"),
               ("backbone", "weights", "random", "random weights")]
    for section, key, value, reason in changed:
        other = {**cfg, section: {**cfg[section], key: value}}
        assert reason in exported.why_not(other, "cpu")
    assert "PyTorch off the CPU" in exported.why_not(cfg, "cuda")
    assert exported.why_not(cfg, "cpu", refine=True) == "--refine"
    assert "correction" in exported.why_not(cfg, "cpu", correction={"scale": 0.5, "threshold": None})
    assert exported.why_not(cfg, "cpu", correction={"scale": None, "threshold": None}) is None
    monkeypatch.setenv("TRANSCAMP_RUNTIME", "torch")
    assert "runtime is torch" in exported.why_not(cfg, "cpu")
    monkeypatch.delenv("TRANSCAMP_RUNTIME")
    monkeypatch.setattr(exported, "installed", lambda runtime: False)
    assert exported.why_not(cfg, "cpu") == "onnxruntime is not installed"


def test_export_key_follows_the_run_files(run_dir, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    assert exported.network_path(copy) == exported.network_path(run_dir)
    with open(copy / "normalizer.json", "a", encoding="utf-8") as fh:
        fh.write("\n")
    assert exported.network_path(copy) != exported.network_path(run_dir)


@pytest.mark.parametrize("variant", ["transcamp", "posenet"])
def test_first_localize_exports_and_every_localize_gives_pytorch_s_poses(variant, tmp_path_factory, synth_scene,
                                                                         query_folder, tmp_path, monkeypatch, capsys):
    run_dir = tiny_run(tmp_path_factory, synth_scene, variant)
    path = exported.network_path(run_dir)
    path.unlink(missing_ok=True)
    monkeypatch.setenv("TRANSCAMP_RUNTIME", "torch")  # everything in PyTorch: the reference
    ref = localize(run_dir, query_folder, tmp_path / "torch.txt", sequential=True, device="cpu", progress=False)
    assert not path.exists()
    monkeypatch.delenv("TRANSCAMP_RUNTIME")
    first = localize(run_dir, query_folder, tmp_path / "first.txt", sequential=True, device="cpu", progress=False)
    assert path.is_file() and "exported the network" in capsys.readouterr().err
    assert exported.load_exported_run(run_dir, "cpu") is not None
    again = localize(run_dir, query_folder, tmp_path / "again.txt", sequential=True, device="cpu", progress=False)
    assert np.array_equal(first.q, again.q) and np.array_equal(first.t, again.t)
    scale = float(np.abs(ref.t).max())
    np.testing.assert_allclose(again.t, ref.t, atol=1e-4 * max(scale, 1.0))
    np.testing.assert_allclose(again.q, ref.q, atol=1e-4)
    assert read_poses(tmp_path / "again.txt").names == read_poses(tmp_path / "torch.txt").names
    assert np.array_equal(again.no_edge, ref.no_edge)


def test_a_damaged_export_is_written_again(run_dir, query_folder, tmp_path):
    path = exported.network_path(run_dir)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"not onnx")
    assert exported.load_exported_run(run_dir, "cpu") is None
    localize(run_dir, query_folder, tmp_path / "p.txt", sequential=True, device="cpu", progress=False)
    assert exported.load_exported_run(run_dir, "cpu") is not None


def test_the_command_never_imports_torch_once_exported(run_dir, query_folder, tmp_path):
    """A fresh process: the first localize exports (torch loaded), the second one loads no torch."""
    exported.network_path(run_dir).unlink(missing_ok=True)
    code = ("import sys; from transcamp import cli; rc = cli.main(sys.argv[1:]); "
            "print('torch loaded:', type(sys.modules.get('torch')).__name__ == 'module')")
    args = ["localize", "--checkpoint", str(run_dir), "--images", str(query_folder), "--sequential", "--quiet",
            "--device", "cpu"]
    outs = []
    for k in range(2):
        res = subprocess.run([sys.executable, "-c", code, *args, "--out", str(tmp_path / f"{k}.txt")],
                             capture_output=True, text=True, check=True)
        outs.append(res.stdout)
    assert "torch loaded: True" in outs[0] and "torch loaded: False" in outs[1]
    a, b = read_poses(tmp_path / "0.txt"), read_poses(tmp_path / "1.txt")
    assert np.array_equal(a.q, b.q) and np.array_equal(a.t, b.t)


def test_an_anchored_run_matches_its_anchors_from_the_exported_bank(tmp_path_factory, synth_scene, query_folder,
                                                                     tmp_path, monkeypatch):
    """A network that matches its anchors: the bank is written beside the export, retrieval in
    numpy picks PyTorch's anchors, and the poses are PyTorch's."""
    import torch

    from transcamp.runs import load_run

    run_dir = tiny_run(tmp_path_factory, synth_scene, "transcamp", "model.anchor=retrieval",
                       "model.anchor_geometry=true", "model.anchor_votes=3", "train.anchor_exclude=1",
                       label="exported-anchors")
    monkeypatch.setenv("TRANSCAMP_RUNTIME", "torch")
    ref = localize(run_dir, query_folder, tmp_path / "torch.txt", sequential=True, device="cpu", progress=False)
    monkeypatch.delenv("TRANSCAMP_RUNTIME")
    got = localize(run_dir, query_folder, tmp_path / "onnx.txt", sequential=True, device="cpu", progress=False)
    path = exported.network_path(run_dir)
    assert exported.bank_path(path).is_file()
    run, net = exported.load_exported_run(run_dir, "cpu"), load_run(run_dir).model
    assert run.model.anchor_geometry and run.model.anchors_per_node() == net.anchors_per_node() == 3
    x = torch.randn(6, net.anchor_feat.shape[1], generator=torch.Generator().manual_seed(0))
    np.testing.assert_array_equal(run.model.nearest_anchors(x.numpy(), 3), net.nearest_anchors(x, 3).numpy())
    np.testing.assert_allclose(got.t, ref.t, atol=1e-4 * max(float(np.abs(ref.t).max()), 1.0))
    np.testing.assert_allclose(got.q, ref.q, atol=1e-4)
    exported.bank_path(path).unlink()  # an export without its bank is made again
    assert exported.load_exported_run(run_dir, "cpu") is None


def test_window_of_one_and_a_device_not_surely_the_cpu(run_dir, query_folder, tmp_path, monkeypatch, capsys):
    """Windows of one frame (graphs of isolated nodes, one correspondence slot) run in the export,
    and where ``--device auto`` cannot be told to be the CPU without torch, a cached export is still
    used once torch has resolved it (not written again)."""
    import transcamp.export

    monkeypatch.setenv("TRANSCAMP_RUNTIME", "torch")
    ref = localize(run_dir, query_folder, tmp_path / "torch.txt", sequential=True, window=1, device="cpu",
                   progress=False)
    monkeypatch.delenv("TRANSCAMP_RUNTIME")
    got = localize(run_dir, query_folder, tmp_path / "onnx.txt", sequential=True, window=1, device="cpu",
                   progress=False)
    np.testing.assert_allclose(got.t, ref.t, atol=1e-4 * max(float(np.abs(ref.t).max()), 1.0))
    assert exported.network_path(run_dir).is_file()
    capsys.readouterr()
    def cache_network(*args, **kwargs):
        pytest.fail("exported again")

    monkeypatch.setattr(exported, "surely_cpu", lambda device: device == "cpu")
    monkeypatch.setattr(transcamp.export, "cache_network", cache_network)
    again = localize(run_dir, query_folder, tmp_path / "auto.txt", sequential=True, window=1, device="auto",
                     progress=False)
    err = capsys.readouterr().err
    assert np.array_equal(again.t, got.t) and "exported" not in err and "warning" not in err


def test_a_failed_export_warns_and_keeps_pytorch(run_dir, query_folder, tmp_path, monkeypatch, capsys):
    import transcamp.export

    exported.network_path(run_dir).unlink(missing_ok=True)

    def cache_network(*args, **kwargs):
        raise RuntimeError("no kernel for this op")

    monkeypatch.setattr(transcamp.export, "cache_network", cache_network)
    result = localize(run_dir, query_folder, tmp_path / "p.txt", sequential=True, device="cpu", progress=False)
    assert np.isfinite(result.t).all() and not exported.network_path(run_dir).exists()
    assert "stays in PyTorch: RuntimeError: no kernel for this op" in capsys.readouterr().err


def test_an_export_is_not_cached_under_a_key_its_run_no_longer_has(run_dir, tmp_path):
    from transcamp.errors import TransCampError
    from transcamp.export import cache_network
    from transcamp.runs import load_run

    stale = exported.networks_dir() / "stale-key.onnx"
    with pytest.raises(TransCampError, match="changed while it was exported"):
        cache_network(load_run(run_dir), stale)
    assert not stale.exists() and not list(stale.parent.glob("stale-key*"))
