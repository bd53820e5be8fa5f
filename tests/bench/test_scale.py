"""`transcamp bench scale`: every stage timed at each frame count, fits, projections, resume."""

from __future__ import annotations

import json

import pytest

from transcamp.bench import scale
from transcamp.errors import TransCampError

SMALL = ["graph.window=4", "graph.max_keypoints=128", "graph.long_side=200", "backbone.short_side=128",
         "model.hidden_dim=16", "model.heads=2", "model.graph_layers=1", "train.batch=2"]


def test_tiny_scale_run_writes_every_stage_and_resumes(tmp_path, capsys):
    out = tmp_path / "scale"
    result = scale.bench([16, 32], out, size=(160, 120), sequence_length=8, overrides=SMALL, progress=False)
    assert [r["frames"] for r in result["rows"]] == [16, 32]
    for row in result["rows"]:
        assert set(row["stages"]) == set(scale.STAGES)
        assert all(v["seconds"] > 0 and v["cpu_seconds"] > 0 for v in row["stages"].values())
        assert row["train_frames"] + row["test_frames"] == row["frames"] and row["pairs"] > 0
        assert row["cache_bytes_per_frame"]["features"] > 0 and row["cache_bytes_per_frame"]["embeddings"] > 0
    assert set(result["fits"]) == set(result["cpu_fits"]) == set(scale.STAGES)
    assert result["projections"]["robotcar_loop_20k"]["frames"] == 20000
    assert json.loads((out / "scale.json").read_text())["rows"][1]["frames"] == 32
    assert not list(out.glob("work-*"))  # scenes and caches removed unless --keep
    again = scale.bench([16, 32], out, size=(160, 120), sequence_length=8, overrides=SMALL, progress=True)
    assert "reused" in capsys.readouterr().err and again["rows"][0] == result["rows"][0]
    assert "super-linear stages" in scale.format_result(again)


def test_linear_fit_and_growth_exponent():
    f = scale.fit([1000, 2000, 4000], [10.0, 20.0, 40.0])
    assert f["seconds_per_frame"] == pytest.approx(0.01) and f["r2"] == pytest.approx(1.0)
    assert f["growth_exponent"] == pytest.approx(1.0) and not f["superlinear"]
    assert scale.fit([1000, 2000, 4000], [10.0, 40.0, 160.0])["superlinear"]


def test_bad_arguments():
    with pytest.raises(TransCampError, match="--frames"):
        scale._frames("1000,x")
    with pytest.raises(TransCampError, match="at least two sequences"):
        scale.scene_layout(100, 200)
