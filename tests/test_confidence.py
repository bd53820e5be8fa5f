"""The per-frame confidence: written after each pose and read back, its flag by the config's thresholds, the
same from eval and localize, and chosen by `transcamp map` on validation frames only."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
from helpers import tiny_overrides

from transcamp import confidence as C
from transcamp import mapping as M
from transcamp.cli import main
from transcamp.config import load_config
from transcamp.config_keys import DEFAULTS
from transcamp.datasets import load_dataset
from transcamp.errors import TransCampError
from transcamp.evaluate import evaluate_run
from transcamp.localize import localize
from transcamp.posefile import POSE_FIELDS, Confidence, read_columns, read_poses, write_poses
from transcamp.refine.absolute import FrameResult

RULE = {**DEFAULTS["confidence"], "min_inliers": 50, "min_inlier_ratio": 0.5, "min_window_matches": 20}


def _table(n: int = 4):
    rng = np.random.default_rng(0)
    q = rng.normal(size=(n, 4))
    return [f"f{i}.png" for i in range(n)], q / np.linalg.norm(q, axis=1, keepdims=True), rng.normal(size=(n, 3))


def test_the_confidence_round_trips_and_every_reader_still_reads_8_columns(tmp_path):
    names, q, t = _table()
    conf = Confidence(np.array([123, 40, 7, 0]), np.array([141, 133, -1, 77]), np.array([123 / 141, 40 / 133, np.nan,
                      0.0]), ["absolute", "window", "prior", "rescued"], np.array([True, False, False, False]))
    path = write_poses(tmp_path / "p.txt", names, q, t, comment="test", confidence=conf)
    lines = [ln for ln in path.read_text().splitlines() if not ln.startswith("#")]
    assert lines[0].endswith("# inliers=123 matches=141 ratio=0.8723 path=absolute ok=1")
    assert "matches=- ratio=- path=prior ok=0" in lines[2]
    back = read_poses(path)
    assert back.names == names and back.confidence is not None
    for k in ("inliers", "matches", "ok"):
        np.testing.assert_array_equal(getattr(back.confidence, k), getattr(conf, k))
    np.testing.assert_array_equal(back.confidence.ratio, conf.ratio)  # exact: from inliers / matches
    assert back.confidence.paths == conf.paths
    assert back.select([2, 0]).confidence.paths == ["prior", "absolute"]
    # the 8 columns as any reader skipping '#' reads them (ACE-style readers, numpy)
    np.testing.assert_allclose(read_columns(path, POSE_FIELDS).t, back.t)
    np.testing.assert_allclose(np.loadtxt(path, usecols=range(1, 8), comments="#")[:, :3], t)
    assert read_poses(write_poses(tmp_path / "plain.txt", names, q, t)).confidence is None


def test_a_confidence_on_some_lines_only_or_malformed_names_the_line(tmp_path):
    good = "a 0 0 0 1 0 0 0  # inliers=5 matches=9 ratio=0.56 path=absolute ok=1\n"
    (tmp_path / "some.txt").write_text(good + "b 0 0 0 1 0 0 0\n")
    with pytest.raises(TransCampError, match=r"some.txt:2: no confidence comment, while line 1"):
        read_poses(tmp_path / "some.txt")
    (tmp_path / "bad.txt").write_text(good.replace("ok=1", "ok=yes"))
    with pytest.raises(TransCampError, match=r"bad.txt:1: malformed confidence"):
        read_poses(tmp_path / "bad.txt")
    (tmp_path / "other.txt").write_text("a 0 0 0 1 0 0 0  # a note, not a confidence\n")
    assert read_poses(tmp_path / "other.txt").confidence is None


def test_the_flag_follows_its_thresholds():
    inliers = np.array([50, 49, 200, 200, 300, 20, 19])
    ratio = np.array([0.5, 0.9, 0.49, 0.9, 0.9, np.nan, np.nan])
    paths = ["absolute", "window", "retrieved", "rescued", "prior", "network", "network"]
    assert C.passes(RULE, inliers, ratio, paths).tolist() == [True, False, False, True, False, True, False]
    assert C.passes({**RULE, "min_inliers": 51}, inliers, ratio, paths)[0] == np.False_
    results = [FrameResult("a", "absolute", None, None, matches=100, inliers=80),
               FrameResult("b", "absolute", None, None, matches=100, inliers=40),
               FrameResult("c", "prior", None, None, matches=100, inliers=90)]
    conf = C.assess([7, 8, 9], results, RULE)
    assert conf.ok.tolist() == [True, False, False] and conf.inliers.tolist() == [80, 40, 9]
    assert conf.matches.tolist() == [100, 100, -1] and math.isnan(conf.ratio[2])
    unrefined = C.assess([25, 5, 0], None, RULE)
    assert unrefined.paths == ["network"] * 3 and unrefined.ok.tolist() == [True, False, False]


def test_every_key_is_checked():
    with pytest.raises(TransCampError, match=r"confidence.min_inlier_ratio: expected a number in \[0, 1\]"):
        load_config("synth", ["confidence.min_inlier_ratio=1.5"])
    with pytest.raises(TransCampError, match="confidence.min_inliers"):
        load_config("synth", ["confidence.min_inliers=-1"])


def test_calibration_passes_the_most_frames_at_the_precision():
    good = [{"inliers": 120 + i, "ratio": 0.85, "path": "absolute", "translation_error": 0.01,
             "rotation_error_deg": 0.5} for i in range(30)]
    bad = [{"inliers": 45, "ratio": 0.4, "path": "absolute", "translation_error": 1.0, "rotation_error_deg": 9.0}
           for _ in range(5)]
    out = C.calibrate(good + bad, {**RULE, "min_inliers": 30, "min_inlier_ratio": 0.2}, 0.05, 5.0)
    assert out["passed"] == 30 and out["within"] == 30
    ok = C.passes({**RULE, **out}, [r["inliers"] for r in good + bad], [r["ratio"] for r in good + bad],
                  ["absolute"] * 35)
    assert ok.tolist() == [True] * 30 + [False] * 5
    # all frames good: the thresholds stay the rule's
    assert C.calibrate(good, RULE, 0.05, 5.0)["min_inliers"] == RULE["min_inliers"]


def test_eval_and_localize_write_the_same_confidence(run_dir, synth_scene, tmp_path):
    ev = evaluate_run(run_dir, out_dir=tmp_path / "eval", device="cpu", graph_plot=False, progress=False,
                      refine=True)
    out = localize(run_dir, synth_scene, tmp_path / "loc.txt", sequential=True, pattern="seq-03/*.color.png",
                   device="cpu", intrinsics=synth_scene / "intrinsics.txt", progress=False, refine=True)
    loc, pred = read_poses(out.out), read_poses(ev.out_dir / "predictions.txt")
    assert loc.names == pred.names and loc.confidence is not None and pred.confidence is not None
    for k in ("inliers", "matches", "ok"):
        np.testing.assert_array_equal(getattr(loc.confidence, k), getattr(pred.confidence, k))
    assert loc.confidence.paths == pred.confidence.paths == list(ev.refine.paths)
    with open(ev.out_dir / "per_frame.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["ok"]) for r in rows] == pred.confidence.ok.astype(int).tolist()
    assert [int(r["inliers"]) for r in rows] == pred.confidence.inliers.tolist()
    assert [r["path"] for r in rows] == pred.confidence.paths


def test_map_calibrates_on_validation_frames_only(synth_scene, tmp_path, monkeypatch):
    seen = []

    def recording(rows, rule, translation, rotation_deg):
        seen.extend(r["name"] for r in rows)
        return calibrate(rows, rule, translation, rotation_deg)

    calibrate = C.calibrate
    monkeypatch.setattr(M, "calibrate", recording)
    out = tmp_path / "run"
    tiny = [a for s in tiny_overrides(synth_scene, tmp_path / "cache")
            if not s.startswith(("data.", "train.steps", "train.device", "model.anchor")) for a in ("--set", s)]
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["map", str(synth_scene), "--out", str(out), "--config", "synth", "--steps", "4", "--device",
                     "cpu", "--quiet", *tiny]) == 0
    choice = json.loads((out / "choice.json").read_text())
    ds = load_dataset("7scenes", synth_scene)
    validation = {f.name for f in ds.split("train") if f.sequence == "seq-02"}
    assert seen and set(seen) <= validation and not set(seen) & {f.name for f in ds.split("test")}
    final = load_config(out / "config.yaml")["confidence"]
    assert {k: final[k] for k in C.THRESHOLDS} == {k: choice["confidence"][k] for k in C.THRESHOLDS}
    assert choice["confidence"]["frames"] == len(seen)


def test_the_report_counts_flagged_frames_and_passed_frames_within_the_level(tmp_path, capsys):
    import importlib.util

    spec = importlib.util.spec_from_file_location("confidence_report", Path(__file__).parents[1] / "scripts" /
                                                  "confidence_report.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    (tmp_path / "per_frame.csv").write_text("name,translation_error,rotation_error_deg,ok\n"
                                            "a,0.1,1.0,1\nb,0.3,1.0,1\nc,0.1,1.0,0\nd,2.0,9.0,0\n")
    assert script.main([str(tmp_path), "--translation", "0.25", "--rotation-deg", "5"]) == 0
    (row,) = json.loads(capsys.readouterr().out)["evals"]
    assert (row["frames"], row["flagged"], row["passed"], row["passed_within"]) == (4, 2, 2, 1)
    assert row["flagged_share"] == 0.5 and row["passed_within_share"] == 0.5 and row["flagged_within"] == 1
    (tmp_path / "per_frame.csv").write_text("name,translation_error,rotation_error_deg\na,0.1,1.0\n")
    assert script.main([str(tmp_path), "--capture", "fox"]) == 2
    assert "no confidence column 'ok'" in capsys.readouterr().err
