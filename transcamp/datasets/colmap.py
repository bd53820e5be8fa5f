"""COLMAP sparse models (``cameras``, ``images``, ``points3D`` as ``.txt`` or ``.bin``).

Layout: the model in ``ROOT/sparse/0/``, ``ROOT/sparse/`` or ``ROOT/`` and the images in
``ROOT/images/NAME``. Pose convention: ``images.*`` stores ``QW QX QY QZ TX TY TZ`` as the
**world-to-camera** rotation (w-first) and translation, ``x_cam = R x_world + t``; the reader
inverts it to camera-to-world (centre ``-R^T t``). COLMAP cameras use OpenCV axes. K is built
from the first parameters of the camera model for its ``WIDTH x HEIGHT`` and scaled to the image on
disk (images resized after the reconstruction); the distortion of SIMPLE_RADIAL, RADIAL, OPENCV and
FULL_OPENCV cameras is given as OpenCV coefficients (the same models as OpenCV's), other (fisheye)
models get K = None with a counted warning. Frame names are ``images/NAME``; a name that leaves the
dataset folder is an error, and so is an image listed twice. Units are the model's (arbitrary SfM
scale). Unordered: frames sorted by name, every 4th is test.

Also writes models (:func:`write_model`) so that tests and tools can build them.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from transcamp.datasets import common
from transcamp.datasets.frame import Dataset, Frame
from transcamp.errors import TransCampError

DEFAULT_SPLIT_EVERY = 4

# model id -> (name, number of parameters), as in COLMAP's src/colmap/sensor/models.h
CAMERA_MODELS = {
    0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5),
    4: ("OPENCV", 8), 5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5),
    8: ("SIMPLE_RADIAL_FISHEYE", 4), 9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12),
}
MODEL_IDS = {name: (mid, n) for mid, (name, n) in CAMERA_MODELS.items()}
# models that are OpenCV's pinhole + distortion: where their coefficients sit in the OpenCV vector
OPENCV_DISTORTION = {"SIMPLE_PINHOLE": (), "PINHOLE": (), "SIMPLE_RADIAL": (3,), "RADIAL": (3, 4),
                     "OPENCV": (4, 5, 6, 7), "FULL_OPENCV": tuple(range(4, 12))}


@dataclass
class Camera:
    id: int
    model: str
    width: int
    height: int
    params: np.ndarray

    def K(self) -> np.ndarray:
        """3x3 intrinsics: models with one focal length start ``f, cx, cy``, the others ``fx, fy, cx, cy``."""
        p = self.params
        if self.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "FOV", "SIMPLE_RADIAL_FISHEYE",
                          "RADIAL_FISHEYE"):
            fx = fy = p[0]
            cx, cy = p[1], p[2]
        else:
            fx, fy, cx, cy = p[:4]
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    def distortion(self) -> np.ndarray | None:
        """OpenCV coefficients ``(k1, k2, p1, p2[, k3, k4, k5, k6])``; None for a pinhole or when all
        are zero. Raises ValueError for a model OpenCV's does not describe (fisheye, FOV, thin prism)."""
        if self.model not in OPENCV_DISTORTION:
            raise ValueError(f"camera model {self.model} is not OpenCV's pinhole + distortion")
        d = np.zeros(8 if self.model == "FULL_OPENCV" else 4)
        idx = OPENCV_DISTORTION[self.model]
        d[: len(idx)] = self.params[list(idx)]
        return d if d.any() else None


@dataclass
class Image:
    id: int
    qvec: np.ndarray  # world-to-camera, w-first
    tvec: np.ndarray  # world-to-camera
    camera_id: int
    name: str
    xys: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    point3d_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    line: int | None = None  # line in images.txt, for error messages


@dataclass
class Point3D:
    id: int
    xyz: np.ndarray
    rgb: np.ndarray
    error: float
    image_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    point2d_idxs: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


# ------------------------------------------------------------------ text


def _data_lines(path: Path) -> list[tuple[int, list[str]]]:
    lines = common.read_lines(path)
    return [(i, ln.split()) for i, ln in enumerate(lines, 1) if not ln.startswith("#")]


def read_cameras_text(path: Path) -> dict[int, Camera]:
    cams = {}
    for line, tok in _data_lines(path):
        if not tok:
            continue
        if len(tok) < 4 or tok[1] not in MODEL_IDS:
            raise TransCampError(f"{path}:{line}: expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...'")
        n = MODEL_IDS[tok[1]][1]
        params = common.parse_floats(tok[4:], path, line, n)
        cid, width, height = (common.parse_int(tok[k], path, line) for k in (0, 2, 3))
        cams[cid] = _camera(cid, tok[1], width, height, params, f"{path}:{line}")
    return cams


def _camera(cid: int, model: str, width: int, height: int, params: np.ndarray, source: str) -> Camera:
    if width <= 0 or height <= 0 or not np.isfinite(params).all():
        raise TransCampError(f"{source}: camera {cid} needs a positive size and finite parameters, found "
                             f"{width}x{height}, {params.tolist()}")
    return Camera(cid, model, width, height, params)


def read_images_text(path: Path) -> dict[int, Image]:
    """Two lines per image: the pose line, then ``X Y POINT3D_ID`` triples (may be empty)."""
    lines = _data_lines(path)
    images = {}
    i = 0
    while i < len(lines):
        line, tok = lines[i]
        if not tok:
            i += 1
            continue
        if len(tok) < 10:
            raise TransCampError(f"{path}:{line}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME'")
        values = common.parse_floats(tok[1:8], path, line, 7)
        image = Image(common.parse_int(tok[0], path, line), values[:4], values[4:],
                      common.parse_int(tok[8], path, line), " ".join(tok[9:]), line=line)
        if i + 1 < len(lines):
            pline, ptok = lines[i + 1]
            if len(ptok) % 3:
                raise TransCampError(f"{path}:{pline}: POINTS2D line needs X Y POINT3D_ID triples")
            pts = common.parse_floats(ptok, path, pline).reshape(-1, 3)
            if not np.isfinite(pts).all() or np.any(pts[:, 2] != np.round(pts[:, 2])):
                raise TransCampError(f"{path}:{pline}: POINTS2D needs finite X Y and integer POINT3D_IDs")
            image.xys, image.point3d_ids = pts[:, :2], pts[:, 2].astype(np.int64)
        images[image.id] = image
        i += 2
    return images


def read_points3d_text(path: Path) -> dict[int, Point3D]:
    points = {}
    for line, tok in _data_lines(path):
        if not tok:
            continue
        if len(tok) < 8 or (len(tok) - 8) % 2:
            raise TransCampError(f"{path}:{line}: expected 'POINT3D_ID X Y Z R G B ERROR TRACK[]'")
        v = common.parse_floats(tok[1:], path, line)
        if not np.isfinite(v).all() or np.any(v[7:] != np.round(v[7:])):
            raise TransCampError(f"{path}:{line}: POINT3D needs finite values and an integer track")
        track = v[7:].astype(np.int64).reshape(-1, 2)
        pid = common.parse_int(tok[0], path, line)
        points[pid] = Point3D(pid, v[:3], v[3:6].astype(np.uint8), float(v[6]), track[:, 0], track[:, 1])
    return points


def write_text(folder: Path, cameras: dict[int, Camera], images: dict[int, Image],
               points: dict[int, Point3D] | None = None) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "cameras.txt", "w") as fh:
        fh.write("# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n")
        for c in cameras.values():
            fh.write(f"{c.id} {c.model} {c.width} {c.height} {' '.join(repr(float(p)) for p in c.params)}\n")
    with open(folder / "images.txt", "w") as fh:
        fh.write("# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n# POINTS2D[] as (X, Y, POINT3D_ID)\n")
        for im in images.values():
            nums = " ".join(repr(float(x)) for x in (*im.qvec, *im.tvec))
            fh.write(f"{im.id} {nums} {im.camera_id} {im.name}\n")
            fh.write(" ".join(f"{x!r} {y!r} {int(p)}" for (x, y), p in zip(im.xys.tolist(), im.point3d_ids)) + "\n")
    with open(folder / "points3D.txt", "w") as fh:
        fh.write("# POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n")
        for p in (points or {}).values():
            track = " ".join(f"{a} {b}" for a, b in zip(p.image_ids, p.point2d_idxs))
            fh.write(f"{p.id} {' '.join(repr(float(x)) for x in p.xyz)} {' '.join(str(int(c)) for c in p.rgb)} "
                     f"{p.error!r} {track}\n")


# ------------------------------------------------------------------ binary


class _Reader:
    """Little-endian struct reader that names the file and offset on truncation."""

    def __init__(self, path: Path):
        self.path = path
        try:
            self.data = path.read_bytes()
        except OSError as exc:
            raise TransCampError(f"cannot read {path}: {exc.strerror or exc}") from None
        self.pos = 0

    def read(self, fmt: str):
        size = struct.calcsize("<" + fmt)
        if self.pos + size > len(self.data):
            raise TransCampError(f"{self.path}: truncated at byte {self.pos}")
        out = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += size
        return out

    def array(self, dtype: list[tuple[str, str]], count: int) -> np.ndarray:
        """``count`` records of a structured little-endian ``dtype`` (checked against the bytes left)."""
        dt = np.dtype(dtype)
        if count * dt.itemsize > len(self.data) - self.pos:
            raise TransCampError(f"{self.path}: truncated at byte {self.pos} (needs {count} records)")
        out = np.frombuffer(self.data, dtype=dt, count=count, offset=self.pos)
        self.pos += count * dt.itemsize
        return out

    def string(self) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise TransCampError(f"{self.path}: truncated string at byte {self.pos}")
        try:
            s = self.data[self.pos:end].decode("utf-8")
        except UnicodeDecodeError:
            raise TransCampError(f"{self.path}: the name at byte {self.pos} is not UTF-8") from None
        self.pos = end + 1
        return s


def read_cameras_binary(path: Path) -> dict[int, Camera]:
    r = _Reader(path)
    cams = {}
    for _ in range(r.read("Q")[0]):
        cid, mid, w, h = r.read("iiQQ")
        if mid not in CAMERA_MODELS:
            raise TransCampError(f"{path}: unknown camera model id {mid} at byte {r.pos}")
        name, n = CAMERA_MODELS[mid]
        cams[cid] = _camera(cid, name, w, h, np.array(r.read("d" * n)), f"{path} (camera {cid})")
    return cams


def read_images_binary(path: Path) -> dict[int, Image]:
    r = _Reader(path)
    images = {}
    for _ in range(r.read("Q")[0]):
        iid, *vals, cid = r.read("idddddddi")
        name = r.string()
        pts = r.array([("x", "<f8"), ("y", "<f8"), ("id", "<i8")], r.read("Q")[0])
        images[iid] = Image(iid, np.array(vals[:4]), np.array(vals[4:]), cid, name,
                            np.stack([pts["x"], pts["y"]], 1), pts["id"].astype(np.int64))
    return images


def read_points3d_binary(path: Path) -> dict[int, Point3D]:
    r = _Reader(path)
    points = {}
    for _ in range(r.read("Q")[0]):
        pid, x, y, z, cr, cg, cb, err = r.read("QdddBBBd")
        track = r.array([("image", "<i4"), ("point2d", "<i4")], r.read("Q")[0])
        points[pid] = Point3D(pid, np.array([x, y, z]), np.array([cr, cg, cb], np.uint8), err,
                              track["image"].astype(np.int64), track["point2d"].astype(np.int64))
    return points


def write_binary(folder: Path, cameras: dict[int, Camera], images: dict[int, Image],
                 points: dict[int, Point3D] | None = None) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    out = [struct.pack("<Q", len(cameras))]
    for c in cameras.values():
        out.append(struct.pack("<iiQQ", c.id, MODEL_IDS[c.model][0], c.width, c.height))
        out.append(struct.pack("<" + "d" * len(c.params), *c.params))
    (folder / "cameras.bin").write_bytes(b"".join(out))
    out = [struct.pack("<Q", len(images))]
    for im in images.values():
        out.append(struct.pack("<idddddddi", im.id, *im.qvec, *im.tvec, im.camera_id))
        out.append(im.name.encode("utf-8") + b"\0")
        out.append(struct.pack("<Q", len(im.xys)))
        for (x, y), p in zip(im.xys.tolist(), im.point3d_ids.tolist()):
            out.append(struct.pack("<ddq", x, y, p))
    (folder / "images.bin").write_bytes(b"".join(out))
    points = points or {}
    out = [struct.pack("<Q", len(points))]
    for p in points.values():
        out.append(struct.pack("<QdddBBBd", p.id, *p.xyz, *(int(c) for c in p.rgb), p.error))
        out.append(struct.pack("<Q", len(p.image_ids)))
        for a, b in zip(p.image_ids.tolist(), p.point2d_idxs.tolist()):
            out.append(struct.pack("<ii", a, b))
    (folder / "points3D.bin").write_bytes(b"".join(out))


# ------------------------------------------------------------------ model and dataset


def find_model(root: Path) -> tuple[Path, str]:
    """(model folder, ".txt" | ".bin"), looking in ROOT/sparse/0, ROOT/sparse and ROOT."""
    for folder in (root / "sparse" / "0", root / "sparse", root):
        for ext in (".bin", ".txt"):
            if all((folder / f"{n}{ext}").exists() for n in ("cameras", "images")):
                return folder, ext
    raise TransCampError(f"colmap: no cameras/images .txt or .bin model in {root}, {root}/sparse or {root}/sparse/0")


def read_model(folder: Path, ext: str, points: bool = True):
    """(cameras, images, points3D) of a model; points3D is {} when absent or not asked for."""
    if ext == ".bin":
        cams, imgs = read_cameras_binary(folder / "cameras.bin"), read_images_binary(folder / "images.bin")
        pts = read_points3d_binary(folder / "points3D.bin") if points and (folder / "points3D.bin").exists() else {}
    else:
        cams, imgs = read_cameras_text(folder / "cameras.txt"), read_images_text(folder / "images.txt")
        pts = read_points3d_text(folder / "points3D.txt") if points and (folder / "points3D.txt").exists() else {}
    return cams, imgs, pts


def write_model(folder: Path, cameras, images, points=None, binary: bool = False) -> None:
    (write_binary if binary else write_text)(Path(folder), cameras, images, points)


def intrinsics(cam: Camera, size: tuple[int, int], cameras_file: Path, image: Path):
    """(K, OpenCV distortion or None) of ``cam`` for an image on disk of ``size``; ``(None, None)`` for
    a model that is not OpenCV's pinhole + distortion (fisheye, FOV, thin prism)."""
    try:
        dist = cam.distortion()
    except ValueError:
        return None, None
    source = f"{cameras_file} (camera {cam.id}, {cam.width}x{cam.height})"
    K = common.check_intrinsics(cam.K(), source)
    return common.scale_intrinsics(K, (cam.width, cam.height), size, source, image), dist


def read(root: Path, scene: str | None = None, skip_unreadable: bool = False,
         official_split: bool = True) -> Dataset:
    root = Path(root) / scene if scene else Path(root)
    folder, ext = find_model(root)
    cams, imgs, _ = read_model(folder, ext, points=False)
    frames: list[Frame] = []
    skipped: list[str] = []
    other_model: list[str] = []
    listed: dict[str, str] = {}
    model_file = folder / f"images{ext}"
    if not imgs:
        raise TransCampError(f"colmap: {model_file} lists no images")
    for im in sorted(imgs.values(), key=lambda im: im.name):
        source = common.where(model_file, im.line) if im.line is not None else f"{model_file} (image {im.id})"
        if im.camera_id not in cams:
            raise TransCampError(f"{source}: image {im.name} uses camera {im.camera_id}, which "
                                 f"{folder / f'cameras{ext}'} does not define")
        q, t = common.w2c_quat_to_qt(im.qvec, t_w2c=im.tvec, path=model_file, line=im.line)
        image, name = common.inside_root(root, im.name, source, folder="images")
        if name in listed:
            raise TransCampError(f"{source}: image {im.name} is listed twice (also {listed[name]})")
        listed[name] = source
        size = common.check_image(image, skip_unreadable, skipped, name, context=source)
        if size is None:
            continue
        K, dist = intrinsics(cams[im.camera_id], size, folder / f"cameras{ext}", image)
        if K is None:
            other_model.append(name)
        frames.append(Frame(name=name, image=image, q=q, t=t, sequence="", index=len(frames), split="",
                            K=K, distortion=dist))
    common.warn_left_out("unreadable images skipped", skipped, root)
    common.warn_left_out("images of a fisheye/FOV/thin-prism camera (K is None)", other_model, root)
    return Dataset(format="colmap", root=root, scene=scene, units="scene units", frames=frames, skipped=skipped)
