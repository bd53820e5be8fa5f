"""Oxford RobotCar: ``stereo/centre`` Bayer images with INS ground truth (MapNet LOOP / FULL).

Layout, per traversal (folder named by its start time, e.g. ``2014-06-26-08-53-56``), in
``ROOT/`` or ``ROOT/SCENE/``: ``stereo.timestamps`` (``<microseconds> <chunk>`` per line),
``stereo/centre/<microseconds>.png`` (raw 8-bit Bayer images, GBRG pattern) and ``gps/ins.csv``.

Pose convention, the RobotCar SDK's: ``ins.csv`` gives the INS pose in a local north-east-down
frame: position ``northing, easting, down`` (UTM, metres) and orientation ``roll, pitch, yaw``
(radians), ``R_world_ins = Rz(yaw) Ry(pitch) Rx(roll)`` with INS axes x forward, y right, z down.
The SDK's ``extrinsics/ins.txt`` gives the INS pose in the stereo camera's frame (its
``extrinsics/stereo.txt`` is zero: every extrinsic is relative to the stereo camera), and the
camera model's ``G_camera_image`` turns OpenCV image axes (x right, y down, z forward) into that
frame (x forward, y right, z down). Poses are interpolated to the image timestamps (linear for
position, slerp for orientation) and turned into camera-to-world poses in OpenCV axes,
``R_world_image = R_world_ins R_stereo_ins^T R_stereo_image`` (:data:`R_INS_IMAGE`: the INS is
mounted 2.4 degrees off the camera). Like MapNet, the position is the INS's: the camera-INS lever
arm :data:`CAMERA_IN_INS` (2.09 m) is not applied. Positions are given relative to
:data:`ORIGIN_NED` (a fixed point in Oxford) so that float32 keeps centimetres. Images outside the
INS time range are dropped with a counted warning.

Intrinsics: ``stereo/centre`` is the SDK's ``stereo_narrow_left`` camera; with the SDK's
``models/stereo_narrow_left.txt`` (first line ``fx fy cx cy``) in ``ROOT/models/`` (or
``ROOT/SCENE/models/``), K is read from it for the 1280x960 images (:data:`SDK_IMAGE_SIZE`, scaled
to the images on disk). It describes the SDK's undistorted images: the raw images keep their lens
distortion (the SDK's look-up table is not a parametric model), so ``distortion`` is None. Without
the file K is None (with a warning): two-view edges and pose refinement are off for this dataset.

Demosaicing (``io.demosaic``, which every image reader calls):
``cv2.cvtColor(raw, cv2.COLOR_BayerGR2RGB)``. OpenCV names a Bayer code by the colours of the
second row's second and third pixels, so the GBRG sensor (first row G B, second row R G) is
OpenCV's "GR" pattern; ``tests/datasets/test_robotcar.py`` checks this on a mosaic of
known colours.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from transcamp import poses
from transcamp.datasets import common
from transcamp.datasets.frame import Dataset, Frame
from transcamp.datasets.splits import check_sequences_exist
from transcamp.errors import TransCampError
from transcamp.io import BAYER_CAMERA_FOLDERS

DEFAULT_SPLIT_EVERY = 5  # only for a folder of traversals without --scene loop|full
CAMERA_FOLDERS = BAYER_CAMERA_FOLDERS

# MapNet's splits (Brahmbhatt et al., CVPR 2018), from the non-comment lines of
# github.com/NVlabs/geomapnet data/deepslam_data/RobotCar/{loop,full}/{train,test}_split.txt.
SPLITS: dict[str, dict[str, list[str]]] = {
    "loop": {"train": ["2014-06-26-08-53-56", "2014-06-26-09-24-58"], "test": ["2014-06-23-15-41-25"]},
    "full": {"train": ["2014-11-28-12-07-13", "2014-12-02-15-30-08"], "test": ["2014-12-12-10-45-15"]},
}

ORIGIN_NED = np.array([5735000.0, 620000.0, 0.0])
INS_COLUMNS = ("timestamp", "northing", "easting", "down", "roll", "pitch", "yaw")
MODELS_FILE = "stereo_narrow_left.txt"  # the SDK's camera model of stereo/centre
SDK_IMAGE_SIZE = (1280, 960)
MAX_TIMESTAMP = 10**17  # microseconds (year ~5000): keeps differences inside int64


def euler_to_matrix(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """``Rz(yaw) Ry(pitch) Rx(roll)`` for arrays of angles -> ``[N, 3, 3]``."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    return np.stack([
        np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
        np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
        np.stack([-sp, cp * sr, cp * cr], -1),
    ], -2)


# The SDK's extrinsics/ins.txt (x y z roll pitch yaw): the INS pose in the stereo camera's frame.
SDK_INS_EXTRINSICS = (-1.7132, 0.1181, 1.1948, -0.0125, 0.0400, 0.0050)
# The rotation of G_camera_image in the SDK's models/stereo_narrow_left.txt: its columns are the
# OpenCV image axes (right, down, forward) in the camera frame's axes (forward, right, down).
R_STEREO_IMAGE = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
R_STEREO_INS = euler_to_matrix(*(np.array(a) for a in SDK_INS_EXTRINSICS[3:]))
R_INS_IMAGE = R_STEREO_INS.T @ R_STEREO_IMAGE
CAMERA_IN_INS = -R_STEREO_INS.T @ np.array(SDK_INS_EXTRINSICS[:3])  # the lever arm, metres in INS axes


def read_ins(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps [N] int64 microseconds, values [N, 6] northing easting down roll pitch yaw)."""
    lines = common.read_lines(path)
    header = [h.strip() for h in lines[0].split(",")] if lines else []
    missing = [c for c in INS_COLUMNS if c not in header]
    if missing:
        raise TransCampError(f"{path}:1: header lacks column(s) {', '.join(missing)}")
    cols = [header.index(c) for c in INS_COLUMNS]
    ts, vals = [], []
    for lineno, line in enumerate(lines[1:], 2):
        if not line.strip():
            continue
        row = [c.strip() for c in line.split(",")]  # the SDK's files hold no quoted fields
        if len(row) != len(header):
            raise TransCampError(f"{path}:{lineno}: expected {len(header)} columns, found {len(row)}")
        ts.append(common.parse_int(row[cols[0]], path, lineno, 0, MAX_TIMESTAMP))
        v = common.parse_floats([row[c] for c in cols[1:]], path, lineno, 6)
        if not np.isfinite(v).all():
            raise TransCampError(f"{path}:{lineno}: non-finite INS values")
        if np.abs(v[:3] - ORIGIN_NED).max() > 1e7:
            raise TransCampError(f"{path}:{lineno}: position {v[:3].tolist()} is over 10000 km from Oxford")
        vals.append(v)
    if len(ts) < 2:
        raise TransCampError(f"{path}: needs at least 2 INS rows, found {len(ts)}")
    t = np.array(ts, dtype=np.int64)
    if np.any(np.diff(t) <= 0):
        bad = int(np.argmax(np.diff(t) <= 0)) + 3
        raise TransCampError(f"{path}:{bad}: timestamps are not increasing")
    return t, np.stack(vals)


def interpolate_ins(ins_t: np.ndarray, ins_v: np.ndarray, times: np.ndarray):
    """Camera-to-world (q [M, 4], t [M, 3]) at ``times`` (all inside the INS range): the camera's
    orientation (:data:`R_INS_IMAGE`) at the INS's position."""
    i = np.clip(np.searchsorted(ins_t, times, side="right") - 1, 0, len(ins_t) - 2)
    alpha = ((times - ins_t[i]) / (ins_t[i + 1] - ins_t[i]).astype(np.float64))[:, None]
    pos = (1 - alpha) * ins_v[i, :3] + alpha * ins_v[i + 1, :3] - ORIGIN_NED
    q_ins = poses.matrix_to_quat(euler_to_matrix(ins_v[:, 3], ins_v[:, 4], ins_v[:, 5]))
    q = poses.quat_slerp(q_ins[i], q_ins[i + 1], alpha[:, 0])
    q_cam = poses.quat_canonical(poses.quat_multiply(q, poses.matrix_to_quat(R_INS_IMAGE)))
    return q_cam, pos


def read_timestamps(path: Path) -> np.ndarray:
    """Image timestamps (microseconds, first column) of a stereo.timestamps file; duplicates are errors."""
    lines = common.read_lines(path)
    out: list[int] = []
    seen: dict[int, int] = {}
    for lineno, line in enumerate(lines, 1):
        tok = line.split()
        if not tok:
            continue
        out.append(common.parse_int(tok[0], path, lineno, 0, MAX_TIMESTAMP))
        if out[-1] in seen:
            raise TransCampError(f"{path}:{lineno}: timestamp {out[-1]} is listed twice (also line {seen[out[-1]]})")
        seen[out[-1]] = lineno
    if not out:
        raise TransCampError(f"{path}: lists no image timestamps")
    return np.array(out, dtype=np.int64)


def read_models(*folders: Path) -> tuple[np.ndarray, str] | None:
    """(K for :data:`SDK_IMAGE_SIZE` images, its ``file:line``) from the first ``FOLDER/models/``
    holding :data:`MODELS_FILE`, or None."""
    for folder in dict.fromkeys(folders):
        path = folder / "models" / MODELS_FILE
        if not path.exists():
            continue
        lines = [(i, ln.split()) for i, ln in enumerate(common.read_lines(path), 1) if ln.strip()]
        if not lines:
            raise TransCampError(f"{path}: empty (expected 'fx fy cx cy' on the first line)")
        lineno, tokens = lines[0]
        source = f"{path}:{lineno}"
        return common.check_intrinsics(common.pinhole(*common.parse_floats(tokens, path, lineno, 4)), source), source
    return None


def _traversal_root(root: Path, scene: str | None) -> Path:
    return root / scene if scene and (root / scene).is_dir() else root


def read(root: Path, scene: str | None = None, skip_unreadable: bool = False,
         official_split: bool = True) -> Dataset:
    root = Path(root)
    key = scene.lower() if scene else None
    if key is not None and key not in SPLITS:
        raise TransCampError(f"robotcar: unknown --scene {scene!r}: use loop or full (or none for all traversals)")
    base = _traversal_root(root, scene)
    on_disk = {p.name for p in base.iterdir() if (p / "stereo.timestamps").exists()} if base.is_dir() else set()
    if key is not None:
        check_sequences_exist(SPLITS[key], on_disk, f"robotcar {key.upper()} split in {base}")
        split_of = {s: split for split, seqs in SPLITS[key].items() for s in seqs}
    elif on_disk:
        split_of = {s: "" for s in on_disk}
    else:
        raise TransCampError(f"robotcar: no traversal folders (with stereo.timestamps) in {base}")
    models = read_models(base, root)
    if models is None:
        common.warn(f"robotcar: no models/{MODELS_FILE} in {base}: K is None, so two-view edges and pose "
                    "refinement are off (copy the RobotCar SDK's models/ folder there for K)")
    frames: list[Frame] = []
    skipped: list[str] = []
    dropped: list[str] = []
    for seq in sorted(split_of):
        seq_dir = base / seq
        ins_path = seq_dir / "gps" / "ins.csv"
        if not ins_path.exists():
            raise TransCampError(f"robotcar: {ins_path} is missing (download the gps product of {seq})")
        ins_t, ins_v = read_ins(ins_path)
        times = read_timestamps(seq_dir / "stereo.timestamps")
        inside = (times >= ins_t[0]) & (times <= ins_t[-1])
        if len(times) and not inside.any():
            raise TransCampError(f"robotcar: no image time of {seq_dir / 'stereo.timestamps'} lies in the time "
                                 f"range of {ins_path} ({ins_t[0]} to {ins_t[-1]})")
        dropped += [f"{seq}/stereo/centre/{t}.png" for t in times[~inside]]
        positions = np.nonzero(inside)[0]
        q, t = interpolate_ins(ins_t, ins_v, times[inside])
        for k, pos in enumerate(positions):
            name = f"{seq}/stereo/centre/{times[pos]}.png"
            image = seq_dir / "stereo" / "centre" / f"{times[pos]}.png"
            size = common.check_image(image, skip_unreadable, skipped, name,
                                      context=str(seq_dir / "stereo.timestamps"))
            if size is None:
                continue
            K = None if models is None else common.scale_intrinsics(
                models[0], SDK_IMAGE_SIZE, size, f"{models[1]} (for {SDK_IMAGE_SIZE[0]}x{SDK_IMAGE_SIZE[1]} images)",
                image)
            frames.append(Frame(name=name, image=image, q=q[k], t=t[k], sequence=seq, index=int(pos),
                                split=split_of[seq] if official_split else "", K=K,
                                timestamp=float(times[pos]) * 1e-6))
    common.warn_left_out("frames dropped outside the INS time range", dropped, base)
    common.warn_left_out("unreadable images skipped", skipped, base)
    return Dataset(format="robotcar", root=base, scene=scene, units="m", frames=frames,
                   skipped=skipped, dropped=dropped)
