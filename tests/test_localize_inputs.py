"""`transcamp localize` / `eval` refuse inputs that would give wrong poses, in one line, before any work:
a checkpoint file other than the run's, camera matrices that cannot be the images', a pattern leaving
the folder, and `--refine` without a camera (which once aborted the process from a feature thread)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import copy_test_images, tiny_run

from transcamp import cli
from transcamp.errors import TransCampError
from transcamp.localize import check_intrinsics_sizes, list_images, read_intrinsics
from transcamp.posefile import read_poses


@pytest.fixture(scope="module")
def query_folder(tmp_path_factory, synth_scene) -> Path:
    return copy_test_images(tmp_path_factory.mktemp("query"), synth_scene, 4)


def _one_error_line(err: str, *needles: str) -> None:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], lines[0]


def test_a_checkpoint_other_than_the_runs_is_refused(run_dir, query_folder, tmp_path, capsys):
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    shutil.copy(copy / "checkpoint.pt", copy / "other.pt")
    assert cli.main(["localize", "--checkpoint", str(copy / "other.pt"), "--images", str(query_folder),
                     "--out", str(tmp_path / "p.txt"), "--quiet"]) == 2
    _one_error_line(capsys.readouterr().err, "--checkpoint", "other.pt")
    assert not (tmp_path / "p.txt").exists()
    assert cli.main(["eval", "--run", str(copy / "other.pt"), "--out", str(tmp_path / "ev")]) == 2
    _one_error_line(capsys.readouterr().err, "--run", "other.pt")
    assert cli.main(["localize", "--checkpoint", str(copy / "checkpoint.pt"), "--images", str(query_folder),
                     "--out", str(tmp_path / "p.txt"), "--quiet", "--device", "cpu"]) == 0


@pytest.mark.parametrize("rows, needle", [
    ("-500 0 160\n0 -500 120\n0 0 1", "focal lengths"),
    ("0 0 160\n0 0 120\n0 0 1", "focal lengths"),
    ("500 0 160\n0 500 120\n0 0 0", "camera matrix"),
    ("500 0 160\n0 500 120\n0.1 0 1", "camera matrix"),
    ("500 0 160\n0 500 nan\n0 0 1", "finite"),
    ("500 0 160\n0 500 120", "3x3"),
])
def test_intrinsics_that_cannot_be_a_camera_are_refused(tmp_path, rows, needle):
    path = tmp_path / "K.txt"
    path.write_text(rows)
    with pytest.raises(TransCampError, match=needle) as info:
        read_intrinsics(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_one_camera_matrix_is_for_images_of_one_size(tmp_path):
    K = np.array([[300.0, 0, 170], [0, 300, 128], [0, 0, 1]])
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((256, 341, 3), np.uint8))
    check_intrinsics_sizes(K, [tmp_path / "a.png"], "K.txt")
    cv2.imwrite(str(tmp_path / "b.png"), np.zeros((480, 640, 3), np.uint8))
    with pytest.raises(TransCampError, match="2 sizes .*341x256: 1, e.g. a.png.*640x480: 1, e.g. b.png"):
        check_intrinsics_sizes(K, [tmp_path / "a.png", tmp_path / "b.png"], "K.txt")
    big = np.array([[600.0, 0, 640], [0, 600, 480], [0, 0, 1]])  # a K of 1280x960 images
    with pytest.raises(TransCampError, match="principal point .* outside the 341x256 images"):
        check_intrinsics_sizes(big, [tmp_path / "a.png"], "K.txt")


def test_localize_refuses_intrinsics_of_another_image_size(run_dir, query_folder, tmp_path, capsys):
    (tmp_path / "K.txt").write_text("900 0 640\n0 900 480\n0 0 1\n")
    assert cli.main(["localize", "--checkpoint", str(run_dir), "--images", str(query_folder), "--out",
                     str(tmp_path / "p.txt"), "--intrinsics", str(tmp_path / "K.txt"), "--quiet"]) == 2
    _one_error_line(capsys.readouterr().err, "--intrinsics", "principal point")


@pytest.mark.parametrize("pattern", ["../*", "../seq-01/*", "/etc/*"])
def test_glob_stays_inside_the_folder(tmp_path, pattern):
    inner = tmp_path / "images"
    inner.mkdir()
    cv2.imwrite(str(inner / "a.png"), np.zeros((8, 8, 3), np.uint8))
    (tmp_path / "seq-01").mkdir()
    cv2.imwrite(str(tmp_path / "seq-01" / "b.png"), np.zeros((8, 8, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "c.png"), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(TransCampError, match="--glob"):
        list_images(inner, pattern=pattern)
    assert [p.name for p in list_images(inner)] == ["a.png"]


def test_refine_without_intrinsics_takes_the_training_camera(run_dir, query_folder, synth_scene, tmp_path, capsys):
    """The training views' camera, said on stderr, gives the poses of the same K given by hand."""
    assert cli.main(["localize", "--checkpoint", str(run_dir), "--images", str(query_folder), "--out",
                     str(tmp_path / "own.txt"), "--refine", "--quiet", "--device", "cpu"]) == 0
    assert "training views' camera" in capsys.readouterr().err
    assert cli.main(["localize", "--checkpoint", str(run_dir), "--images", str(query_folder), "--out",
                     str(tmp_path / "given.txt"), "--refine", "--quiet", "--device", "cpu",
                     "--intrinsics", str(synth_scene / "intrinsics.txt")]) == 0
    own, given = read_poses(tmp_path / "own.txt"), read_poses(tmp_path / "given.txt")
    assert own.names == given.names
    np.testing.assert_allclose(own.t, given.t, atol=1e-9)
    np.testing.assert_allclose(own.q, given.q, atol=1e-9)


def test_refine_of_images_of_another_size_is_one_line_and_a_clean_exit(run_dir, tmp_path):
    """Refused after the early feature thread has started: the process still exits cleanly (it once
    aborted with 'terminate called without an active exception')."""
    (tmp_path / "q").mkdir()
    for i in range(3):
        cv2.imwrite(str(tmp_path / "q" / f"{i}.png"), np.random.default_rng(i).integers(0, 255, (200, 300, 3),
                                                                                       dtype=np.uint8))
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.run([sys.executable, "-m", "transcamp", "localize", "--checkpoint", str(run_dir), "--images",
                           str(tmp_path / "q"), "--out", str(tmp_path / "p.txt"), "--refine", "--quiet"],
                          capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 2, proc.stderr
    _one_error_line(proc.stderr, "--refine needs --intrinsics for image", "300x200")


def test_localize_follows_the_runs_refine_choice(tmp_path_factory, synth_scene, query_folder, tmp_path, capsys):
    """A run that chose refinement (``localize.refine``, set by `transcamp map`) is refined without
    ``--refine``, and says so; ``--no-refine`` gives the network's poses."""
    run_dir = tiny_run(tmp_path_factory, synth_scene, "transcamp", "localize.refine=true", label="refining")
    args = ["localize", "--checkpoint", str(run_dir), "--images", str(query_folder), "--quiet", "--device", "cpu"]
    assert cli.main([*args, "--out", str(tmp_path / "chosen.txt")]) == 0
    assert "as the run chose" in capsys.readouterr().err
    assert (tmp_path / "chosen_refine.csv").is_file() and (tmp_path / "chosen_raw.txt").is_file()
    assert cli.main([*args, "--out", str(tmp_path / "plain.txt"), "--no-refine"]) == 0
    assert not (tmp_path / "plain_refine.csv").exists()
    plain, raw = read_poses(tmp_path / "plain.txt"), read_poses(tmp_path / "chosen_raw.txt")
    np.testing.assert_allclose(plain.t, raw.t, atol=1e-4)  # (the plain run predicts from the ONNX export)
    assert cli.main([*args, "--out", str(tmp_path / "x.txt"), "--no-refine", "--refine"]) == 2
    assert "--no-refine" in capsys.readouterr().err
