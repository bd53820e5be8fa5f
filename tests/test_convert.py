"""`transcamp convert`: peer outputs rewritten as poses files that score exactly as the original."""

from __future__ import annotations

import json

import numpy as np
from test_formats import CENTRE, NAME, R_C2W, assert_known_pose, quat_matrix, write_hloc, write_kapture, write_tum

from transcamp.cli import main
from transcamp.posefile import read_poses


def test_convert_hloc_to_poses(tmp_path, capsys):
    src = write_hloc(tmp_path / "results.txt")
    out = tmp_path / "sub" / "poses.txt"
    assert main(["convert", "--in", str(src), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"wrote 2 poses to {out}" in printed and "as hloc" in printed
    text = out.read_text()
    assert text.startswith(f"# converted by transcamp convert from {src}\n# read as hloc: `name qw qx qy qz tx ty tz`")
    table = read_poses(out)
    assert_known_pose(table)
    # the converted file scores exactly as the original against it
    assert main(["score", "--pred", str(src), "--gt", str(out), "--out", str(tmp_path / "score")]) == 0
    m = json.loads((tmp_path / "score/metrics.json").read_text())
    assert m["num_predicted"] == 2 and m["max_translation_error"] < 1e-12 and m["max_rotation_error_deg"] < 1e-6


def test_convert_folder_formats_and_w_last(tmp_path):
    out = tmp_path / "k.txt"
    assert main(["convert", "--in", str(write_kapture(tmp_path / "kapture")), "--out", str(out)]) == 0
    assert read_poses(out).names == ["query/q0.jpg", "query/q1.jpg"]
    assert main(["convert", "--in", str(write_tum(tmp_path / "gt.txt")), "--format", "tum", "--out", str(out)]) == 0
    table = read_poses(out)
    i = table.index()["1305031102.175304"]
    assert np.allclose(quat_matrix(table.q[i]), R_C2W, atol=1e-12) and np.allclose(table.t[i], CENTRE, atol=0)


def test_convert_errors(tmp_path, capsys):
    src = write_hloc(tmp_path / "results.txt")
    (tmp_path / "folder").mkdir()
    assert main(["convert", "--in", str(src), "--out", str(tmp_path / "folder")]) == 2
    assert "--out " in (err := capsys.readouterr().err) and "is a folder" in err
    assert main(["convert", "--in", str(src), "--out", str(src)]) == 2
    assert "is the input file" in capsys.readouterr().err
    assert src.read_text().startswith(NAME)  # untouched
    assert main(["convert", "--in", str(src), "--format", "ace", "--out", str(tmp_path / "o.txt")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("transcamp convert: error: ace: ") and "it looks like hloc" in err and "--format hloc" in err
    assert not (tmp_path / "o.txt").exists()
    ambiguous = tmp_path / "a.txt"
    ambiguous.write_text("a.png 0 0 0 1 0 0 0\n")
    assert main(["convert", "--in", str(ambiguous), "--out", str(tmp_path / "o.txt")]) == 2
    assert "could be poses or hloc" in capsys.readouterr().err
    spaced = tmp_path / "s.txt"
    spaced.write_text("# timestamp tx ty tz qx qy qz qw\n1.0 0 0 0 0 0 0 1\n")
    (tmp_path / "blocker").write_text("")
    assert main(["convert", "--in", str(spaced), "--out", str(tmp_path / "blocker" / "o.txt")]) == 2
    assert "cannot write" in capsys.readouterr().err


def test_help_lists_convert(capsys):
    assert main([]) == 0
    assert "convert" in capsys.readouterr().out


def test_convert_headerless_tum_by_its_extension(tmp_path, capsys):
    """A `.tum` extension decides a TUM file without its header comment (otherwise poses or tum)."""
    lines = write_tum(tmp_path / "gt.txt").read_text().splitlines()[2:]
    (tmp_path / "traj.tum").write_text("\n".join(lines) + "\n")
    out = tmp_path / "poses.txt"
    assert main(["convert", "--in", str(tmp_path / "traj.tum"), "--out", str(out)]) == 0
    assert "as tum" in capsys.readouterr().out
    table = read_poses(out)
    i = table.index()["1305031102.175304"]
    assert np.allclose(quat_matrix(table.q[i]), R_C2W, atol=1e-12) and np.allclose(table.t[i], CENTRE, atol=0)
