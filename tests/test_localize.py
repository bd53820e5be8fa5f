"""`transcamp localize`: a folder of images, a video, frames without matches, agreement with eval."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from helpers import assert_localize_matches_eval, copy_test_images, tiny_run

from transcamp import cli
from transcamp.errors import TransCampError
from transcamp.evaluate import load_run_dataset
from transcamp.graph.features import feature_arrays
from transcamp.graph.prepare import graph_settings
from transcamp.localize import decode_video, early_features, list_images, localize, read_no_edges
from transcamp.localizer import Localizer
from transcamp.posefile import read_poses
from transcamp.runs import load_run


@pytest.fixture(scope="module")
def query_folder(tmp_path_factory, synth_scene) -> Path:
    """Ten test-sequence images plus a blank one that cannot match anything."""
    folder = copy_test_images(tmp_path_factory.mktemp("query"), synth_scene, 10)
    cv2.imwrite(str(folder / "zz-blank.png"), np.full((256, 341, 3), 128, np.uint8))
    return folder


def test_folder_unordered_and_sequential(run_dir, query_folder, synth_scene, tmp_path, capsys):
    out = tmp_path / "poses.txt"
    K = synth_scene / "intrinsics.txt"
    assert cli.main(["localize", "--checkpoint", str(run_dir), "--images", str(query_folder),
                     "--intrinsics", str(K), "--out", str(out), "--quiet"]) == 0
    assert "unordered" in capsys.readouterr().out
    table = read_poses(out)
    names = sorted(p.name for p in query_folder.iterdir())
    assert table.names == names
    assert np.isfinite(table.t).all() and np.allclose(np.linalg.norm(table.q, axis=1), 1)
    text = out.read_text()
    assert text.startswith("# transcamp localize: run ") and "unordered windows of 4" in text
    assert read_no_edges(out) == ["zz-blank.png"]

    unordered = localize(run_dir / "checkpoint.pt", query_folder, tmp_path / "u.txt", sequential=False, window=3,
                         device="cpu", intrinsics=K, progress=False)
    # similarity windows: one per image, the image first, then two others
    assert [w[0] for w in unordered.windows] == list(range(len(names)))
    assert all(len(set(w)) == 3 for w in unordered.windows)

    seq = tmp_path / "seq.txt"
    result = localize(run_dir / "checkpoint.pt", query_folder, seq, sequential=True, window=3, device="cpu",
                      intrinsics=K, progress=False)
    assert result.mode == "sequential" and result.window == 3
    assert sorted(i for w in result.windows for i in w) == list(range(len(names)))  # a tiling, not neighbours
    assert read_poses(seq).names == names and "zz-blank.png" in read_no_edges(seq)


def test_early_features_are_the_pool_s_and_give_the_same_poses(run_dir, query_folder, synth_scene, tmp_path):
    """The features the command starts before torch loads: the arrays the cache computes itself
    (by frame name), and localize with them writes the poses it writes without; none for a run
    folder that is not one or an input that is not a folder."""
    thread = early_features(run_dir, query_folder)
    done = thread.collect()
    settings = graph_settings(load_run(run_dir).config["graph"])
    assert thread.settings.matches(settings) and set(done) <= {p.name for p in query_folder.iterdir()} and done
    name = sorted(done)[0]
    ref = feature_arrays(settings, query_folder / name, name)
    assert all(np.array_equal(done[name][k], ref[k]) for k in ref if k != "seconds")
    K = synth_scene / "intrinsics.txt"
    plain = localize(run_dir, query_folder, tmp_path / "a.txt", sequential=True, window=3, device="cpu",
                     intrinsics=K, progress=False)
    early = localize(run_dir, query_folder, tmp_path / "b.txt", sequential=True, window=3, device="cpu",
                     intrinsics=K, progress=False, early=early_features(run_dir, query_folder))
    assert np.array_equal(plain.q, early.q) and np.array_equal(plain.t, early.t)
    assert early_features(tmp_path, query_folder) is None and early_features(run_dir, tmp_path / "a.txt") is None


def test_localize_module_does_not_import_torch():
    """`transcamp localize` describes the images while torch loads: its module must not import it."""
    import subprocess
    import sys

    code = "import sys, transcamp.localize; print('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() \
        == "False"


def test_sequential_with_intrinsics_matches_eval(run_dir, synth_scene, tmp_path):
    """Same windows, graphs and features as `transcamp eval` on the test split -> same poses."""
    assert_localize_matches_eval(run_dir, synth_scene, tmp_path)


def test_anchor_geometry_run_localizes_as_it_evaluates(tmp_path_factory, synth_scene, tmp_path):
    """A run that matches each image with its anchors and triangulates from them
    (model.anchor_geometry, anchor_triangulate): localize, whose images come from another folder
    and cache, gives eval's poses."""
    run_dir = tiny_run(tmp_path_factory, synth_scene, "transcamp", "model.anchor=retrieval",
                       "model.anchor_geometry=true", "model.anchor_triangulate=3", "model.anchor_frame=camera",
                       "train.anchor_exclude=1", label="anchor-geometry")
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert ckpt["model_config"]["anchor_geometry"] is True and ckpt["model_config"]["anchor_triangulate"] == 3
    assert_localize_matches_eval(run_dir, synth_scene, tmp_path)


def test_choose_correction_script_scores_each_setting_and_picks_one(tmp_path_factory, synth_scene, capsys):
    """``scripts/choose_correction.py``: one row per (threshold, scale), the start alone (scale 0)
    once and the network as trained as the reference, one of them chosen; a run without anchors
    and a scale outside [0, 1] are refused."""
    import runpy

    run_dir = tiny_run(tmp_path_factory, synth_scene, "transcamp", "model.anchor=retrieval",
                       "model.anchor_geometry=true", "model.anchor_triangulate=3", "model.anchor_frame=camera",
                       "train.anchor_exclude=1", label="anchor-geometry")
    script = Path(__file__).resolve().parents[1] / "scripts" / "choose_correction.py"
    main = runpy.run_path(str(script), run_name="choose_correction")["main"]
    main([str(run_dir), "--scales", "0,0.5,1", "--thresholds", "0,1000"])
    rows = capsys.readouterr().out.splitlines()[-5:]
    assert [tuple(r.split()[:2]) for r in rows] == [("0", "0.00"), ("0", "0.50"), ("0", "1.00"),
                                                   ("1e+03", "0.50"), ("1e+03", "1.00")]
    assert rows[0].split()[2:5] != rows[2].split()[2:5]
    assert rows[3].split()[2:9] == rows[0].split()[2:9]   # a threshold above every shift: the start alone
    assert sum("<- chosen" in r for r in rows) == 1 and rows[2].split()[8] == "2.000"
    with pytest.raises(SystemExit):
        main([str(tiny_run(tmp_path_factory, synth_scene, "transcamp"))])
    with pytest.raises(SystemExit):
        main([str(run_dir), "--scales", "0,2"])
    capsys.readouterr()
    main([str(run_dir), "--ray-sigmas", "0,1"])   # the start alone at each robust-intersection scale
    rows = capsys.readouterr().out.splitlines()
    assert "the start alone" in rows[0] and [r.split()[0] for r in rows[-2:]] == ["0", "1"]


def test_eval_and_localize_take_another_correction_without_training(tmp_path_factory, synth_scene, tmp_path,
                                                                     capsys):
    """``--correction-scale`` / ``--correction-threshold``: eval predicts with the run's correction
    scaled (1: the network as trained, unlike the run's own 0, whose poses are those of the model
    with its scale at 0), records it, and localize says so in its header; a run without anchors
    and a scale outside [0, 1] are refused by name, and so is a threshold where the centre is
    regressed (it has no start to threshold)."""
    import json

    run_dir = tiny_run(tmp_path_factory, synth_scene, "transcamp", "model.anchor=retrieval",
                       "model.anchor_geometry=true", "model.anchor_triangulate=3", "model.anchor_frame=camera",
                       "train.anchor_exclude=1", label="anchor-geometry")
    common = ["eval", "--run", str(run_dir), "--no-graph-plot", "--quiet", "--skip", "1"]
    assert load_run(run_dir).model.correction_scale == 0.0   # synth.yaml's
    assert cli.main(common + ["--out", str(tmp_path / "full"), "--correction-scale", "1"]) == 0
    assert cli.main(common + ["--out", str(tmp_path / "start")]) == 0
    full, start = (read_poses(tmp_path / d / "predictions.txt") for d in ("full", "start"))
    run = load_run(run_dir)
    run.model.correction_scale = 1.0
    frames = load_run_dataset(run)[0].split("test")
    t = Localizer(run).predict(frames, skip=1).t
    assert np.allclose(full.t, t, atol=1e-6) and not np.array_equal(full.t, start.t)
    assert json.loads((tmp_path / "full" / "metrics.json").read_text())["correction"] == {
        "correction_scale": 1.0, "correction_threshold": 0.0}
    out = tmp_path / "loc.txt"
    assert cli.main(["localize", "--checkpoint", str(run_dir), "--images", str(synth_scene / "seq-03"), "--glob",
                     "*.color.png", "--out", str(out), "--quiet", "--correction-threshold", "0.5"]) == 0
    assert "learned correction: scale 0, threshold 0.5" in out.read_text()
    capsys.readouterr()
    assert cli.main(common + ["--correction-scale", "2"]) == 2
    assert "--correction-scale must be in [0, 1]" in capsys.readouterr().err
    plain = tiny_run(tmp_path_factory, synth_scene, "transcamp")
    assert cli.main(["eval", "--run", str(plain), "--quiet", "--correction-scale", "0"]) == 2
    assert "has no anchors" in capsys.readouterr().err
    run.model.regressed_translation = True   # as model.anchor_translation: regressed builds it
    with pytest.raises(TransCampError, match="regresses its centre"):
        run.set_correction(threshold=0.1)
    assert run.set_correction(scale=0.5) == {"correction_scale": 0.5, "correction_threshold": 0.0}


def test_folder_without_intrinsics(run_dir, query_folder, tmp_path):
    out = tmp_path / "noK.txt"
    localize(run_dir, query_folder, out, device="cpu", progress=False)
    assert len(read_poses(out).names) == 11


def _write_video(path: Path, frames: list[Path]) -> None:
    first = cv2.imread(str(frames[0]))
    h, w = first.shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (w, h))
    assert writer.isOpened()
    for f in frames:
        writer.write(cv2.imread(str(f)))
    writer.release()


@pytest.fixture(scope="module")
def video(tmp_path_factory, synth_scene) -> Path:
    path = tmp_path_factory.mktemp("video") / "walk.mp4"
    _write_video(path, sorted((synth_scene / "seq-03").glob("*.color.png"))[:9])
    return path


@pytest.mark.parametrize("decoder", ["pyav", "opencv"])
def test_video_decoding(video, tmp_path, decoder):
    paths = decode_video(video, tmp_path, every=2, backend=decoder)
    assert [p.name for p in paths] == [f"frame-{i:06d}.png" for i in (0, 2, 4, 6, 8)]
    img = cv2.imread(str(paths[0]))
    assert img.shape[0] == 256 and img.shape[1] in (340, 341)  # mp4v may drop the odd column


def test_video_localize(run_dir, video, tmp_path):
    out = tmp_path / "video.txt"
    assert cli.main(["localize", "--checkpoint", str(run_dir), "--images", str(video), "--every", "2",
                     "--out", str(out), "--quiet"]) == 0
    table = read_poses(out)
    assert table.names == [f"walk/frame-{i:06d}.png" for i in (0, 2, 4, 6, 8)]
    assert "sequential windows of 4" in out.read_text()


def test_errors_name_the_argument(run_dir, tmp_path, capsys):
    assert cli.main(["localize", "--checkpoint", str(tmp_path), "--images", str(tmp_path),
                     "--out", str(tmp_path / "p.txt")]) == 2
    assert "--checkpoint" in capsys.readouterr().err
    with pytest.raises(TransCampError, match="--images"):
        list_images(tmp_path)
    bad = tmp_path / "notes.txt"
    bad.write_text("x")
    with pytest.raises(TransCampError, match="--images"):
        localize(run_dir, bad, tmp_path / "p.txt", progress=False)


@pytest.mark.parametrize("decoder", ["opencv", "pyav"])
def test_video_cut_short_says_frames_were_lost(tmp_path, decoder, capsys):
    writer = cv2.VideoWriter(str(tmp_path / "v.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    rng = np.random.default_rng(0)
    for _ in range(12):
        writer.write(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    writer.release()
    data = (tmp_path / "v.avi").read_bytes()
    (tmp_path / "cut.avi").write_bytes(data[: len(data) // 2])
    paths = decode_video(tmp_path / "cut.avi", tmp_path / "out", backend=decoder)
    err = capsys.readouterr().err
    assert 0 < len(paths) < 12 and f"decoded {len(paths)} of the 12 frames" in err
    decode_video(tmp_path / "v.avi", tmp_path / "full", backend=decoder)
    assert "cut short" not in capsys.readouterr().err
