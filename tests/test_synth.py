"""The synthetic scene: layout, determinism, geometry, SIFT-friendliness and the CLI."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from transcamp import synth
from transcamp.cli import main
from transcamp.errors import TransCampError
from transcamp.poses import is_rotation


def _pose(path):
    return np.loadtxt(path)


def test_layout(synth_scene):
    assert (synth_scene / "TrainSplit.txt").read_text().split() == ["sequence1", "sequence2"]
    assert (synth_scene / "TestSplit.txt").read_text().split() == ["sequence3"]
    K = np.loadtxt(synth_scene / "intrinsics.txt")
    np.testing.assert_allclose(K, synth.intrinsics(341, 256), atol=1e-5)
    meta = json.loads((synth_scene / "synth.json").read_text())
    assert meta["seed"] == 0 and meta["units"] == "m" and (meta["width"], meta["height"]) == (341, 256)
    assert (synth_scene / "README.txt").exists()
    for s in (1, 2, 3):
        seq = synth_scene / f"seq-{s:02d}"
        assert len(list(seq.glob("*.color.png"))) == 24
        assert len(list(seq.glob("*.pose.txt"))) == 24
        assert len(list(seq.glob("*.depth.png"))) == 24
    img = cv2.imread(str(synth_scene / "seq-01" / "frame-000000.color.png"), cv2.IMREAD_UNCHANGED)
    assert img.shape == (256, 341, 3) and img.dtype == np.uint8 and img.std() > 20
    depth = cv2.imread(str(synth_scene / "seq-01" / "frame-000000.depth.png"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and depth.shape == (256, 341) and depth.min() > 0


def test_poses_are_rigid_inside_the_room_and_smooth(synth_scene):
    for s in (1, 2, 3):
        T = np.stack([_pose(synth_scene / f"seq-{s:02d}" / f"frame-{i:06d}.pose.txt") for i in range(24)])
        assert T.shape == (24, 4, 4)
        np.testing.assert_allclose(T[:, 3], np.tile([0, 0, 0, 1.0], (24, 1)))
        assert bool(is_rotation(T[:, :3, :3], 1e-6).all())
        c = T[:, :3, 3]
        assert np.all(c > 0.5) and np.all(c < np.array(synth.ROOM) - 0.5)
        assert np.all(np.linalg.norm(np.diff(c, axis=0), axis=1) < 0.04)
        cos = (np.einsum("nij,nij->n", T[:-1, :3, :3], T[1:, :3, :3]) - 1) / 2
        assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 2.5


def test_test_sequences_revisit_training_views():
    """Test cameras pass close to training cameras with similar viewing directions (as in 7Scenes)."""
    train = np.concatenate([synth.trajectory(0, s, 100, num_train=3) for s in range(3)])
    test = synth.trajectory(0, 3, 100, num_train=3)
    angles, dists = [], []
    for T in test:
        cos = (np.einsum("ij,nij->n", T[:3, :3], train[:, :3, :3]) - 1) / 2
        ang = np.degrees(np.arccos(np.clip(cos, -1, 1)))
        dist = np.linalg.norm(train[:, :3, 3] - T[:3, 3], axis=1)
        near = dist < 0.3
        dists.append(dist.min())
        angles.append(ang[near].min() if near.any() else 180.0)
    assert np.median(dists) < 0.15
    assert np.median(angles) < 15.0


def test_same_seed_same_bytes_other_seed_differs(tmp_path):
    kw = dict(num_sequences=2, frames_per_sequence=2, test_sequences=1, size=(64, 48))
    a = synth.synthesize(tmp_path / "a", seed=0, **kw)
    synth._build_scene_cached.cache_clear()   # rebuild the scene and its textures from scratch
    b = synth.synthesize(tmp_path / "b", seed=0, **kw)
    c = synth.synthesize(tmp_path / "c", seed=1, **kw)
    names = sorted(p.relative_to(a).as_posix() for p in a.rglob("*")
                   if p.is_file() and p.name != "synth.json")
    assert len(names) == 2 * 2 * 3 + 4
    for n in names:
        assert (a / n).read_bytes() == (b / n).read_bytes(), n
    img = "seq-01/frame-000000.color.png"
    assert (a / img).read_bytes() != (c / img).read_bytes()
    pose = "seq-01/frame-000000.pose.txt"
    assert (a / pose).read_bytes() != (c / pose).read_bytes()


def test_parallel_rendering_writes_the_same_files(tmp_path, monkeypatch):
    monkeypatch.setattr(synth, "RENDER_CHUNK", 2)  # 3 sequences x 3 frames: 6 tasks over 2 processes
    kw = dict(seed=0, num_sequences=3, frames_per_sequence=3, test_sequences=1, size=(64, 48))
    a = synth.synthesize(tmp_path / "a", workers=1, **kw)
    b = synth.synthesize(tmp_path / "b", workers=2, **kw)
    names = sorted(p.relative_to(a).as_posix() for p in a.rglob("*") if p.is_file() and p.name != "synth.json")
    assert len(names) == 3 * 3 * 3 + 4
    assert names == sorted(p.relative_to(b).as_posix() for p in b.rglob("*") if p.is_file() and p.name != "synth.json")
    for n in names:
        assert (a / n).read_bytes() == (b / n).read_bytes(), n
    with pytest.raises(TransCampError, match="--workers"):
        synth.synthesize(tmp_path / "c", workers=-1, **kw)


def test_depth_is_consistent_between_frames(synth_scene):
    """Backproject frame i's depth, move it into frame j with the poses, compare with j's depth."""
    K = np.loadtxt(synth_scene / "intrinsics.txt")
    seq = synth_scene / "seq-02"
    for i, j in ((0, 4), (10, 16)):
        Ti, Tj = _pose(seq / f"frame-{i:06d}.pose.txt"), _pose(seq / f"frame-{j:06d}.pose.txt")
        di = cv2.imread(str(seq / f"frame-{i:06d}.depth.png"), cv2.IMREAD_UNCHANGED) / 1000.0
        dj = cv2.imread(str(seq / f"frame-{j:06d}.depth.png"), cv2.IMREAD_UNCHANGED) / 1000.0
        h, w = di.shape
        u, v = np.meshgrid(np.arange(w), np.arange(h))
        rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(di)], -1)
        cam = rays * di[..., None]
        world = cam.reshape(-1, 3) @ Ti[:3, :3].T + Ti[:3, 3]
        in_j = (world - Tj[:3, 3]) @ Tj[:3, :3]
        uj = np.round(in_j[:, 0] / in_j[:, 2] * K[0, 0] + K[0, 2]).astype(int)
        vj = np.round(in_j[:, 1] / in_j[:, 2] * K[1, 1] + K[1, 2]).astype(int)
        ok = (in_j[:, 2] > 0) & (uj >= 0) & (uj < w) & (vj >= 0) & (vj < h)
        assert ok.mean() > 0.5
        err = np.abs(dj[vj[ok], uj[ok]] - in_j[ok, 2])
        assert np.median(err) < 0.005
        assert np.mean(err < 0.03) > 0.9


def test_projected_face_points_show_their_face():
    """Project points of every box and room face; where not occluded, that face is rendered there."""
    scene = synth.build_scene(0)
    K = synth.intrinsics(341, 256)
    lo = [np.zeros(3)] * 6 + [b.lo for b in scene.boxes for _ in range(6)]
    hi = [np.array(synth.ROOM)] * 6 + [b.hi for b in scene.boxes for _ in range(6)]
    grid = np.linspace(0.1, 0.9, 5)
    points, faces = [], []
    for f in range(scene.num_faces):
        axis, side = (f % 6) // 2, f % 2
        a, b = [k for k in range(3) if k != axis]
        for ga in grid:
            for gb in grid:
                p = lo[f].copy()
                p[axis] = hi[f][axis] if side else lo[f][axis]
                p[a] += ga * (hi[f][a] - lo[f][a])
                p[b] += gb * (hi[f][b] - lo[f][b])
                points.append(p)
                faces.append(f)
    points, faces = np.array(points), np.array(faces)
    seen, checked, visible = set(), 0, 0
    poses = np.concatenate([synth.trajectory(0, s, 60, num_train=3)[::12] for s in range(3)])
    for pose in poses:
        r = synth.render(scene, K, pose, 341, 256)
        ray = points - pose[:3, 3]
        x = ray @ pose[:3, :3]
        z = np.maximum(x[:, 2], 1e-9)
        u = np.round(K[0, 0] * x[:, 0] / z + K[0, 2]).astype(int)
        v = np.round(K[1, 1] * x[:, 1] / z + K[1, 2]).astype(int)
        # skip points behind the camera, outside the image, or seen at grazing angles (where
        # rounding to a pixel moves far along the face)
        cos = np.abs(np.sum(ray * scene.normals[faces], axis=1)) / np.linalg.norm(ray, axis=1)
        ok = (x[:, 2] > 0.05) & (u >= 0) & (u < 341) & (v >= 0) & (v < 256) & (cos > 0.3)
        rf, rd = r.face[v[ok], u[ok]], r.depth[v[ok], u[ok]]
        hit = rf == faces[ok]
        assert np.all(np.abs(rd[hit] - z[ok][hit]) < 0.02 * z[ok][hit])
        assert np.all(rd[~hit] < 1.02 * z[ok][~hit])     # other faces only where something is closer
        checked += int(ok.sum())
        visible += int(hit.sum())
        seen.update(faces[ok][hit].tolist())
    # inward-looking views hide many sample points behind the table and its objects
    assert checked > 100 and visible > 0.2 * checked and len(seen) >= 8 and sum(f >= 6 for f in seen) >= 4


def test_sift_finds_many_verified_matches_between_neighbours(synth_scene):
    sift = cv2.SIFT_create()
    matcher = cv2.BFMatcher()
    seq = synth_scene / "seq-01"
    feats = [sift.detectAndCompute(cv2.imread(str(seq / f"frame-{i:06d}.color.png"), cv2.IMREAD_GRAYSCALE),
                                   None) for i in range(0, 24, 2)]
    inliers = []
    for (k1, d1), (k2, d2) in zip(feats[:-1], feats[1:]):
        good = [m for m, n in matcher.knnMatch(d1, d2, k=2) if m.distance < 0.8 * n.distance]
        p1 = np.float32([k1[m.queryIdx].pt for m in good])
        p2 = np.float32([k2[m.trainIdx].pt for m in good])
        _, mask = cv2.findFundamentalMat(p1, p2, cv2.FM_RANSAC, 1.0, 0.999)
        inliers.append(int(mask.sum()) if mask is not None else 0)
    assert np.median(inliers) >= 50, inliers


@pytest.mark.parametrize("kwargs", [
    dict(num_sequences=0), dict(frames_per_sequence=0), dict(test_sequences=2, num_sequences=2),
    dict(test_sequences=-1), dict(size=(8, 8)), dict(size="big"),
])
def test_bad_arguments(tmp_path, kwargs):
    with pytest.raises(TransCampError):
        synth.synthesize(tmp_path / "x", **kwargs)


def test_out_must_be_a_directory(tmp_path):
    f = tmp_path / "file"
    f.write_text("")
    with pytest.raises(TransCampError, match="file"):
        synth.synthesize(f, num_sequences=1, frames_per_sequence=1, test_sequences=0, size=(32, 24))


def test_cli(tmp_path, capsys):
    out = tmp_path / "cli"
    rc = main(["synth", "--out", str(out), "--sequences", "2", "--frames", "2", "--test-sequences", "1",
               "--width", "40", "--height", "30", "--seed", "5"])
    assert rc == 0
    assert "wrote 4 frames" in capsys.readouterr().out
    assert cv2.imread(str(out / "seq-02" / "frame-000001.color.png")).shape == (30, 40, 3)
    np.testing.assert_allclose(np.loadtxt(out / "intrinsics.txt"), synth.intrinsics(40, 30), atol=1e-5)
    rc = main(["synth", "--out", str(out), "--sequences", "2", "--test-sequences", "2"])
    assert rc == 2
    assert "--test-sequences" in capsys.readouterr().err


def test_out_holding_another_render_is_refused_unless_force(tmp_path, capsys):
    small = dict(num_sequences=2, test_sequences=1, size=(32, 24), workers=1)
    out = synth.synthesize(tmp_path / "scene", frames_per_sequence=3, **small)
    frames = sorted(p.relative_to(out).as_posix() for p in out.rglob("frame-*"))
    with pytest.raises(TransCampError, match="holds .* not only this render .*--force"):
        synth.synthesize(out, frames_per_sequence=2, **small)
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("frame-*")) == frames  # untouched
    synth.synthesize(out, frames_per_sequence=3, **small)  # the same render again
    synth.synthesize(out, frames_per_sequence=2, force=True, **small)
    assert sorted(p.name for p in (out / "seq-01").iterdir()) == [
        f"frame-00000{i}.{kind}" for i in range(2) for kind in ("color.png", "depth.png", "pose.txt")]
    assert json.loads((out / "synth.json").read_text())["frames_per_sequence"] == 2
    assert not (out / synth.PARTIAL).exists()
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    assert main(["synth", "--out", str(mine), "--sequences", "2", "--frames", "1", "--width", "32", "--height",
                 "24"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds 'notes.txt'" in err[0] and not (mine / "README.txt").exists()


def test_a_render_cut_short_is_taken_up_again(tmp_path, monkeypatch):
    small = dict(num_sequences=2, frames_per_sequence=2, test_sequences=1, size=(32, 24), workers=1)

    def killed(job):
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(synth, "_render_chunk", killed)
        with pytest.raises(KeyboardInterrupt):
            synth.synthesize(tmp_path / "scene", **small)
    assert (tmp_path / "scene" / synth.PARTIAL).is_file() and not (tmp_path / "scene" / "synth.json").exists()
    with pytest.raises(TransCampError, match="not only this render"):
        synth.synthesize(tmp_path / "scene", seed=3, **small)
    synth.synthesize(tmp_path / "scene", **small)
    assert (tmp_path / "scene" / "synth.json").is_file()
