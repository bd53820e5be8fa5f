"""`transcamp demo --fast`: every output exists, and a second run reuses everything."""

from __future__ import annotations

import json

import pytest
import torch

from transcamp import cli
from transcamp.demo import run_demo, side_by_side
from transcamp.errors import TransCampError
from transcamp.hardware import usable_cores
from transcamp.view.scene import is_view_page


@pytest.fixture(autouse=True)
def keep_threads():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def test_fast_demo_outputs_and_resume(tmp_path, capsys):
    out = tmp_path / "demo"
    assert cli.main(["demo", "--fast", "--out", str(out), "--quiet", "--device", "cpu"]) == 0
    printed = capsys.readouterr().out
    assert "transcamp" in printed and "posenet" in printed and "median translation" in printed
    for name in ("table.txt", "summary.json", "cdf.png", "trajectory.png", "scene/synth.json", "view.html"):
        assert (out / name).is_file(), name
    assert is_view_page(out / "view.html") and "view.html" in printed
    for variant in ("transcamp", "posenet"):
        assert (out / "runs" / variant / "checkpoint.pt").is_file()
        for name in ("predictions.txt", "metrics.json", "per_frame.csv", "cdf.png", "trajectory.png"):
            assert (out / "eval" / variant / name).is_file(), (variant, name)
    assert (out / "eval" / "transcamp" / "graph.png").is_file()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mode"] == "fast"
    assert set(summary["metrics"]) == {"transcamp", "posenet", "retrieval", "transcamp+refine"}
    assert 0 <= summary["refine"]["refined_share"] <= 1 and "transcamp+refine" in printed
    assert (out / "eval" / "transcamp-refine" / "predictions_raw.txt").is_file()
    assert set(summary["transcamp_beats_posenet"]) == {"median_translation", "median_rotation"}
    assert set(summary["transcamp_beats_retrieval"]) == {"median_translation", "median_rotation"}
    assert (out / "eval" / "retrieval" / "predictions.txt").is_file() and "retrieval" in printed
    if usable_cores() >= 2:  # posenet and the map came from the second process
        assert {"map", "wait_second_process", "train_posenet"} <= set(summary["seconds"])

    again = run_demo(out, fast=True, device="cpu", progress=False)
    assert again["actions"] == {"synth": "reused", "train_transcamp": "reused (step 12)",
                                "train_posenet": "reused (step 12)", "train_retrieval": "reused (step 0)"}
    assert again["metrics"] == summary["metrics"]
    assert "wait_second_process" not in again["seconds"]  # PoseNet trained already: no second process
    with pytest.raises(TransCampError, match="another scene"):
        run_demo(out, fast=False, device="cpu", progress=False)


def test_side_by_side_table():
    s = {"median_translation_error": 0.1, "mean_translation_error": 0.2, "median_rotation_error_deg": 1.0,
         "mean_rotation_error_deg": 2.0, "recall": {"0.1m_1deg": 0.5}, "num_frames": 4,
         "thresholds": [{"key": "0.1m_1deg", "translation": 0.1, "rotation_deg": 1.0}],
         "units": {"translation": "m", "rotation": "deg"}}
    table = side_by_side({"transcamp": s, "posenet": dict(s, median_translation_error=0.3)})
    lines = table.splitlines()
    assert lines[0].split() == ["transcamp", "posenet"]
    assert lines[1].split()[-2:] == ["0.100", "0.300"] and "50.0" in lines[5]


def test_demo_out_must_be_a_demo_folder(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    for out, needle in ((tmp_path / "file", "is a file, expected a folder"), (tmp_path / "mine", "holds 'notes.txt'")):
        assert cli.main(["demo", "--fast", "--out", str(out), "--quiet", "--device", "cpu"]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("transcamp demo: error: --out ") and needle in lines[0], lines
    assert sorted(p.name for p in (tmp_path / "mine").iterdir()) == ["notes.txt"]
