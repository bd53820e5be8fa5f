"""`transcamp bench speed`: a tiny run writes valid JSON with every stage and the targets."""

from __future__ import annotations

import argparse
import json

import pytest
import torch

from transcamp.bench import refine_speed, speed
from transcamp.cliargs import parse_size
from transcamp.errors import TransCampError
from transcamp.exported import network_path
from transcamp.model import runtime as rt

STAGES = ("backbone", "features", "matching", "graph_construction", "posenet", "transcamp",
          "transcamp_no_temporal", "end_to_end")


@pytest.fixture(autouse=True)
def keep_threads():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def test_tiny_speed_run_writes_json(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    speed.configure_parser(parser)
    out = tmp_path / "speed.json"
    args = parser.parse_args(["--windows", "2", "--repeats", "1", "--out", str(out), "--threads", "1",
                              "--max-keypoints", "256", "--localize-frames", "0", "--backbone-threads", "1",
                              "--refine-capture", "none"])
    assert speed.run(args) == 0
    assert "end to end" in capsys.readouterr().out
    result = json.loads(out.read_text())
    for key in ("device", "torch_threads", "image_size", "backbone", "windows", "targets", "model"):
        assert key in result
    assert result["image_size"] == [341, 256] and result["torch_threads"] == 1
    row = result["windows"]["2"]
    for stage in STAGES:
        assert row[stage]["ms_per_frame"] > 0, stage
    for stage in ("backbone", "posenet", "transcamp", "end_to_end"):
        assert row[stage]["fps"] > 0 and "peak_rss_delta_mb" in row[stage] and "tracemalloc_peak_mb" in row[stage]
    assert row["matching"]["pairs"] == 1
    runtimes = row["backbone_runtimes"]  # every installed runtime side by side, the old PyTorch path first
    assert list(runtimes)[:2] == ["torch_contiguous", "torch"] and result["backbone_threads"] == 1
    assert row["backbone"]["runtime"] in runtimes and result["backbone_runtime"].startswith(row["backbone"]["runtime"])
    for r in ("onnxruntime", "openvino"):
        assert (r in runtimes) == rt.installed(r)
    for r in runtimes.values():
        assert r["ms_per_frame"] > 0 and r["ms_per_frame_range"][0] <= r["ms_per_frame"] <= r["ms_per_frame_range"][1]
    assert "localize" not in result and "localize_fps" not in result["targets"]
    t = result["targets"]
    assert t["window"] == 2 and t["graph_temporal_overhead"]["limit"] == 0.15 and t["end_to_end_fps"]["limit"] == 5
    assert isinstance(t["end_to_end_fps"]["met"], bool)
    if not (t["graph_temporal_overhead"]["met"] and t["end_to_end_fps"]["met"]):
        assert result["profile"]["top_own_time"]


def test_localize_is_timed_as_a_whole_process(tmp_path):
    scene = tmp_path / "scene"
    speed.render_frames(scene, 3, (160, 120))
    run_dir = speed.untrained_run(tmp_path / "run", "synth", scene)
    loc = speed.measure_localize(run_dir, scene, 3, repeats=1, modes=("sequential",), progress=False)
    assert loc["frames"] == 3 and len(loc["sequential"]["seconds"]) == 1 and loc["sequential"]["fps"] > 0
    assert loc["startup_seconds"][0] > 0 and "localize --checkpoint" in loc["command"]
    assert loc["startup_exported_seconds"][0] > 0 and loc["first_run_seconds"] > 0
    assert loc["network"].startswith("ONNX Runtime") and not network_path(run_dir).exists()  # removed after
    assert "unordered" not in loc
    result = {"device": "cpu", "device_name": "x", "torch_threads": 1, "image_size": [160, 120], "windows": {},
              "targets": {"window": 2, "graph_temporal_overhead": {"value": 0.1, "limit": 0.15, "met": True},
                          "end_to_end_fps": {"value": 6.0, "limit": 5, "met": True},
                          "localize_fps": {"value": loc["sequential"]["fps"], "limit": 5, "met": False}},
              "localize": {**loc, "config": "synth", "image_size": [160, 120]}}
    assert "transcamp localize, 3 frames 160x120 (synth run), whole process: sequential" in speed.format_result(result)


def test_refine_stage_is_timed_on_a_capture(tmp_path, synth_scene):
    """The refine stage of bench speed: priors moved off the ground truth come back to it, timed per frame."""
    spec = tmp_path / "small.yaml"
    spec.write_text(f"name: small\nformat: 7scenes\nroot: {synth_scene}\nsplit: official\nconfig: synth\n"
                    "overrides: [graph.max_keypoints=384, graph.long_side=240, graph.window=4]\n"
                    "recall: {translation: 0.25, rotation_deg: 5.0}\nunits_per_metre: 1.0\n")
    r = refine_speed.measure_refine(str(spec), tmp_path, tmp_path / "cache", repeats=1, frames=8, progress=False)
    assert r["test_frames"] == 8 and len(r["ms_per_frame"]["runs"]) == 1 and r["ms_per_frame"]["median"] > 0
    assert r["prior"]["median_error"]["rotation_deg"] == pytest.approx(5.0)
    assert r["refined_share"] >= 0.75
    assert r["refined_median_error"]["translation"] < 0.2 * r["prior"]["median_error"]["translation"]
    assert set(r["target"]) >= {"value", "limit", "met"} and "refine on small" in refine_speed.format_refine(r)
    assert r["settings"]["reselect"] == 2
    off = refine_speed.measure_refine(str(spec), tmp_path, tmp_path / "cache", repeats=1, frames=2, progress=False,
                                      refine_overrides={"reselect": 0})
    assert off["settings"]["reselect"] == 0 and off["test_frames"] == 2
    missing = tmp_path / "missing.yaml"
    missing.write_text(spec.read_text().replace(f"root: {synth_scene}", "root: nowhere"))
    with pytest.raises(TransCampError, match="no folder .*nowhere.*--refine-capture none"):
        refine_speed.measure_refine(str(missing), tmp_path, tmp_path / "cache")


def test_bad_arguments():
    with pytest.raises(TransCampError, match="--windows"):
        speed._parse_windows("8,x")
    with pytest.raises(TransCampError, match="--localize-frames"):
        speed.bench([2], localize_frames=1)
    with pytest.raises(TransCampError, match="--size"):
        parse_size("341", "--size")
    with pytest.raises(TransCampError, match="--image-size '16x16': at least 32x32"):
        parse_size("16x16", "--image-size")
    assert parse_size("341x256") == (341, 256)
