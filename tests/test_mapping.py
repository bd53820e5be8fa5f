"""`transcamp map`: presets trained on a validation split of the training frames at a reduced budget, the
prediction-only settings chosen on their validation predictions, the chosen preset trained on all training
frames into a run that `localize` takes; bounded budget, `choice.json`, resumable, format detected."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import copy_test_images, tiny_overrides

from transcamp import mapping as M
from transcamp.cli import main
from transcamp.config import load_config
from transcamp.datasets import load_dataset
from transcamp.errors import TransCampError
from transcamp.localize import localize
from transcamp.posefile import read_poses
from transcamp.runs import run_folder


def tiny(scene: Path, cache: Path) -> list[str]:
    """``--set``s of a tiny model on the synthetic scene, without the data, steps, device and anchors map sets."""
    keep = [s for s in tiny_overrides(scene, cache) if not s.startswith(("data.", "train.steps", "train.device",
                                                                          "model.anchor"))]
    return [a for s in keep for a in ("--set", s)]


def map_args(scene: Path, out: Path, cache: Path, *extra: str) -> list[str]:
    return ["map", str(scene), "--out", str(out), "--config", "synth", "--steps", "4", "--device", "cpu", "--quiet",
            *tiny(scene, cache), *extra]


@pytest.fixture(scope="module")
def mapped(synth_scene, tmp_path_factory) -> tuple[Path, dict, str]:
    """One tiny map of the synthetic scene: (run folder, choice.json, what it printed)."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("map") / "run"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert main(map_args(synth_scene, out, out.parent / "cache")) == 0
    return out, json.loads((out / "choice.json").read_text()), printed.getvalue()


def test_map_chooses_on_validation_and_writes_a_localizer(mapped, synth_scene, tmp_path):
    out, choice, printed = mapped
    assert [c["preset"] for c in choice["candidates"]] == list(M.PRESETS_BY_SEQUENCES)
    budget = choice["budget"]
    assert budget == {**budget, "full_steps": 4, "candidate_steps": 2, "candidates": 4, "total_steps": 12}
    assert budget["total_steps"] <= M.MAX_BUDGET * budget["full_steps"] and budget["full_trainings"] == 3
    ds = load_dataset("7scenes", synth_scene)
    test_names = {f.name for f in ds.split("test")}
    for cand in choice["candidates"]:
        run = Path(cand["run"])
        assert run == out / "candidates" / cand["preset"] and cand["steps"] == 2
        cfg = load_config(run / "config.yaml")
        assert cfg["data"]["holdout_sequences"] == ["seq-02"] and cfg["train"]["steps"] == 2
        predicted = set(read_poses(run / "eval-test" / "predictions.txt").names)
        assert predicted and not predicted & test_names   # the validation frames are training frames
        scales = [r["correction_scale"] for r in cand["rows"]]
        assert scales == ([0.0, 0.5, 1.0] if cand["anchored"] else [None])
        assert all(np.isfinite(r["median_translation_error"]) and "score" in r for r in cand["rows"])
    rows = [r for c in choice["candidates"] for r in c["rows"]]
    best = min(rows, key=lambda r: r["score"])
    assert choice["choice"]["correction_scale"] == best["correction_scale"]
    assert best in next(c["rows"] for c in choice["candidates"] if c["preset"] == choice["choice"]["preset"])
    assert choice["refine"]["possible"] and len(choice["refine"]["rows"]) == len(M.REFINE_TRIALS)
    final = load_config(out / "config.yaml")
    assert run_folder(out) == out and final["train"]["steps"] == 4 and final["data"]["holdout_sequences"] is None
    assert final == load_config(choice["config"])
    assert final["model"]["correction_scale"] == (1.0 if best["correction_scale"] is None else best["correction_scale"])
    assert final["localize"]["refine"] is bool(choice["choice"]["refine"])  # localize follows the choice
    # whole test walks of consecutive frames: training windows of consecutive frames, queries the same
    assert (final["graph"]["skip"], final["localize"]["skip"]) == (1, 1) and choice["windows"]["final_skip"] == 1
    lines = printed.strip().splitlines()
    assert len(lines) <= 11 and lines[-2].startswith("chosen: ") and "3 full trainings (at most 3)" in lines[1]
    assert choice["command"].startswith("transcamp map ") and "--steps 4" in choice["command"]
    (tmp_path / "q").mkdir()
    poses = localize(out, copy_test_images(tmp_path / "q", synth_scene, 4), tmp_path / "poses.txt", device="cpu",
                     progress=False)
    assert len(read_poses(poses.out).names) == 4


def test_a_rerun_reuses_everything_and_other_settings_are_refused(mapped, synth_scene, monkeypatch, capsys):
    out, choice, _ = mapped
    stamps = {p: p.stat().st_mtime_ns for p in out.rglob("checkpoint.pt")}
    monkeypatch.setattr(M, "train", lambda *a, **k: pytest.fail("trained again"))
    monkeypatch.setattr("transcamp.bench.records.train", lambda *a, **k: pytest.fail("trained again"))
    monkeypatch.setattr(M, "evaluate_run", lambda *a, **k: pytest.fail("predicted again"))
    assert main(map_args(synth_scene, out, out.parent / "cache")) == 0
    again = json.loads((out / "choice.json").read_text())
    assert again["choice"] == choice["choice"] and again["candidates"] == choice["candidates"]
    assert {p: p.stat().st_mtime_ns for p in out.rglob("checkpoint.pt")} == stamps
    capsys.readouterr()
    assert main(map_args(synth_scene, out, out.parent / "cache", "--budget", "2")) == 2
    err = capsys.readouterr().err
    assert "holds a map of other settings (budget)" in err and "--force" in err and err.count("\n") == 1


def test_an_interrupted_map_resumes_and_reuses_its_candidates(synth_scene, tmp_path, monkeypatch):
    out, cache = tmp_path / "run", tmp_path / "cache"
    real_final, real_train = M._train_final, M.train

    def cut(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(M, "_train_final", cut)
    assert main(map_args(synth_scene, out, cache, "--presets", "orbit,photos")) == 130
    records = {p: p.stat().st_mtime_ns for p in (out / "candidates").glob("*/bench.json")}
    assert len(records) == 2 and not (out / "choice.json").exists() and not (out / "checkpoint.pt").exists()
    monkeypatch.setattr(M, "_train_final", real_final)

    def half(cfg, run_dir, **kwargs):  # the final run stops at its step 2 of 4, checkpointed
        real_train(cfg, run_dir, max_steps=2, **kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(M, "train", half)
    assert main(map_args(synth_scene, out, cache, "--presets", "orbit,photos")) == 130
    calls = []
    monkeypatch.setattr(M, "train", lambda *a, **k: calls.append(k) or real_train(*a, **k))
    assert main(map_args(synth_scene, out, cache, "--presets", "orbit,photos")) == 0
    assert [c.get("resume") for c in calls] == [True]
    assert {p: p.stat().st_mtime_ns for p in (out / "candidates").glob("*/bench.json")} == records
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if "loss" in r] == [1, 2, 3, 4]
    assert json.loads((out / "choice.json").read_text())["budget"]["candidate_steps"] == 4


def test_the_budget_is_bounded_and_the_request_checked(synth_scene):
    data = {"format": "7scenes", "root": str(synth_scene), "scene": None, "split_every": None}
    base = M.MapRequest(data=data, base="synth", steps=100)
    p = M.plan(base)
    assert (p.full_steps, p.candidate_steps, len(p.presets)) == (100, 50, 4)
    assert M.plan(M.MapRequest(data=data, base="synth", steps=100, budget=2.0)).candidate_steps == 25
    assert M.plan(M.MapRequest(data=data, base="synth", steps=100, holdout_every=4)).validation == [
        "data.holdout_every=4"]
    for request, words in [
        (M.MapRequest(data=data, base="synth", budget=3.5), "at most 3 full trainings"),
        (M.MapRequest(data=data, base="synth", budget=1.0), "above 1"),
        (M.MapRequest(data=data, base="synth", steps=1), "leaves no step for each of 4 presets: give at least 2"),
        (M.MapRequest(data=data, base="synth", presets=("orbit", "circle")), "unknown preset 'circle'"),
        (M.MapRequest(data=data, base="synth", sets=("train.steps=5",)), "--set train.steps=5: transcamp map sets"),
    ]:
        with pytest.raises(TransCampError, match=words):
            M.plan(request)


def test_windows_are_spaced_by_the_split_unless_the_sets_give_a_skip():
    """Every k-th frame test: training windows every (k - 1)-th training frame on the capture, and on the
    validation split inside it, queries consecutive; a ``graph.skip`` the request sets is kept."""
    from types import SimpleNamespace

    frames = [SimpleNamespace(sequence="a", index=i) for i in range(60)]
    train, test = [f for f in frames if f.index % 5 != 4], [f for f in frames if f.index % 5 == 4]
    val_train, val = [f for i, f in enumerate(train) if i % 5 != 4], [f for i, f in enumerate(train) if i % 5 == 4]
    windows = M.window_sets(M.MapRequest(data={}), (val_train, val), (train, test))
    assert windows["final_sets"] == ["graph.skip=4", "localize.skip=1"] == windows["validation_sets"]
    assert M.window_sets(M.MapRequest(data={}, sets=("graph.skip=2",)), (val_train, val), (train, test))[
        "final_sets"] == []
    assert M.window_sets(M.MapRequest(data={}, sets=("localize.skip=3",)), (val_train, val), (train, test))[
        "final_sets"] == ["graph.skip=4"]


def test_relative_scores_and_the_choice():
    rows = [{"median_translation_error": 0.2, "median_rotation_error_deg": 1.0},
            {"median_translation_error": 0.1, "median_rotation_error_deg": 2.0},
            {"median_translation_error": 0.1, "median_rotation_error_deg": 1.5},
            {"median_translation_error": float("nan"), "median_rotation_error_deg": 0.5}]
    assert M.relative_scores(rows) == pytest.approx([3.0, 3.0, 2.5, float("inf")])
    candidates = [{"rows": rows[:2]}, {"rows": rows[2:]}]
    best, row = M.choose(candidates)
    assert best is candidates[1] and row is rows[2] and row["score"] == 2.5


def test_the_format_is_detected_as_the_readers_lay_it_out(synth_scene, tmp_path, request):
    assert M.detect_format(synth_scene) == "7scenes"
    try:
        shared = request.getfixturevalue("shared_data")
    except pytest.skip.Exception:
        shared = None
    if shared is not None:
        for name, fmt in {"fox": "nerf", "kitti_seq1": "kitti", "roof": "nerf", "bird": "llff"}.items():
            if (shared / name).is_dir():
                assert M.detect_format(shared / name) == fmt
        if (shared / "7scenes_sample").is_dir():
            assert M.detect_format(shared / "7scenes_sample", "stairs") == "7scenes"
    (tmp_path / "empty").mkdir()
    with pytest.raises(TransCampError, match=r"no dataset layout found .*nerf: transforms.json.*pass --format"):
        M.detect_format(tmp_path / "empty")
    both = tmp_path / "both"
    (both / "sparse" / "0").mkdir(parents=True)
    (both / "sparse" / "0" / "cameras.bin").write_bytes(b"")
    assert M.detect_format(both) == "colmap"
    (both / "transforms.json").write_text("{}")
    with pytest.raises(TransCampError, match="the layouts of nerf, colmap fit; pass --format"):
        M.detect_format(both)
    assert main(["map", "--out", str(tmp_path / "x")]) == 2
    assert main(["map", str(tmp_path / "empty"), "--out", str(tmp_path / "x")]) == 2


def test_an_out_folder_of_another_kind_is_refused(synth_scene, tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert main(map_args(synth_scene, out, tmp_path / "cache")) == 2
    assert "holds 'notes.txt'" in capsys.readouterr().err and (out / "notes.txt").read_text() == "mine"
    train_run = tmp_path / "train-run"
    train_run.mkdir()
    (train_run / "config.yaml").write_text("{}")
    assert main(map_args(synth_scene, train_run, tmp_path / "cache")) == 2
    assert "holds a run but no map.json" in capsys.readouterr().err
