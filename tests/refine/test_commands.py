"""`transcamp eval --refine`, `transcamp localize --refine` and `transcamp prepare --map` end to end."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
from helpers import tiny_overrides

import transcamp.graph.prepare as prep
from transcamp import cli
from transcamp.cliargs import RefineRequest, refine_request
from transcamp.config import load_config
from transcamp.errors import TransCampError
from transcamp.evaluate import evaluate_run
from transcamp.posefile import read_poses
from transcamp.refine import read_report
from transcamp.training.loop import train


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, synth_scene):
    """A retrieval run (a usable prior: the nearest training pose) with enough keypoints to refine."""
    base = tmp_path_factory.mktemp("refine-run")
    cfg = load_config("synth", tiny_overrides(synth_scene, base / "cache", "model.variant=retrieval",
                                              "graph.max_keypoints=384", "graph.long_side=240"))
    train(cfg, base / "run", progress=False)
    return base / "run"


def test_eval_refine_keeps_raw_and_refined_poses(run_dir, tmp_path):
    res = evaluate_run(run_dir, out_dir=tmp_path / "eval", device="cpu", graph_plot=False, progress=False,
                       refine=True)
    out = res.out_dir
    for name in ("predictions.txt", "predictions_raw.txt", "refine.csv", "metrics.json", "per_frame.csv"):
        assert (out / name).is_file(), name
    metrics = json.loads((out / "metrics.json").read_text())
    ref = metrics["refine"]
    assert ref["refined_share"] >= 0.95 and ref["frames"] == len(res.names)
    assert metrics["median_translation_error"] < 0.01 < ref["raw"]["median_translation_error"]
    raw = read_poses(out / "predictions_raw.txt")
    np.testing.assert_allclose(raw.t, res.t_raw, atol=1e-6)
    np.testing.assert_allclose(read_poses(out / "predictions.txt").t, res.t, atol=1e-6)
    rows = read_report(out / "refine.csv")
    assert [r["name"] for r in rows] == res.names
    prior = [i for i, r in enumerate(rows) if r["path"] == "prior"]
    np.testing.assert_allclose(res.t[prior], res.t_raw[prior], atol=0)  # rejected: the prior, unchanged
    header = (out / "per_frame.csv").read_text().splitlines()[0]
    assert header.endswith("raw_translation_error,raw_rotation_error_deg,refine_path,inliers,matches,inlier_ratio,"
                           "path,ok")


def test_eval_refine_set_overrides_the_runs_settings(run_dir, tmp_path):
    out = tmp_path / "eval-set"
    assert cli.main(["eval", "--run", str(run_dir), "--out", str(out), "--device", "cpu", "--no-graph-plot",
                     "--quiet", "--refine-set", "window=false", "--refine-set", "refine.views=3"]) == 0
    settings = json.loads((out / "metrics.json").read_text())["refine"]["settings"]
    assert settings["window"] is False and settings["views"] == 3
    assert {r["path"] for r in read_report(out / "refine.csv")} <= {"absolute", "prior"}
    bad = argparse.Namespace(refine=False, refine_set=["viewz=3"])
    with pytest.raises(TransCampError, match="--refine-set 'viewz=3': unknown refine setting"):
        refine_request(bad)
    assert refine_request(argparse.Namespace(refine=True, refine_set=[])) == RefineRequest({})
    assert refine_request(argparse.Namespace(refine=False, refine_set=[])) is None


def test_localize_refine(run_dir, synth_scene, tmp_path, capsys):
    out = tmp_path / "loc.txt"
    assert cli.main(["localize", "--checkpoint", str(run_dir), "--images", str(synth_scene), "--out", str(out),
                     "--sequential", "--glob", "seq-03/*.color.png", "--intrinsics",
                     str(synth_scene / "intrinsics.txt"), "--device", "cpu", "--quiet", "--refine"]) == 0
    assert "refine:" in capsys.readouterr().out
    table, raw = read_poses(out), read_poses(tmp_path / "loc_raw.txt")
    assert table.names == raw.names and len(table.names) == 24
    rows = read_report(tmp_path / "loc_refine.csv")
    assert sum(r["path"] != "prior" for r in rows) >= 22
    gt = {}
    for name in table.names:
        pose = np.loadtxt(synth_scene / name.replace(".color.png", ".pose.txt"))
        gt[name] = pose[:3, 3]
    err = np.array([np.linalg.norm(t - gt[n]) for n, t in zip(table.names, table.t)])
    raw_err = np.array([np.linalg.norm(t - gt[n]) for n, t in zip(raw.names, raw.t)])
    assert np.median(err) < 0.01 < np.median(raw_err)
    assert any(line.startswith("# refine:") for line in out.read_text().splitlines())


def test_prepare_map_reports_the_map(synth_scene, tmp_path, capsys):
    parser = argparse.ArgumentParser()
    prep.configure_parser(parser)
    args = parser.parse_args(["--format", "7scenes", "--root", str(synth_scene), "--cache", str(tmp_path),
                              "--max-keypoints", "256", "--long-side", "240", "--neighbours", "2", "--quiet",
                              "--map", "--set", "refine.map_neighbours=2"])
    assert prep.run(args) == 0
    out = capsys.readouterr().out
    assert "map:" in out and "track length" in out and "reprojection error [px]" in out
