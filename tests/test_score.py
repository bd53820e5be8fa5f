"""`transcamp score` on a real 7Scenes trajectory perturbed by known amounts."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from transcamp.cli import main
from transcamp.posefile import read_pose_csv, write_poses
from transcamp.poses import axis_angle_to_quat, qt_to_matrix, quat_inverse, quat_multiply, quat_to_matrix

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def scene(shared_data, tmp_path_factory):
    """GT = chess test poses; pred = GT with frames 0..N/2 off by 3 deg / 0.1 m, the rest by 1 deg /
    0.02 m, each in a random direction; 7 frames dropped, 2 unknown frames added, 3 unnormalised."""
    gt = read_pose_csv(shared_data / "poses_only/7scenes/chess_test.csv")
    d = tmp_path_factory.mktemp("score")
    write_poses(d / "gt.txt", gt.names, gt.q, gt.t)
    n = len(gt)
    gen = torch.Generator().manual_seed(0)
    angle = torch.where(torch.arange(n) < n // 2, 3.0, 1.0).double()
    shift = torch.where(torch.arange(n) < n // 2, 0.1, 0.02).double()
    axis = torch.randn((n, 3), generator=gen, dtype=torch.float64)
    direction = torch.randn((n, 3), generator=gen, dtype=torch.float64)
    direction = direction / direction.norm(dim=-1, keepdim=True)
    q_pred = quat_multiply(torch.from_numpy(gt.q), axis_angle_to_quat(axis, torch.deg2rad(angle))).numpy()
    t_pred = gt.t + (direction * shift[:, None]).numpy()
    keep = np.ones(n, dtype=bool)
    keep[[0, 10, 500, 1200, 1500, 1999, 1998]] = False   # 3 from the 3-degree half, 4 from the other
    names = [m for m, k in zip(gt.names, keep) if k] + ["chess/seq-99/frame-000000.color.png", "other.png"]
    q = np.vstack([q_pred[keep], [[1, 0, 0, 0], [1, 0, 0, 0]]])
    t = np.vstack([t_pred[keep], [[0, 0, 0], [0, 0, 0]]])
    write_poses(d / "pred.txt", names, q, t)
    lines = (d / "pred.txt").read_text().splitlines()
    for i in (1, 2, 3):   # scale three quaternions by 1.5 (same rotation, not unit)
        f = lines[i].split()
        f[4:] = [repr(float(v) * 1.5) for v in f[4:]]
        lines[i] = " ".join(f)
    (d / "pred.txt").write_text("\n".join(lines) + "\n")
    return d, n


def test_score_exact_errors_recall_and_outputs(scene, capsys):
    d, n = scene
    rc = main(["score", "--pred", str(d / "pred.txt"), "--gt", str(d / "gt.txt"), "--out", str(d / "out"),
               "--thresholds", "0.05m,5deg;0.15m,2deg;15cm,5deg;0.01m,10deg"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    m = json.loads((d / "out/metrics.json").read_text())
    assert (m["num_frames"], m["num_predicted"], m["num_missing"], m["num_ignored"]) == (n, n - 7, 7, 2)
    assert m["num_normalized_pred"] == 3 and m["num_normalized_gt"] == 0
    half = n // 2
    predicted_3deg, predicted_1deg = half - 3, n - half - 4
    # sorted errors: 996 frames at 1 deg / 0.02 m, then 997 at 3 deg / 0.1 m, then 7 infinite
    assert m["median_rotation_error_deg"] == pytest.approx(3.0, abs=1e-6)
    assert m["median_translation_error"] == pytest.approx(0.1, abs=1e-6)
    mean_rot = (3.0 * predicted_3deg + 1.0 * predicted_1deg) / (n - 7)
    assert m["mean_rotation_error_deg"] == pytest.approx(mean_rot, abs=1e-6)
    mean_trans = (0.1 * predicted_3deg + 0.02 * predicted_1deg) / (n - 7)
    assert m["mean_translation_error"] == pytest.approx(mean_trans, abs=1e-9)
    assert m["max_rotation_error_deg"] == pytest.approx(3.0, abs=1e-6)
    assert m["recall"] == {"0.05m_5deg": predicted_1deg / n, "0.15m_2deg": predicted_1deg / n,
                           "0.15m_5deg": (n - 7) / n, "0.01m_10deg": 0.0}
    assert "ignored 2 prediction(s)" in err
    assert "normalised 3 non-unit quaternion(s) on line(s) 2 (|q|=1.5)" in err
    assert "missing (failures)       7" in out and "3 in predictions" in out
    assert "  0.15 m, 5 deg" in out and "99.7 %" in out
    for f in ("cdf.png", "trajectory.png"):
        assert (d / "out" / f).read_bytes()[:4] == b"\x89PNG"
    rows = (d / "out/per_frame.csv").read_text().splitlines()
    assert rows[0] == "name,translation_error,rotation_error_deg,missing"
    assert rows[1].startswith("chess/seq-03/frame-000000.color.png,nan,nan,1")
    assert len(rows) == n + 1


def test_score_without_out_prints_only(scene, capsys, tmp_path, monkeypatch):
    d, _ = scene
    monkeypatch.chdir(tmp_path)
    assert main(["score", "--pred", str(d / "gt.txt"), "--gt", str(d / "gt.txt")]) == 0
    out = capsys.readouterr().out
    assert "translation [m]" in out and "100.0 %" in out
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("line,message", [
    ("bad.png 1 2 3 0 0 0 0", "pred.txt:3: quaternion has zero norm"),
    ("bad.png 1 2 nan 1 0 0 0", "pred.txt:3: tz is not finite"),
    ("bad.png 1 2 3 1 0 0", "pred.txt:3: expected 8 fields"),
])
def test_malformed_prediction_names_file_and_line(scene, tmp_path, capsys, line, message):
    d, _ = scene
    pred = tmp_path / "pred.txt"
    pred.write_text("# header\nchess/seq-03/frame-000001.color.png 0 0 0 1 0 0 0\n" + line + "\n")
    assert main(["score", "--pred", str(pred), "--gt", str(d / "gt.txt"), "--pred-format", "poses"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("transcamp score: error: ") and message in err


def test_bad_arguments(scene, tmp_path, capsys):
    d, _ = scene
    assert main(["score", "--pred", str(tmp_path / "none.txt"), "--gt", str(d / "gt.txt")]) == 2
    assert "none.txt: no such file" in capsys.readouterr().err
    gt = str(d / "gt.txt")
    assert main(["score", "--pred", gt, "--gt", gt, "--thresholds", "5deg"]) == 2
    assert "--thresholds: cannot parse '5deg'" in capsys.readouterr().err
    other = tmp_path / "other.txt"
    other.write_text("x.png 0 0 0 1 0 0 0\n")
    assert main(["score", "--pred", str(other), "--gt", str(d / "gt.txt"), "--pred-format", "poses"]) == 2
    assert "no predicted frame name matches" in capsys.readouterr().err
    # without a header line, an identity pose reads the same in poses and hloc order: auto asks
    assert main(["score", "--pred", str(other), "--gt", str(d / "gt.txt")]) == 2
    err = capsys.readouterr().err
    assert "could be poses or hloc" in err and "pass --pred-format poses" in err


def test_console_script(scene):
    d, _ = scene
    exe = Path(sys.executable).parent / "transcamp"
    if not exe.exists():
        pytest.skip(f"console script not installed next to {sys.executable}")
    res = subprocess.run([str(exe), "score", "--pred", str(d / "pred.txt"), "--gt", str(d / "gt.txt"),
                          "--thresholds", "0.05m,5deg"],
                         capture_output=True, text=True, timeout=120, cwd=REPO)
    assert res.returncode == 0, res.stderr
    assert "median" in res.stdout and "0.05 m, 5 deg" in res.stdout
    assert math.isclose(float(res.stdout.split("rotation [deg]")[1].split()[0]), 3.0)


# --------------------------------------------------------------------------- peer formats, BOM, names, --out


def known_poses(n=4):
    """n camera-to-world poses along a short path (no shared data needed)."""
    gen = torch.Generator().manual_seed(3)
    axis = torch.randn((n, 3), generator=gen, dtype=torch.float64)
    q = axis_angle_to_quat(axis, torch.full((n,), 0.4, dtype=torch.float64)).numpy()
    t = np.stack([[0.3 * i, -1.0 + 0.1 * i, 2.0] for i in range(n)])
    names = [f"seq-01/frame-{i:06d}.color.png" for i in range(n)]
    return names, q, t


def test_score_hloc_predictions_against_7scenes_folder(tmp_path, capsys):
    """Both sides in their own format and convention: hloc world-to-camera vs 7-Scenes pose.txt."""
    names, q, t = known_poses()
    seq = tmp_path / "chess" / "seq-01"
    seq.mkdir(parents=True)
    for name, T in zip(names, qt_to_matrix(q, t)):
        (seq / name.split("/")[1].replace(".color.png", ".pose.txt")).write_text(
            "".join("\t".join(repr(float(v)) for v in row) + "\t\n" for row in T))
    q_w2c = quat_inverse(q)
    t_w2c = -np.einsum("nij,nj->ni", quat_to_matrix(q_w2c), t)
    lines = [f"{n} {' '.join(map(str, a.tolist()))} {' '.join(map(str, b.tolist()))}"
             for n, a, b in zip(names[1:], q_w2c[1:], t_w2c[1:])]
    (tmp_path / "results.txt").write_text("\n".join(lines) + "\n")
    rc = main(["score", "--pred", str(tmp_path / "results.txt"), "--gt", str(tmp_path / "chess"),
               "--out", str(tmp_path / "out")])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "results.txt (hloc) vs" in out and "chess (7scenes)" in out
    m = json.loads((tmp_path / "out/metrics.json").read_text())
    assert (m["num_frames"], m["num_predicted"], m["num_missing"]) == (4, 3, 1)
    assert m["max_translation_error"] < 1e-9 and m["max_rotation_error_deg"] < 1e-6
    # the same file read as world-to-camera the wrong way round gives large errors
    assert main(["score", "--pred", str(tmp_path / "results.txt"), "--gt", str(tmp_path / "chess"),
                 "--pred-format", "poses"]) == 0
    out, err = capsys.readouterr()
    assert "read as poses; it looks like hloc" in err


def test_bom_keeps_the_first_frame(tmp_path, capsys):
    names, q, t = known_poses()
    write_poses(tmp_path / "gt.txt", names, q, t)
    write_poses(tmp_path / "pred.txt", names, q, t)
    (tmp_path / "pred.txt").write_bytes(b"\xef\xbb\xbf" + (tmp_path / "pred.txt").read_bytes())
    assert main(["score", "--pred", str(tmp_path / "pred.txt"), "--gt", str(tmp_path / "gt.txt"),
                 "--out", str(tmp_path / "out")]) == 0
    m = json.loads((tmp_path / "out/metrics.json").read_text())
    assert (m["num_predicted"], m["num_missing"], m["num_ignored"]) == (4, 0, 0)
    assert "warning" not in capsys.readouterr().err


def test_names_differing_in_unicode_normalisation_are_named(tmp_path, capsys):
    names, q, t = known_poses()
    names[0] = "caf\u00e9/frame-000000.png"  # NFC
    pred_names = list(names)
    pred_names[0] = "cafe\u0301/frame-000000.png"  # NFD: looks identical
    write_poses(tmp_path / "gt.txt", names, q, t)
    write_poses(tmp_path / "pred.txt", pred_names, q, t)
    assert main(["score", "--pred", str(tmp_path / "pred.txt"), "--gt", str(tmp_path / "gt.txt")]) == 0
    err = capsys.readouterr().err
    assert "ignored 1 prediction(s)" in err
    assert "1 predicted name(s) differ from a ground-truth name only in Unicode normalisation" in err
    assert "'cafe\\u0301/frame-000000.png' vs 'caf\\xe9/frame-000000.png'" in err
    write_poses(tmp_path / "pred1.txt", pred_names[:1], q[:1], t[:1])
    assert main(["score", "--pred", str(tmp_path / "pred1.txt"), "--gt", str(tmp_path / "gt.txt")]) == 2
    err = capsys.readouterr().err
    assert "no predicted frame name matches" in err and "only in Unicode normalisation" in err


def test_out_that_is_a_file_is_refused_first(tmp_path, capsys):
    (tmp_path / "taken").write_text("x\n")
    rc = main(["score", "--pred", str(tmp_path / "missing.txt"), "--gt", str(tmp_path / "missing.txt"),
               "--out", str(tmp_path / "taken")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1
    assert err.startswith("transcamp score: error: --out ") and "taken: is a file, expected a folder" in err


# --------------------------------------------------------------------------- peers' rules


def write_scene_folder(scene: Path, train=(2, 3), test=(1, 4), frames=3) -> tuple[list[str], np.ndarray, np.ndarray]:
    """A 7-Scenes scene folder (pose files and split files only): the names, q and t of every frame."""
    names, q, t = [], [], []
    for s in sorted(train + test):
        n_s, q_s, t_s = known_poses(frames)
        (scene / f"seq-{s:02d}").mkdir(parents=True)
        for name, T, qi, ti in zip(n_s, qt_to_matrix(q_s, t_s + s), q_s, t_s + s):
            name = name.replace("seq-01", f"seq-{s:02d}")
            (scene / name.replace(".color.png", ".pose.txt")).write_text(
                "".join(" ".join(repr(float(v)) for v in row) + "\n" for row in T))
            names.append(name)
            q.append(qi)
            t.append(ti)
    (scene / "TrainSplit.txt").write_text("".join(f"sequence{s}\n" for s in train))
    (scene / "TestSplit.txt").write_text("".join(f"sequence{s}\n" for s in test))
    return names, np.array(q), np.array(t)


def test_7scenes_scene_folder_is_scored_on_its_test_split(tmp_path, capsys):
    """A perfect prediction of the test split scores 0 error and 100 % recall (not a median of inf and
    50 % with the training sequences counted as failures), and the output says which split was scored."""
    names, q, t = write_scene_folder(tmp_path / "stairs")
    test = [i for i, n in enumerate(names) if n.startswith(("seq-01", "seq-04"))]
    write_poses(tmp_path / "pred.txt", [names[i] for i in test], q[test], t[test])
    args = ["score", "--pred", str(tmp_path / "pred.txt"), "--gt", str(tmp_path / "stairs")]
    assert main(args + ["--out", str(tmp_path / "out")]) == 0
    out, err = capsys.readouterr()
    assert "scored on the test split (TestSplit.txt: seq-01, seq-04): 6 of 12 ground-truth frames" in out
    m = json.loads((tmp_path / "out/metrics.json").read_text())
    assert (m["num_frames"], m["num_missing"], m["split"]) == (6, 0, "test")
    assert m["median_translation_error"] < 1e-9 and m["recall"]["0.05m_5deg"] == 1.0
    assert main(args + ["--split", "all"]) == 0
    out = capsys.readouterr().out
    assert "frames in ground truth   12" in out and "missing (failures)       6" in out and "--split all" in out
    assert main(args + ["--split", "train"]) == 2
    assert "every prediction is of a frame outside the train split" in capsys.readouterr().err
    write_poses(tmp_path / "all.txt", names, q, t)  # predictions of training frames are left out, and said so
    assert main(["score", "--pred", str(tmp_path / "all.txt"), "--gt", str(tmp_path / "stairs")]) == 0
    out, err = capsys.readouterr()
    assert "6 prediction(s) of other frames left out" in out and "ignored (not in GT)      0" in out
    assert "ignored" not in err
    assert main(["score", "--pred", str(tmp_path / "all.txt"), "--gt", str(tmp_path / "all.txt"),
                 "--split", "test"]) == 2
    assert "--split test: " in capsys.readouterr().err


def test_7scenes_sample_perfect_test_prediction(shared_data, tmp_path, capsys):
    from transcamp.formats import read_table

    table, _ = read_table(shared_data / "7scenes_sample/stairs")
    test = [i for i, s in enumerate(table.extra["split"]) if s == "test"]
    write_poses(tmp_path / "pred.txt", [table.names[i] for i in test], table.q[test], table.t[test])
    assert main(["score", "--pred", str(tmp_path / "pred.txt"), "--gt", str(shared_data / "7scenes_sample/stairs"),
                 "--out", str(tmp_path / "out")]) == 0
    m = json.loads((tmp_path / "out/metrics.json").read_text())
    assert (m["num_frames"], m["num_missing"]) == (6, 0) and m["median_translation_error"] == 0.0
    assert "scored on the test split (TestSplit.txt: seq-01, seq-04)" in capsys.readouterr().out


def write_kitti_lines(path: Path, t) -> Path:
    path.write_text("".join(f"1 0 0 {x!r} 0 1 0 0 0 0 1 {0.5 * x!r}\n" for x in t))
    return path


def test_kitti_lengths_must_match(tmp_path, capsys):
    """KITTI frames are their line numbers: a prediction one line short is refused with both counts
    (as evo refuses it), instead of every later frame being scored against the next one's pose."""
    gt = write_kitti_lines(tmp_path / "06.txt", [1.2 * i for i in range(5)])
    pred = write_kitti_lines(tmp_path / "pred.txt", [1.2 * i for i in range(5) if i != 2])
    assert main(["score", "--pred", str(pred), "--gt", str(gt)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pred.txt: 4 KITTI poses but" in err and "06.txt has 5" in err
    assert main(["score", "--pred", str(gt), "--gt", str(gt), "--out", str(tmp_path / "out")]) == 0
    assert json.loads((tmp_path / "out/metrics.json").read_text())["num_predicted"] == 5


def test_associate_is_one_to_one_nearest_first():
    from transcamp.score import associate

    # 1.003 is nearest to 1.002 and takes it; 1.000 would have to share it, so it stays unpaired
    pred, gt = associate([1.000, 1.003, 2.0], [1.002, 1.012, 2.0105, 2.009])
    assert pred.tolist() == [1, 2] and gt.tolist() == [0, 3]
    pred, gt = associate([0.0, 0.004], [0.002])  # a tie goes to the earlier prediction
    assert (pred.tolist(), gt.tolist()) == ([0], [0])
    assert associate([5.0], [5.02], 0.01)[0].size == 0 and associate([5.0], [5.02], 0.03)[0].size == 1


def test_tum_trajectory_is_associated_by_timestamp(shared_data, tmp_path, capsys):
    """A 30 Hz SLAM-like trajectory against the 100 Hz TUM ground truth: timestamps 3 ms off every
    ground-truth stamp (7.7 ms apart at least), so no name matches; associated within --t-max-diff,
    it scores exactly."""
    gt_path = shared_data / "poses_only/tum/freiburg1_xyz-groundtruth.txt"
    raw = np.loadtxt(gt_path)
    picked = raw[::3].copy()
    picked[:, 0] += 0.003
    lines = [f"{r[0]:.6f} " + " ".join(repr(float(v)) for v in r[1:]) for r in picked]
    pred = tmp_path / "traj.tum"
    pred.write_text("\n".join(lines) + "\n")
    args = ["score", "--pred", str(pred), "--gt", str(gt_path)]
    assert main(args + ["--out", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert f"associated {len(picked)} of {len(picked)} predicted timestamps with ground truth ({len(raw)} poses) " \
           "within 0.01 s" in out
    m = json.loads((tmp_path / "out/metrics.json").read_text())
    assert (m["num_frames"], m["num_predicted"], m["num_missing"]) == (len(picked), len(picked), 0)
    assert m["max_translation_error"] < 1e-12 and m["association"]["associated"] == len(picked)
    assert main(args + ["--t-max-diff", "0.002"]) == 2
    assert "no predicted timestamp is within --t-max-diff 0.002 s" in capsys.readouterr().err
    assert main(args + ["--t-max-diff", "nan"]) == 2
    assert "--t-max-diff: expected seconds >= 0" in capsys.readouterr().err


def test_tum_unassociated_predictions_are_counted(tmp_path, capsys):
    gt = tmp_path / "gt.txt"
    gt.write_text("# timestamp tx ty tz qx qy qz qw\n" + "".join(f"{10 + 0.01 * i:.2f} {i} 0 0 0 0 0 1\n"
                                                              for i in range(10)))
    pred = tmp_path / "pred.tum"
    pred.write_text("10.001 0 0 0 0 0 0 1\n10.052 5 0 0 0 0 0 1\n11.5 0 0 0 0 0 0 1\n")
    assert main(["score", "--pred", str(pred), "--gt", str(gt), "--t-max-diff", "0.005"]) == 0
    out, err = capsys.readouterr()
    assert "associated 2 of 3 predicted timestamps with ground truth (10 poses) within 0.005 s" in out
    assert "ignored (not in GT)      1" in out and "ignored 1 prediction(s) with no ground-truth timestamp" in err
    assert "100.0 %" in out
    names, q, t = known_poses()
    write_poses(tmp_path / "p.txt", names, q, t)
    assert main(["score", "--pred", str(tmp_path / "p.txt"), "--gt", str(tmp_path / "p.txt"),
                 "--t-max-diff", "0.1"]) == 2
    assert "--t-max-diff: applies to TUM trajectories on both sides" in capsys.readouterr().err
