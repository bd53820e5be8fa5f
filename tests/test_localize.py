"""`transcamp localize`: a folder of images, a video, frames without matches, agreement with eval."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from helpers import assert_localize_matches_eval, tiny_run

from transcamp import cli
from transcamp.errors import TransCampError
from transcamp.localize import decode_video, list_images, localize, read_no_edges
from transcamp.posefile import read_poses


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, synth_scene) -> Path:
    return tiny_run(tmp_path_factory, synth_scene)


@pytest.fixture(scope="module")
def query_folder(tmp_path_factory, synth_scene) -> Path:
    """Ten test-sequence images plus a blank one that cannot match anything."""
    folder = tmp_path_factory.mktemp("query")
    for src in sorted((synth_scene / "seq-03").glob("*.color.png"))[:10]:
        shutil.copy(src, folder / src.name.replace(".color", ""))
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


def test_anchor_start_script_scores_the_network_and_its_start(tmp_path_factory, synth_scene, capsys):
    """``scripts/anchor_start.py``: the run as trained, then with its correction switched off."""
    import runpy

    run_dir = tiny_run(tmp_path_factory, synth_scene, "transcamp", "model.anchor=retrieval",
                       "model.anchor_geometry=true", "model.anchor_triangulate=3", "model.anchor_frame=camera",
                       "train.anchor_exclude=1", label="anchor-geometry")
    script = Path(__file__).resolve().parents[1] / "scripts" / "anchor_start.py"
    runpy.run_path(str(script), run_name="anchor_start")["main"]([str(run_dir)])
    rows = capsys.readouterr().out.splitlines()
    assert rows[1].startswith("network") and rows[2].startswith("start (correction off)") and rows[1] != rows[2]
    with pytest.raises(SystemExit):
        runpy.run_path(str(script), run_name="anchor_start")["main"]([str(tiny_run(tmp_path_factory, synth_scene,
                                                                                  "transcamp"))])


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
