"""`transcamp eval`: every output file, consistency with `transcamp score`, the graph figures."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from helpers import tiny_run

from transcamp import cli
from transcamp.config import data_sections
from transcamp.datasets import load_section
from transcamp.evaluate import evaluate_run, graph_statistics, surviving_edges
from transcamp.graph.cache import GraphCache, window_pairs
from transcamp.graph.prepare import graph_cache_dir, neighbour_count
from transcamp.predict import inference_windows
from transcamp.runs import load_run


def test_eval_writes_every_output_and_matches_score(run_dir, tmp_path, capsys):
    out = tmp_path / "eval"
    assert cli.main(["eval", "--run", str(run_dir), "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "median" in printed and "edges surviving" in printed
    for name in ("predictions.txt", "ground_truth.txt", "metrics.json", "per_frame.csv", "cdf.png",
                 "trajectory.png", "graph.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name

    metrics = json.loads((out / "metrics.json").read_text())
    score_out = tmp_path / "score"
    assert cli.main(["score", "--pred", str(out / "predictions.txt"), "--gt", str(out / "ground_truth.txt"),
                     "--out", str(score_out)]) == 0
    scored = json.loads((score_out / "metrics.json").read_text())
    assert set(scored) <= set(metrics)
    for key in ("median_translation_error", "median_rotation_error_deg", "mean_translation_error", "recall"):
        assert metrics[key] == scored[key]
    assert metrics["variant"] == "transcamp" and metrics["split"] == "test"
    assert metrics["num_frames"] == 24 and metrics["num_missing"] == 0
    g = metrics["graph"]
    assert g["windows"] == 6 and 0 <= g["edges_surviving"] <= g["edges_in"]

    with open(out / "per_frame.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["name", "sequence", "translation_error", "rotation_error_deg", "no_edge", "inliers",
                             "matches", "inlier_ratio", "path", "ok"]
    assert len(rows) == 24 and {r["sequence"] for r in rows} == {"seq-03"}
    te = np.array([float(r["translation_error"]) for r in rows])
    assert np.median(te) == pytest.approx(metrics["median_translation_error"])


def test_eval_agrees_with_training_validation(run_dir, tmp_path):
    """The same prediction path as the training loop's validation (inference.predict_frames)."""
    result = evaluate_run(run_dir, out_dir=tmp_path / "e", device="cpu", graph_plot=False, progress=False)
    last = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]
    val = [r for r in last if "test_median_translation_error" in r][-1]
    assert result.summary["median_translation_error"] == pytest.approx(val["test_median_translation_error"], abs=1e-6)
    assert not (tmp_path / "e" / "graph.png").exists()
    assert result.q.shape == (24, 4) and np.allclose(np.linalg.norm(result.q, axis=1), 1)


def test_eval_skip_changes_the_windows(run_dir, tmp_path, capsys):
    """``--skip S``: test windows take every S-th frame instead of the run's graph.skip (1 here)."""
    one = evaluate_run(run_dir, out_dir=tmp_path / "s1", device="cpu", graph_plot=False, progress=False)
    two = evaluate_run(run_dir, out_dir=tmp_path / "s2", device="cpu", graph_plot=False, progress=False, skip=2)
    assert one.summary["skip"] == 1 and two.summary["skip"] == 2 and two.names == one.names
    assert not np.allclose(one.t, two.t)  # other windows, other graphs, other poses
    run = load_run(run_dir)   # every pair the skip-2 windows read was matched
    test = load_section(data_sections(run.config)[0]).split("test")
    cache = GraphCache(graph_cache_dir(test, run.cache_dir()), frames=test)
    wanted = window_pairs(test, inference_windows(test, run.window_size, 2)[0])
    assert (run.window_size - 1) * 2 > neighbour_count(run.config["graph"])   # (beyond the training pairs)
    assert all(cache.has_pair(a, b) for a, b in wanted)
    assert "frames with skip 2;" in (tmp_path / "s2" / "predictions.txt").read_text().splitlines()[0]
    assert cli.main(["eval", "--run", str(run_dir), "--skip", "0", "--quiet"]) == 2
    assert "--skip" in capsys.readouterr().err


def test_the_runs_query_skip_is_the_default_of_eval_and_localize(run_dir, tmp_path, capsys):
    """``localize.skip`` spaces the query windows of a run whose training windows ``graph.skip`` spaces
    (eval, localize and serve take it by default); a bad value is one line naming the key."""
    import shutil

    import yaml

    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy, ignore=shutil.ignore_patterns("eval-*"))
    cfg = yaml.safe_load((copy / "config.yaml").read_text())
    cfg["localize"] = {**cfg.get("localize", {}), "skip": 2}
    (copy / "config.yaml").write_text(yaml.safe_dump(cfg))
    assert load_run(copy).skip == 2 and load_run(run_dir).skip == 1
    own = evaluate_run(copy, out_dir=tmp_path / "own", device="cpu", graph_plot=False, progress=False)
    two = evaluate_run(run_dir, out_dir=tmp_path / "two", device="cpu", graph_plot=False, progress=False, skip=2)
    assert own.summary["skip"] == 2 and np.allclose(own.t, two.t)
    cfg["localize"]["skip"] = 0
    (copy / "config.yaml").write_text(yaml.safe_dump(cfg))
    assert cli.main(["eval", "--run", str(copy), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "localize.skip" in err and len(err.splitlines()) == 1


def test_eval_train_split_and_posenet(tmp_path_factory, synth_scene, tmp_path):
    run = tiny_run(tmp_path_factory, synth_scene, "posenet")
    result = evaluate_run(run, split="train", out_dir=tmp_path / "p", device="cpu", progress=False)
    assert result.summary["num_frames"] == 48 and result.no_edge.all()
    assert result.summary["graph"]["edges_surviving"] is None
    assert "graph" not in result.files


def test_eval_errors_name_the_argument(tmp_path, capsys):
    assert cli.main(["eval", "--run", str(tmp_path / "nope")]) == 2
    assert "--run" in capsys.readouterr().err


def test_surviving_edges_rule():
    edges = np.ones((3, 3), bool)
    uniform = np.full((3, 3), 1 / 3)
    assert surviving_edges(uniform, edges).sum() == 6
    peaked = np.eye(3) * 0.98 + 0.01
    assert surviving_edges(peaked, edges).sum() == 0
    one = peaked.copy()
    one[0, 1] = 0.4
    kept = surviving_edges(one, edges)
    assert kept[0, 1] and kept[1, 0] and kept.sum() == 2
    stats = graph_statistics({"attention": [one], "edges": [edges], "windows": [[0, 1, 2]],
                              "no_edge": np.zeros(3, bool)}, True)
    assert stats["edges_in"] == 3 and stats["edges_surviving"] == 1
