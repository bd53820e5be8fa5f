"""`transcamp bench accuracy`: a tiny run writes results.json / results.md / the CDF and resumes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from transcamp.bench import accuracy as A
from transcamp.cli import main
from transcamp.errors import TransCampError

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
VARIANTS = ["transcamp", "posenet", "retrieval"]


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


def test_tiny_run_writes_results_and_resumes(capture, tmp_path, capsys):
    data, cap = capture
    out = tmp_path / "acc"
    assert bench(data, cap, out) == 0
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
    stamp = {
        v: (out / cap / (v if v == "retrieval" else f"{v}-seed0") / "bench.json").stat().st_mtime_ns
        for v in VARIANTS
    }
    capsys.readouterr()

    assert bench(data, cap, out) == 0
    assert capsys.readouterr().out.count("reused:") == len(VARIANTS)
    for v, ns in stamp.items():
        assert (out / cap / (v if v == "retrieval" else f"{v}-seed0") / "bench.json").stat().st_mtime_ns == ns
    assert json.loads((out / "results.json").read_text())["captures"][cap]["variants"] == entry["variants"]

    assert bench(data, cap, out, "--set", "train.batch=3") == 2
    assert "--force" in capsys.readouterr().err


def test_bad_arguments_are_clear_errors():
    with pytest.raises(TransCampError, match="unknown nope"):
        A._names("fox,nope", tuple(A.CAPTURES), "--captures")
    with pytest.raises(TransCampError, match="--seed"):
        A._seeds("a,b")
    with pytest.raises(TransCampError, match="unknown capture"):
        A._capture_sets(["mars:train.steps=3"], "fox")
    assert A._capture_sets(["fox:train.steps=3", "kitti_seq1:train.steps=4", "train.lr=1"], "fox") == [
        "train.steps=3",
        "train.lr=1",
    ]


def test_validation_split_leaves_the_test_frames_out(shared_data, tmp_path):
    from transcamp.datasets import load_dataset

    for cap, fmt, k in (("fox", "nerf", 4), ("kitti_seq1", "kitti", 5)):
        full = load_dataset(fmt, shared_data / cap, split_every=k)
        root = A.derive_validation(cap, shared_data / cap, tmp_path / cap, k)
        val = load_dataset(fmt, root, split_every=k)
        train = {f.name: f for f in full.split("train")}
        assert sorted(f.name for f in val.frames) == sorted(train)
        assert not {f.name for f in val.frames} & {f.name for f in full.split("test")}
        for f in val.frames:
            assert (
                abs(f.t - train[f.name].t).max() < 1e-9
                and Path(f.image).resolve() == Path(train[f.name].image).resolve()
            )
        assert 0 < len(val.split("test")) < len(val.split("train"))
