"""`transcamp bench accuracy`: a tiny run writes results.json / results.md / the CDF and resumes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from helpers import view_page_data

from transcamp.bench import accuracy as A
from transcamp.bench import records as R
from transcamp.bench.captures import FIELD_LEVELS, REFERENCE_SPREAD_M, load_spec, packaged_names
from transcamp.cli import main
from transcamp.errors import TransCampError
from transcamp.view.scene import is_view_page

TINY = [
    "--set",
    "graph.long_side=240",
    "--set",
    "graph.max_keypoints=128",
    "--set",
    "backbone.short_side=96",
    "--set",
    "model.hidden_dim=16",
    "--set",
    "model.heads=2",
    "--set",
    "train.batch=2",
    "--set",
    "train.log_every=1",
    "--no-progress",
]
VARIANTS = ["transcamp", "posenet", "retrieval", "retrieval+refine"]


@pytest.fixture(scope="module")
def capture(request, tmp_path_factory) -> tuple[Path, str]:
    """(data folder, capture): kitti_seq1 of ../shared/data, else a rendered synthetic scene."""
    try:
        shared = request.getfixturevalue("shared_data")
    except pytest.skip.Exception:
        shared = None
    if shared is not None and (shared / "kitti_seq1").is_dir():
        return shared, "kitti_seq1"
    from transcamp.synth import synthesize

    data = tmp_path_factory.mktemp("bench-data")
    synthesize(data / "synth", seed=0, num_sequences=2, frames_per_sequence=16, test_sequences=1)
    return data, "synth"


def bench(data: Path, cap: str, out: Path, *extra: str) -> int:
    return main(
        [
            "bench",
            "accuracy",
            "--data",
            str(data),
            "--out",
            str(out),
            "--captures",
            cap,
            "--variants",
            ",".join(VARIANTS),
            "--steps",
            "2",
            *TINY,
            *extra,
        ]
    )


def test_tiny_run_writes_results_and_resumes(capture, tmp_path, capsys, monkeypatch):
    data, cap = capture
    out = tmp_path / "acc"
    assert bench(data, cap, out, "--jobs", "1") == 0
    results = json.loads((out / "results.json").read_text())
    entry = results["captures"][cap]
    assert list(entry["variants"]) == VARIANTS
    for stats in entry["variants"].values():
        for key in (
            "median_translation_error",
            "median_rotation_error_deg",
            "mean_translation_error",
            "mean_rotation_error_deg",
            "recall",
            "train_seconds",
            "per_seed",
        ):
            assert key in stats
        assert stats["median_translation_error"] >= 0 and 0 <= stats["recall"] <= 1
    assert entry["budget"]["steps"] == 2 and entry["test_frames"] > 0
    assert {"cpu", "nproc", "gpu"} <= set(results["hardware"]) and results["seconds_total"] > 0
    md = (out / "results.md").read_text()
    assert all(f"| {v} |" in md for v in VARIANTS) and "--steps 2" in md
    assert (out / f"{cap}_cdf.png").stat().st_size > 1000
    view = out / f"{cap}_view.html"
    assert is_view_page(view) and entry["view"] == str(view)
    labels = {e["label"] for e in view_page_data(view)["estimates"]}
    assert len(labels) >= len(VARIANTS) - 1, labels  # (every variant's eval on the page; +refine adds its raw poses)
    refine = entry["variants"]["retrieval+refine"]
    assert 0 <= refine["refined_share"] <= 1 and sum(refine["refine_paths"].values()) == entry["test_frames"]
    assert "| retrieval+refine |" in md and "refined" in md

    def marker(v: str) -> Path:
        base = v.removesuffix("+refine")
        folder = out / cap / (base if base == "retrieval" else f"{base}-seed0")
        return folder / ("bench-refine.json" if v.endswith("+refine") else "bench.json")

    stamp = {v: marker(v).stat().st_mtime_ns for v in VARIANTS}
    capsys.readouterr()

    dispatched = []  # runs already done are read where the command runs: no worker starts for them
    real_run_all = A.run_all
    monkeypatch.setattr(A, "run_all", lambda fn, calls, *a, **k: dispatched.extend(calls) or real_run_all(fn, calls,
                                                                                                      *a, **k))
    assert bench(data, cap, out) == 0
    assert dispatched == [] and capsys.readouterr().out.count("reused:") == len(VARIANTS)
    for v, ns in stamp.items():
        assert marker(v).stat().st_mtime_ns == ns
    assert json.loads((out / "results.json").read_text())["captures"][cap]["variants"] == entry["variants"]

    assert bench(data, cap, out, "--set", "train.batch=3") == 2
    clash = capsys.readouterr()
    assert "--force" in clash.err and "caches" not in clash.out   # (said before any cache is prepared)

    # two runs at once, in worker processes (the anchors' pairs matched before, in this one): posenet,
    # which has no anchors, trains the same network as in this process
    two = tmp_path / "two"
    capsys.readouterr()
    anchored = ["--set", "model.anchor=retrieval", "--set", "model.anchor_geometry=true", "--set",
                "model.anchor_triangulate=2", "--set", "train.anchor_topk=2"]
    assert main(["bench", "accuracy", "--data", str(data), "--out", str(two), "--captures", cap, "--variants",
                 "transcamp,posenet", "--steps", "2", "--jobs", "2", "--cache", str(out / "cache"), *TINY,
                 *anchored]) == 0
    assert "2 runs, 2 at a time" in capsys.readouterr().out
    assert json.loads((two / "results.json").read_text())["jobs"] == 2
    here, there = (json.loads((o / cap / "posenet-seed0" / "bench.json").read_text()) for o in (out, two))
    assert here["translation_errors"] == there["translation_errors"] and here["names"] == there["names"]
    assert there["torch_threads"] == 1  # the worker imported torch itself, on --threads' count
    first = json.loads((two / cap / "transcamp-seed0" / "bench.json").read_text())
    assert first["config"]["model"]["anchor_geometry"]

    # a prediction-only setting: the anchored run is evaluated again, not trained again; posenet is reused
    posenet_mtime = (two / cap / "posenet-seed0" / "bench.json").stat().st_mtime_ns
    assert main(["bench", "accuracy", "--data", str(data), "--out", str(two), "--captures", cap, "--variants",
                 "transcamp,posenet", "--steps", "2", "--jobs", "1", "--cache", str(out / "cache"), *TINY,
                 *anchored, "--set", "model.correction_scale=0.0"]) == 0
    again = json.loads((two / cap / "transcamp-seed0" / "bench.json").read_text())
    assert again["config"]["model"]["correction_scale"] == 0.0 and again["train_seconds"] == first["train_seconds"]
    assert json.loads((two / cap / "transcamp-seed0" / "eval-test" / "metrics.json").read_text())["correction"] == {
        "correction_scale": 0.0, "correction_threshold": 0.0}
    assert (two / cap / "posenet-seed0" / "bench.json").stat().st_mtime_ns == posenet_mtime


def test_a_refine_record_is_not_reused_ahead_of_a_forced_retraining(tmp_path):
    """Read before the runs start, a +refine record would outlive the retraining --force does."""
    cfg = {"model": {"variant": "transcamp"}, "refine": {}}
    record = {"config": cfg, "test_skip": None, "summary": {"recall": {}}}
    (tmp_path / "bench-refine.json").write_text(json.dumps(record))
    assert R.reused_record(cfg, tmp_path, (), "cpu", False, False, None, True) == record
    assert R.reused_record(cfg, tmp_path, (), "cpu", True, False, None, True) is None


def test_bad_arguments_are_clear_errors(capsys):
    assert main(["bench", "accuracy", "--jobs", "0"]) == 2
    assert "--jobs must be positive" in capsys.readouterr().err
    with pytest.raises(TransCampError, match="unknown nope"):
        A._names("fox,nope", packaged_names(), "--captures")
    with pytest.raises(TransCampError, match="--seed"):
        A._seeds("a,b")
    with pytest.raises(TransCampError, match="unknown capture"):
        A._capture_sets(["mars:train.steps=3"], "fox", ["fox"])
    assert A._capture_sets(["fox:train.steps=3", "kitti_seq1:train.steps=4", "train.lr=1"], "fox",
                           ["fox", "kitti_seq1"]) == ["train.steps=3", "train.lr=1"]


def test_packaged_specs_read_and_follow_the_shared_protocols():
    assert {"fox", "kitti_seq1", "roof", "bird", "synth"} <= set(packaged_names())
    every = {"fox": 4, "kitti_seq1": 5, "roof": 8, "bird": 8}
    for name, k in every.items():
        spec = load_spec(name)
        assert spec.name == name and spec.split == k and spec.validation_every == k
    assert load_spec("synth").split == "official"


@pytest.mark.parametrize("text, key", [
    ("name: x\nformat: nerf\nroot: r\nsplit: {every: 1}\nconfig: fox\nrecall: {translation: 1, rotation_deg: 1}",
     "split"),
    ("name: x\nformat: nerf\nroot: r\nsplit: official\nconfig: fox\nrecall: {translation: a, rotation_deg: 1}",
     "recall"),
    ("name: x\nformat: nerf\nroot: r\nsplit: official\nconfig: fox\nrecal: {}", "unknown key 'recal'"),
    ("name: x\nformat: nerf\nsplit: official\nconfig: fox\nrecall: {translation: 1, rotation_deg: 1}", "root"),
    ("name: x\nformat: nerf\nroot: r\nsplit: official\nconfig: fox\nrecall: {translation: 1, rotation_deg: 1}"
     "\nunits_per_metre: -2", "units_per_metre"),
    ("- a\n- b", "mapping"),
])
def test_a_wrong_spec_names_the_key(tmp_path, text, key):
    path = tmp_path / "spec.yaml"
    path.write_text(text)
    with pytest.raises(TransCampError, match=key):
        load_spec(path)


def test_field_levels_are_scaled_for_scene_units():
    spec = load_spec("fox")
    metres, scale, _ = spec.metric_levels("m", 5.0)
    assert scale == 1.0 and [(t.translation, t.rotation_deg) for t in metres] == list(FIELD_LEVELS)
    su, scale, note = spec.metric_levels("scene units", 2 * REFERENCE_SPREAD_M)
    assert scale == pytest.approx(2.0) and su[1].translation == pytest.approx(0.10) and "1 m taken as 2 su" in note


def test_holdout_leaves_the_test_frames_out(shared_data):
    """``data.holdout_every`` (bench --validation): every k-th training frame is validation, test unused."""
    from transcamp.datasets import load_dataset

    for name in ("fox", "kitti_seq1", "roof", "bird"):
        spec = load_spec(name)
        full = load_dataset(spec.format, shared_data / spec.root, split_every=spec.split)
        val = load_dataset(spec.format, shared_data / spec.root, split_every=spec.split,
                           holdout_every=spec.validation_every)
        train = {f.name: f for f in full.split("train")}
        assert val.validation and sorted(f.name for f in val.frames) == sorted(train)
        assert not {f.name for f in val.frames} & {f.name for f in full.split("test")}
        for f in val.frames:
            assert abs(f.t - train[f.name].t).max() < 1e-9 and f.image == train[f.name].image
        held = val.split("test")
        assert len(held) == len(train) // spec.validation_every


def test_the_auto_row_is_maps_choice_on_the_training_split(capture, tmp_path, capsys, monkeypatch):
    data, cap = capture
    out = tmp_path / "auto"
    args = ["bench", "accuracy", "--data", str(data), "--out", str(out), "--captures", cap, "--variants",
            "transcamp,auto", "--steps", "4", "--jobs", "1", *TINY]
    assert main(args) == 0
    entry = json.loads((out / "results.json").read_text())["captures"][cap]
    assert list(entry["variants"]) == ["transcamp", "auto"] and entry["preset"] == load_spec(cap).preset
    run = out / cap / "auto-seed0"
    choice = json.loads((run / "choice.json").read_text())
    assert entry["variants"]["auto"]["choices"] == [choice["choice"]]
    assert choice["validation"]["sets"] == [f"data.holdout_every={load_spec(cap).validation_every}"]
    assert choice["budget"]["full_steps"] == 4 and choice["capture"]["test"] == entry["test_frames"]
    record = json.loads((run / ("bench-refine.json" if choice["choice"]["refine"] else "bench.json")).read_text())
    assert record["train_seconds"] == choice["seconds"]["training"] and record["config"] == choice["config"]
    assert record["config"]["train"]["steps"] == 4 and record["config"]["data"]["holdout_every"] is None
    md = (out / "results.md").read_text()
    assert "| auto |" in md and "auto: `transcamp map`'s choice on the training frames' validation split: " in md
    capsys.readouterr()
    dispatched = []
    real_run_all = A.run_all
    monkeypatch.setattr(A, "run_all", lambda fn, calls, *a, **k: dispatched.extend(calls) or real_run_all(fn, calls,
                                                                                                      *a, **k))
    assert main(args) == 0 and dispatched == []
    assert capsys.readouterr().out.count("reused:") == 2
    assert main([*args, "--validation"]) == 2
    assert "--variants auto: not with --validation" in capsys.readouterr().err
