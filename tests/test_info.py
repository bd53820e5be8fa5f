"""`transcamp info` on the real captures and the synthetic scene."""

from __future__ import annotations

import json

import pytest

from transcamp.cli import main


def info(capsys, *args) -> dict:
    assert main(["info", *args]) == 0
    return json.loads(capsys.readouterr().out)


def test_info_fox(shared_data, capsys):
    out = info(capsys, "--format", "nerf", "--root", str(shared_data / "fox"), "--split-every", "4")
    # 67 frames, test = positions 3, 7, ..., 63 -> 16; train 51
    assert out["num_frames"] == 67 and out["splits"] == {"train": 51, "test": 16}
    assert out["units"] == "scene units" and out["has_intrinsics"] and out["image_size"] == [1080, 1920]
    assert out["has_distortion"]  # OPENCV k1, k2, p1, p2
    ext = out["pose_extent"]
    assert len(ext["min"]) == 3 and ext["diagonal"] > 0 and out["skipped"] == 0


def test_info_kitti_and_stairs(shared_data, capsys):
    out = info(capsys, "--format", "kitti", "--root", str(shared_data / "kitti_seq1"))
    assert out["num_frames"] == 51 and out["splits"] == {"train": 41, "test": 10}
    assert out["image_size"] == [1226, 370] and out["units"] == "m"
    assert 55 < out["pose_extent"]["max"][2] < 65  # ~1.2 m per frame along z
    out = info(capsys, "--format", "7scenes", "--root", str(shared_data / "7scenes_sample"), "--scene", "stairs")
    assert out["num_frames"] == 12 and out["splits"] == {"train": 6, "test": 6}
    assert out["sequences"] == {"seq-01": 3, "seq-02": 3, "seq-03": 3, "seq-04": 3}
    assert out["image_size"] == [640, 480] and out["has_intrinsics"]


def test_info_errors(tmp_path, capsys):
    assert main(["info", "--format", "nerf", "--root", str(tmp_path)]) == 2
    assert "no transforms.json" in capsys.readouterr().err


def test_info_synth(request, capsys):
    pytest.importorskip("transcamp.synth")
    root = request.getfixturevalue("synth_scene")
    out = info(capsys, "--format", "7scenes", "--root", str(root))
    assert out["num_frames"] == 72 and out["splits"] == {"train": 48, "test": 24}
    assert len(out["sequences"]) == 3 and out["has_intrinsics"]


def test_info_sees_truncated_images(shared_data, tmp_path, capsys):
    """A JPEG cut in half fails `info` naming it; --skip-unreadable skips (and counts) it."""
    scene = tmp_path / "stairs"
    scene.mkdir()
    for src in (shared_data / "7scenes_sample" / "stairs").rglob("*"):
        dst = scene / src.relative_to(shared_data / "7scenes_sample" / "stairs")
        if src.is_dir():
            dst.mkdir(parents=True, exist_ok=True)
        elif src.name != "frame-000001.color.jpg" or src.parent.name != "seq-02":
            dst.symlink_to(src)
        else:
            dst.write_bytes(src.read_bytes()[: src.stat().st_size // 2])
    assert main(["info", "--format", "7scenes", "--root", str(scene)]) == 2
    err = capsys.readouterr().err
    assert "seq-02/frame-000001.color.jpg is unreadable: the JPEG data ends before its end-of-image marker" in err
    out = info(capsys, "--format", "7scenes", "--root", str(scene), "--skip-unreadable")
    assert out["skipped"] == 1 and out["num_frames"] == 11
