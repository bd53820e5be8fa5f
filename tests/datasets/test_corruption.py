"""Property tests: every reader, fed randomly corrupted copies of its files, either reads exactly what
the files hold or raises a TransCampError naming the file; never another exception, never wrong values.

Corruptions: truncation, byte flips, swapped lines, transposed matrices, non-finite numbers, other text
encodings, and paths with ``..`` or absolute paths. Each fixture is written once per module in the
official layout; an example corrupts one file and restores it afterwards. The oracles parse the
corrupted files independently (numpy, json, plain splitting) and compare with the frames read.
"""

from __future__ import annotations

import io
import json
import os
import re
import warnings

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.datasets.test_colmap import write_fixture as write_colmap
from tests.datasets.test_robotcar import write_traversal
from transcamp import poses
from transcamp.datasets import load_dataset
from transcamp.datasets.common import DatasetWarning
from transcamp.errors import TransCampError

SETTINGS = settings(max_examples=30, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
NUMBER = re.compile(rb"(?<![\w.])[-+]?\d+(\.\d*)?([eE][-+]?\d+)?(?![\w.])")
NON_FINITE = (b"nan", b"inf", b"-inf", b"1e999", b"NaN")
KINDS = ("truncate", "flip", "swap", "transpose", "nonfinite", "encoding", "path")


@st.composite
def corrupted(draw, data: bytes, paths: tuple[bytes, ...] = (), outside: bytes = b"/etc/passwd") -> bytes:
    """A corruption of ``data``; ``paths`` are file paths written in it (for the path corruptions)."""
    kind = draw(st.sampled_from(KINDS))
    if kind == "truncate" or not data:
        return data[: draw(st.integers(0, max(len(data) - 1, 0)))]
    lines = data.split(b"\n")
    if kind == "swap" and len(lines) > 1:
        i, j = draw(st.lists(st.integers(0, len(lines) - 1), min_size=2, max_size=2, unique=True))
        lines[i], lines[j] = lines[j], lines[i]
        return b"\n".join(lines)
    rows = [ln.split() for ln in lines if ln.split()]
    if kind == "transpose" and len(rows) > 1 and len({len(r) for r in rows}) == 1:
        return b"\n".join(b" ".join(col) for col in zip(*rows)) + b"\n"
    numbers = list(NUMBER.finditer(data))
    if kind == "nonfinite" and numbers:
        m = draw(st.sampled_from(numbers))
        return data[: m.start()] + draw(st.sampled_from(NON_FINITE)) + data[m.end():]
    if kind == "encoding":
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError:
            pass
        else:
            how = draw(st.sampled_from(("utf-16", "utf-32", "latin-1", "bom", "cp1252")))
            if how == "bom":
                return b"\xef\xbb\xbf" + data
            if how in ("latin-1", "cp1252"):
                return text.replace(" ", " \u00e9", 1).encode(how)
            return text.encode(how)
    present = [p for p in paths if p in data]
    if kind == "path" and present:
        old = draw(st.sampled_from(present))
        new = draw(st.sampled_from((b"../../outside/secret.png", b"../../../../etc/passwd", b"/etc/passwd", outside,
                                    b"../" + old, b"a/../../" + old, b"./" + old, b"sub/../" + old)))
        return data.replace(old, new, 1)
    out = bytearray(data)
    for _ in range(draw(st.integers(1, 3))):
        out[draw(st.integers(0, len(out) - 1))] = draw(st.integers(0, 255))
    return bytes(out)


def load_or_error(path, load):
    """The dataset read, or None after checking that the TransCampError names ``path``."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatasetWarning)
        try:
            return load()
        except TransCampError as exc:
            assert path.name in str(exc), f"error does not name {path.name}: {exc}"
            return None


def check_invariants(ds, root):
    base = os.path.abspath(root)
    for f in ds.frames:
        assert np.isfinite(f.q).all() and abs(np.linalg.norm(f.q) - 1) < 1e-9 and f.q[0] >= 0
        assert np.isfinite(f.t).all()
        assert os.path.commonpath([base, os.path.normpath(f.image)]) == base, f.image
        assert os.path.relpath(os.path.normpath(f.image), base).replace(os.sep, "/") == f.name
        if f.K is not None:
            assert np.isfinite(f.K).all() and f.K[0, 0] > 0 and f.K[1, 1] > 0
        if f.distortion is not None:
            assert np.isfinite(f.distortion).all()


def same_rotation(q, R) -> bool:
    """Whether unit quaternion ``q`` is the rotation nearest to ``R`` (the readers project by SVD)."""
    U, _, Vt = np.linalg.svd(R)
    return np.abs(poses.quat_to_matrix(q) - U @ Vt).max() < 1e-6


def run(path, data, load, oracle):
    original = path.read_bytes()
    path.write_bytes(data)
    try:
        ds = load_or_error(path, load)
        if ds is not None:
            oracle(ds)
    finally:
        path.write_bytes(original)


def png(path, size=(8, 6)):
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.random.default_rng(0).integers(0, 255, (size[1], size[0], 3), dtype=np.uint8))


def floats(line: bytes) -> np.ndarray:
    return np.array([float(x) for x in line.split()])


def content(path) -> bytes:
    """The file's bytes without a UTF-8 byte-order mark (which the readers accept)."""
    return path.read_bytes().removeprefix(b"\xef\xbb\xbf")


def nonempty(path) -> list[bytes]:
    return [ln for ln in content(path).split(b"\n") if ln.strip()]


def loadtxt(path) -> np.ndarray:
    return np.loadtxt(io.BytesIO(content(path)), ndmin=1)


# ------------------------------------------------------------------------------------------ 7-Scenes


@pytest.fixture(scope="module")
def seven(tmp_path_factory):
    root = tmp_path_factory.mktemp("seven")
    for s in (1, 2):
        for i in range(2):
            png(root / f"seq-0{s}" / f"frame-00000{i}.color.png")
            M = np.eye(4)
            M[:3, :3] = poses.quat_to_matrix(poses.quat_normalize(np.array([0.9, 0.1 * s, -0.2, 0.1 * i])))
            M[:3, 3] = [s, i, 0.5]
            np.savetxt(root / f"seq-0{s}" / f"frame-00000{i}.pose.txt", M)
    (root / "TrainSplit.txt").write_text("sequence1\n")
    (root / "TestSplit.txt").write_text("sequence2\n")
    files = [root / "seq-01/frame-000001.pose.txt", root / "TrainSplit.txt", root / "seq-02/frame-000000.color.png"]
    return root, files


@SETTINGS
@given(data=st.data())
def test_sevenscenes_corruption(seven, data):
    root, files = seven
    path = data.draw(st.sampled_from(files))

    def oracle(ds):
        check_invariants(ds, root)
        train = set(re.findall(r"^\s*sequence(\d+)\s*(?:#.*)?$", content(root / "TrainSplit.txt").decode(), re.M))
        for pose_file in root.glob("seq-*/*.pose.txt"):
            name = f"{pose_file.parent.name}/{pose_file.name.replace('.pose.txt', '.color.png')}"
            frame = next((f for f in ds.frames if f.name == name), None)
            M = loadtxt(pose_file)
            if frame is None:
                assert name in ds.dropped + ds.skipped
                continue
            assert M.shape == (4, 4) and np.allclose(M[3], [0, 0, 0, 1]) and same_rotation(frame.q, M[:3, :3])
            assert np.array_equal(frame.t, M[:3, 3])
            assert frame.split == ("train" if str(int(frame.sequence[4:])) in train else "test")
            assert np.allclose(frame.K, np.diag([8 / 640, 6 / 480, 1]) @ [[525, 0, 320], [0, 525, 240], [0, 0, 1]])

    run(path, data.draw(corrupted(path.read_bytes())), lambda: load_dataset("7scenes", root), oracle)


# ------------------------------------------------------------------------------------------ Cambridge


@pytest.fixture(scope="module")
def cambridge_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("cambridge")
    outside = root.parent / "outside"
    png(outside / "secret.png", (16, 9))
    header = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"
    cams = []
    for split, seq in (("train", "seq1"), ("test", "seq2")):
        lines = []
        for i in range(2):
            name = f"{seq}/frame0000{i}.png"
            png(root / name, (16, 9))
            q = poses.quat_normalize(np.array([0.7, 0.1, 0.6 + 0.1 * i, -0.2]))
            lines.append(f"{name} {i} 2.5 -1.0 {' '.join(f'{v:.6f}' for v in q)}")
            cams.append(f"{name.replace('.png', '.jpg')} {1670.5 + i} {' '.join(f'{v:.6f}' for v in q)} {i} 2.5 -1.0 "
                        f"-0.03 0")
        (root / f"dataset_{split}.txt").write_text(header + "\n".join(lines) + "\n")
    (root / "reconstruction.nvm").write_text("NVM_V3\n\n4\n" + "\n".join(cams) + "\n\n0\n\n0\n")
    files = [root / "dataset_train.txt", root / "dataset_test.txt", root / "reconstruction.nvm",
             root / "seq1/frame00001.png"]
    return root, files, str(outside / "secret.png").encode()


@SETTINGS
@given(data=st.data())
def test_cambridge_corruption(cambridge_root, data):
    root, files, outside = cambridge_root
    path = data.draw(st.sampled_from(files))
    names = tuple(f"seq{s}/frame0000{i}.{e}".encode() for s in (1, 2) for i in (0, 1) for e in ("png", "jpg"))

    def oracle(ds):
        check_invariants(ds, root)
        nvm = nonempty(root / "reconstruction.nvm")
        focal = {os.path.normpath(ln.split()[0].decode()).rsplit(".", 1)[0]: float(ln.split()[1])
                 for ln in nvm[2:2 + int(nvm[1])]}
        seen = 0
        for split in ("train", "test"):
            for line in nonempty(root / f"dataset_{split}.txt")[2:]:
                tok = line.split()
                name = os.path.normpath(tok[0].decode())
                f = next(f for f in ds.frames if f.name == name)
                v = floats(b" ".join(tok[1:]))
                assert f.split == split and np.array_equal(f.t, v[:3])
                assert same_rotation(f.q, poses.quat_to_matrix(v[3:] / np.linalg.norm(v[3:])).T)
                key = name.rsplit(".", 1)[0]
                assert (f.K is None) if key not in focal else np.isclose(f.K[0, 0], focal[key] * 16 / 1920)
                seen += 1
        assert seen == len(ds.frames)

    run(path, data.draw(corrupted(path.read_bytes(), names, outside)), lambda: load_dataset("cambridge", root), oracle)


# ------------------------------------------------------------------------------------------ NeRF


@pytest.fixture(scope="module")
def nerf_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("nerf")
    png(root.parent / "outside" / "secret.png", (16, 9))
    frames = []
    for i in range(3):
        png(root / "images" / f"{i:04d}.png", (16, 9))
        M = np.eye(4)
        M[:3, :3] = poses.quat_to_matrix(poses.quat_normalize(np.array([0.8, 0.2, -0.1 * i, 0.3])))
        M[:3, 3] = [i, 0.5, -1]
        frames.append({"file_path": f"images/{i:04d}.png", "transform_matrix": M.round(6).tolist()})
    meta = {"fl_x": 1676.0, "fl_y": 1677.0, "cx": 960.0, "cy": 540.0, "w": 1920, "h": 1080, "k1": 0.08, "k2": -0.1,
            "p1": 0.001, "p2": -0.002, "frames": frames}
    (root / "transforms.json").write_text(json.dumps(meta, indent=1))
    return root, [root / "transforms.json", root / "images" / "0001.png"], str(root.parent / "outside/secret.png")


@SETTINGS
@given(data=st.data())
def test_nerf_corruption(nerf_root, data):
    root, files, outside = nerf_root
    path = data.draw(st.sampled_from(files))
    names = tuple(f"images/{i:04d}.png".encode() for i in range(3))

    def oracle(ds):
        check_invariants(ds, root)
        meta = json.loads(content(root / "transforms.json"))
        assert len(ds.frames) == len(meta["frames"])
        for entry in meta["frames"]:
            f = next(f for f in ds.frames if f.name == os.path.normpath(entry["file_path"].replace("\\", "/")))
            M = np.array(entry["transform_matrix"], dtype=float)
            assert same_rotation(f.q, M[:3, :3] @ np.diag([1, -1, -1])) and np.array_equal(f.t, M[:3, 3])
            m = {**meta, **entry}
            if "fl_x" not in m or "w" not in m or "h" not in m:  # defaults from the image: see test_nerf.py
                continue
            fx, fy = m["fl_x"], m.get("fl_y", m["fl_x"])
            K = [[fx, 0, m.get("cx", m["w"] / 2)], [0, fy, m.get("cy", m["h"] / 2)], [0, 0, 1]]
            assert np.allclose(f.K, np.diag([16 / m["w"], 9 / m["h"], 1]) @ K)
            dist = [m.get(k, 0.0) for k in ("k1", "k2", "p1", "p2", "k3")]
            assert np.array_equal(f.distortion, dist if dist[4] else dist[:4]) if any(dist) else f.distortion is None

    run(path, data.draw(corrupted(path.read_bytes(), names, outside.encode())),
        lambda: load_dataset("nerf", root), oracle)


# ------------------------------------------------------------------------------------------ COLMAP


@pytest.fixture(scope="module", params=[False, True], ids=["text", "binary"])
def colmap_root(tmp_path_factory, request):
    root = tmp_path_factory.mktemp("colmap")
    write_colmap(root, names=("a.png", "b.png", "c.png"), binary=request.param)
    ext = ".bin" if request.param else ".txt"
    files = [root / "sparse/0" / f"images{ext}", root / "sparse/0" / f"cameras{ext}", root / "images/b.png"]
    return root, files, request.param


@SETTINGS
@given(data=st.data())
def test_colmap_corruption(colmap_root, data):
    root, files, binary = colmap_root
    path = data.draw(st.sampled_from(files))

    def oracle(ds):
        check_invariants(ds, root)
        if binary:
            return
        cams = {ln.split()[0]: floats(b" ".join(ln.split()[4:])) for ln in nonempty(root / "sparse/0/cameras.txt")
                if not ln.startswith(b"#")}
        lines = [ln for ln in content(root / "sparse/0/images.txt").split(b"\n") if not ln.startswith(b"#")]
        for line in lines:
            tok = line.split()
            if len(tok) < 10:  # a POINTS2D line (the fixture's have 3 numbers)
                continue
            f = next(f for f in ds.frames if f.name == os.path.normpath("images/" + b" ".join(tok[9:]).decode()))
            v = floats(b" ".join(tok[1:8]))
            R = poses.quat_to_matrix(v[:4] / np.linalg.norm(v[:4]))
            assert np.abs(poses.quat_to_matrix(f.q) - R.T).max() < 1e-6 and np.allclose(f.t, -R.T @ v[4:])
            p = cams[tok[8]]
            assert np.allclose(f.K, [[p[0] / 2, 0, p[1] / 2], [0, p[0] / 2, p[2] / 2], [0, 0, 1]])
            assert np.array_equal(f.distortion, [p[3], 0, 0, 0]) if p[3] else f.distortion is None

    names = (b"a.png", b"b.png", b"c.png")
    run(path, data.draw(corrupted(path.read_bytes(), () if binary else names)),
        lambda: load_dataset("colmap", root), oracle)


# ------------------------------------------------------------------------------------------ LLFF


@pytest.fixture(scope="module")
def llff_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("llff")
    rows = []
    for i in range(3):
        png(root / "images" / f"{i:03d}.png", (9, 16))
        R = poses.quat_to_matrix(poses.quat_normalize(np.array([0.9, 0.1, 0.2 * i, -0.1])))
        m = np.concatenate([R[:, [1, 0]], -R[:, 2:], [[i], [0.2], [1.0]], [[960], [540], [900.0]]], 1)
        rows.append(np.r_[m.ravel(), 0.5, 9.0])
    np.save(root / "poses_bounds.npy", np.array(rows))
    return root, [root / "poses_bounds.npy", root / "images" / "001.png"]


@st.composite
def corrupted_array(draw, path) -> bytes:
    """A value of poses_bounds.npy changed (non-finite, zero, negative, huge), then saved, or raw bytes corrupted."""
    arr = np.load(path)
    if draw(st.booleans()):
        return draw(corrupted(path.read_bytes()))
    i, j = draw(st.integers(0, arr.shape[0] - 1)), draw(st.integers(0, arr.shape[1] - 1))
    arr[i, j] = draw(st.sampled_from((np.nan, np.inf, 0.0, -1.0, 1e300, 2.0)))
    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


@SETTINGS
@given(data=st.data())
def test_llff_corruption(llff_root, data):
    root, files = llff_root
    path = data.draw(st.sampled_from(files))

    def oracle(ds):
        check_invariants(ds, root)
        for f, row in zip(ds.frames, np.load(root / "poses_bounds.npy")):
            m = row[:15].reshape(3, 5)
            assert np.array_equal(f.t, m[:, 3]) and same_rotation(f.q, np.stack([m[:, 1], m[:, 0], -m[:, 2]], 1))
            assert np.allclose(f.K, [[m[2, 4] * 9 / m[1, 4], 0, 4.5], [0, m[2, 4] * 16 / m[0, 4], 8], [0, 0, 1]])

    blob = data.draw(corrupted_array(path) if path.suffix == ".npy" else corrupted(path.read_bytes()))
    run(path, blob, lambda: load_dataset("llff", root), oracle)


# ------------------------------------------------------------------------------------------ KITTI


@pytest.fixture(scope="module")
def kitti_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("kitti")
    for i in range(3):
        png(root / "image_0" / f"{i:06d}.png", (12, 4))
    lines = []
    for i in range(3):
        R = poses.quat_to_matrix(poses.quat_normalize(np.array([0.95, 0.0, 0.1 * i, 0.05])))
        lines.append(" ".join(f"{v:.6e}" for v in np.c_[R, [0.1, 0, 1.2 * i]].ravel()))
    (root / "poses.txt").write_text("\n".join(lines) + "\n")
    (root / "calib.txt").write_text("P0: 7.07e+02 0 6.01e+02 0 0 7.07e+02 1.83e+02 0 0 0 1 0\n"
                                    "P1: 7.07e+02 0 6.01e+02 -3.79e+02 0 7.07e+02 1.83e+02 0 0 0 1 0\n")
    (root / "times.txt").write_text("0.000000e+00\n1.036793e-01\n2.073586e-01\n")
    return root, [root / "poses.txt", root / "calib.txt", root / "times.txt", root / "image_0" / "000001.png"]


@SETTINGS
@given(data=st.data())
def test_kitti_corruption(kitti_root, data):
    root, files = kitti_root
    path = data.draw(st.sampled_from(files))

    def oracle(ds):
        check_invariants(ds, root)
        P = [floats(ln.split(b":", 1)[1]) for ln in nonempty(root / "calib.txt") if ln.startswith(b"P0:")][0]
        times = loadtxt(root / "times.txt")
        for f, line in zip(ds.frames, nonempty(root / "poses.txt"), strict=True):
            M = floats(line).reshape(3, 4)
            assert same_rotation(f.q, M[:, :3]) and np.array_equal(f.t, M[:, 3])
            assert np.array_equal(f.K, P.reshape(3, 4)[:, :3]) and f.timestamp == times[f.index]

    run(path, data.draw(corrupted(path.read_bytes())), lambda: load_dataset("kitti", root), oracle)


# ------------------------------------------------------------------------------------------ ScanNet


@pytest.fixture(scope="module")
def scannet_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("scannet")
    for i in range(3):
        png(root / "color" / f"{i}.png", (16, 12))
        M = np.eye(4)
        M[:3, :3] = poses.quat_to_matrix(poses.quat_normalize(np.array([0.7, 0.3, 0.1 * i, 0.2])))
        M[:3, 3] = [i, 1, 2]
        (root / "pose").mkdir(exist_ok=True)
        np.savetxt(root / "pose" / f"{i}.txt", M, fmt="%f")
    (root / "intrinsic").mkdir()
    np.savetxt(root / "intrinsic" / "intrinsic_color.txt",
               [[1169.6, 0, 646.3, 0], [0, 1167.1, 489.9, 0], [0, 0, 1, 0], [0, 0, 0, 1]], fmt="%f")
    return root, [root / "pose/1.txt", root / "intrinsic/intrinsic_color.txt", root / "color/2.png"]


@SETTINGS
@given(data=st.data())
def test_scannet_corruption(scannet_root, data):
    root, files = scannet_root
    path = data.draw(st.sampled_from(files))

    def oracle(ds):
        check_invariants(ds, root)
        K = loadtxt(root / "intrinsic/intrinsic_color.txt")[:3, :3]
        for f in ds.frames:
            M = loadtxt(root / "pose" / f"{f.index}.txt")
            assert np.allclose(M[3], [0, 0, 0, 1]) and same_rotation(f.q, M[:3, :3]) and np.array_equal(f.t, M[:3, 3])
            assert np.allclose(f.K, np.diag([16 / 1296, 12 / 968, 1]) @ K)
        assert len(ds.frames) + len(ds.dropped) + len(ds.skipped) == 3

    run(path, data.draw(corrupted(path.read_bytes())), lambda: load_dataset("scannet", root), oracle)


# ------------------------------------------------------------------------------------------ RobotCar


@pytest.fixture(scope="module")
def robotcar_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("robotcar")
    seq = write_traversal(root, "2014-06-26-08-53-56", rows=5, images=3)
    files = [seq / "gps" / "ins.csv", seq / "stereo.timestamps", next((seq / "stereo" / "centre").glob("*.png"))]
    return root, files


@SETTINGS
@given(data=st.data())
def test_robotcar_corruption(robotcar_root, data):
    root, files = robotcar_root
    path = data.draw(st.sampled_from(files))

    def oracle(ds):
        check_invariants(ds, root)
        stamps = [int(ln.split()[0]) for ln in nonempty(files[1])]
        assert {round(f.timestamp * 1e6) for f in ds.frames} <= set(stamps)
        assert len(ds.frames) + len(ds.dropped) + len(ds.skipped) == len(stamps)

    run(path, data.draw(corrupted(path.read_bytes())), lambda: load_dataset("robotcar", root, split_every=2), oracle)
