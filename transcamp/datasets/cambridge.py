"""Cambridge Landmarks (PoseNet; King's College, Shop Facade, ...).

Layout: ``SCENE/dataset_train.txt`` and ``SCENE/dataset_test.txt``, 3 header lines, then
``seqN/frameXXXXX.png X Y Z W P Q R`` per image, and ``SCENE/reconstruction.nvm``. Pose
convention (VisualSFM): ``X Y Z`` is the **camera centre** in world coordinates (metres,
approximately) and ``W P Q R`` a w-first **world-to-camera** rotation quaternion; the reader
inverts the rotation (camera-to-world) and keeps the centre. Camera axes are VisualSFM's: x right,
y down, z forward (OpenCV). The sequence is the image's folder (``seq1``, or ``img_east`` in
Street); the index is the number in the file name (capture order). An image listed twice (in one
list or in both) is an error, and so is a path that leaves the scene folder.

Intrinsics come from ``reconstruction.nvm`` (VisualSFM ``NVM_V3``: per image a focal length and one
radial distortion), matched to the lists by image path without extension (the NVM names the
``.jpg`` the reconstruction was run on, the lists the published ``.png``). As DSAC* and hloc do, the
focal length is that of the published 1920x1080 images (:data:`NVM_IMAGE_SIZE`) and the principal
point is the image centre; K is scaled to the images on disk (a size that is not a resize of
1920x1080 is an error). VisualSFM's distortion applies to the *measured* point,
``x_undistorted = x (1 + r |x|^2)`` in focal-normalised coordinates; its inverse is given as OpenCV
coefficients ``(k1, k2, 0, 0, k3)`` fitted over the image (:func:`nvm_to_opencv`: under 0.01 px for
|r| <= 0.1 at Cambridge's focal lengths, ~1670 px; a fit worse than 0.5 px is an error). Without
the NVM file, K is None (with a warning).
"""

from __future__ import annotations

import posixpath
import re
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np

from transcamp.datasets import common
from transcamp.datasets.frame import Dataset, Frame
from transcamp.errors import TransCampError

DEFAULT_SPLIT_EVERY = None  # official dataset_train.txt / dataset_test.txt
HEADER_LINES = 3
NVM_IMAGE_SIZE = (1920, 1080)  # the published images, whose pixels the NVM focal lengths are in
_NUM_RE = re.compile(r"(\d+)")
_IMAGE_RE = re.compile(r"\.(png|jpe?g)\b", re.IGNORECASE)  # an image entry, out of place in the header


def read_list(path: Path) -> list[tuple[str, np.ndarray, np.ndarray, int]]:
    """Entries ``(relative image path, c2w q, camera centre, line number)`` of a dataset_*.txt."""
    lines = common.read_lines(path)
    for lineno, line in enumerate(lines[:HEADER_LINES], 1):
        if _IMAGE_RE.search(line):
            raise TransCampError(f"{path}:{lineno}: an image entry in the {HEADER_LINES} header lines (a header line "
                                 "missing?)")
    entries = []
    for lineno, line in enumerate(lines[HEADER_LINES:], HEADER_LINES + 1):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) != 8:
            raise TransCampError(f"{path}:{lineno}: expected 'path X Y Z W P Q R', found {len(tokens)} fields")
        values = common.parse_floats(tokens[1:], path, lineno, 7)
        q, t = common.w2c_quat_to_qt(values[3:], center=values[:3], path=path, line=lineno)
        entries.append((tokens[0].replace("\\", "/"), q, t, lineno))
    return entries


@dataclass
class NvmCamera:
    focal: float  # pixels of the images the reconstruction ran on
    radial: float  # VisualSFM's normalised measurement distortion r
    line: int


def _nvm_key(name: str) -> str:
    """An image path normalised (``/``-separated, no ``.`` or ``..``) and without its extension."""
    return PurePosixPath(posixpath.normpath(name.replace("\\", "/"))).with_suffix("").as_posix()


def read_nvm_cameras(path: Path) -> dict[str, NvmCamera]:
    """The cameras of the first model of an ``NVM_V3`` file, keyed by :func:`_nvm_key` of their image.

    Camera lines are ``NAME FOCAL QW QX QY QZ CX CY CZ R 0`` (``NVM_V3_R9T``: 9 rotation values).
    Only the camera section is read (the points that follow can be large).
    """
    cams: dict[str, NvmCamera] = {}
    count = None
    rot = 4
    try:
        fh = open(path, "rb")
    except OSError as exc:
        raise TransCampError(f"cannot read {path}: {exc.strerror or exc}") from None
    with fh:
        for lineno, raw in enumerate(fh, 1):
            try:
                tokens = raw.decode("utf-8-sig" if lineno == 1 else "utf-8").split()
            except UnicodeDecodeError:
                raise TransCampError(f"{path}:{lineno}: not UTF-8 text") from None
            if lineno == 1:
                if not tokens or tokens[0] not in ("NVM_V3", "NVM_V3_R9T"):
                    raise TransCampError(f"{path}:1: expected the header NVM_V3, found {raw[:40]!r}")
                if len(tokens) > 1:
                    raise TransCampError(f"{path}:1: NVM calibration options ({' '.join(tokens[1:])}) are not "
                                         "supported: expected the plain NVM_V3 header of Cambridge Landmarks")
                rot = 9 if tokens[0] == "NVM_V3_R9T" else 4
                continue
            if not tokens:
                continue
            if count is None:
                if len(tokens) != 1 or not tokens[0].isdigit():
                    raise TransCampError(f"{path}:{lineno}: expected the number of cameras, found {raw[:40]!r}")
                count = int(tokens[0])
                if count == 0:
                    break
                continue
            n = 1 + 1 + rot + 3 + 2
            if len(tokens) != n:
                raise TransCampError(f"{path}:{lineno}: expected 'NAME FOCAL {'QW QX QY QZ' if rot == 4 else 'R[9]'} "
                                     f"CX CY CZ R 0' ({n} fields), found {len(tokens)}")
            values = common.parse_floats(tokens[1:], path, lineno)
            focal, radial = float(values[0]), float(values[-2])
            if not (np.isfinite(values).all() and focal > 0):
                raise TransCampError(f"{path}:{lineno}: invalid camera (focal length {focal:g}, distortion "
                                     f"{radial:g}; need finite values and a positive focal length)")
            key = _nvm_key(tokens[0])
            if key in cams:
                raise TransCampError(f"{path}:{lineno}: image {tokens[0]} is listed twice (also at line "
                                     f"{cams[key].line})")
            cams[key] = NvmCamera(focal, radial, lineno)
            if len(cams) == count:
                break
    if count is None or len(cams) < count:
        raise TransCampError(f"{path}: ends after {len(cams)} of {count if count is not None else '?'} cameras")
    return cams


def nvm_to_opencv(radial: float, focal: float, half_diagonal: float, tol_px: float = 0.5) -> np.ndarray | None:
    """OpenCV ``(k1, k2, 0, 0, k3)`` whose distortion inverts VisualSFM's ``x_u = x_d (1 + r |x_d|^2)``
    over an image of ``half_diagonal`` pixels (focal length ``focal`` pixels).

    None when ``radial`` is 0. A distortion that folds the image over, or that the fit cannot follow
    to ``tol_px``, raises ValueError.
    """
    if radial == 0:
        return None
    rho_d = np.linspace(0.0, half_diagonal / focal, 64)[1:]
    if np.any(1 + 3 * radial * rho_d**2 <= 0):
        raise ValueError(f"radial distortion {radial:g} folds the image over")
    rho_u = rho_d * (1 + radial * rho_d**2)
    A = np.stack([rho_u**2, rho_u**4, rho_u**6], 1)
    k = np.linalg.lstsq(A, rho_d / rho_u - 1, rcond=None)[0]
    err = focal * np.abs(rho_u * (1 + A @ k) - rho_d).max()
    if err > tol_px:
        raise ValueError(f"radial distortion {radial:g} has no OpenCV equivalent within {tol_px} px ({err:.2f} px)")
    return np.array([k[0], k[1], 0.0, 0.0, k[2]])


def _intrinsics(cam: NvmCamera, size: tuple[int, int], nvm: Path, image: Path):
    """(K of the image on disk, OpenCV distortion) of one NVM camera."""
    source = f"{nvm}:{cam.line}"
    w, h = NVM_IMAGE_SIZE
    K = common.scale_intrinsics(common.pinhole(cam.focal, cam.focal, w / 2, h / 2), NVM_IMAGE_SIZE, size,
                                f"{source} (NVM focal lengths are for the published {w}x{h} images)", image)
    try:
        dist = nvm_to_opencv(cam.radial, cam.focal, float(np.hypot(w / 2, h / 2)))
    except ValueError as exc:
        raise TransCampError(f"{source}: {exc}") from None
    return K, dist


def read(root: Path, scene: str | None = None, skip_unreadable: bool = False,
         official_split: bool = True) -> Dataset:
    folder = Path(root) / scene if scene else Path(root)
    files = {"train": folder / "dataset_train.txt", "test": folder / "dataset_test.txt"}
    for path in files.values():
        if not path.exists():
            raise TransCampError(f"cambridge: {path} is missing")
    nvm = folder / "reconstruction.nvm"
    cams = read_nvm_cameras(nvm) if nvm.exists() else None
    if cams is None:
        common.warn(f"cambridge: no {nvm}: K is None, so two-view edges and pose refinement are off")
    frames: list[Frame] = []
    skipped: list[str] = []
    no_camera: list[str] = []
    listed: dict[str, str] = {}
    positions: dict[str, int] = {}
    entries = {split: read_list(path) for split, path in files.items()}
    if not any(entries.values()):
        raise TransCampError(f"cambridge: {files['train']} and {files['test']} list no images")
    for split, path in files.items():
        for rel, q, t, lineno in entries[split]:
            source = f"{path}:{lineno}"
            image, name = common.inside_root(folder, rel, source)
            if name in listed:
                raise TransCampError(f"{source}: image {name} is listed twice (also at {listed[name]}); "
                                     "an image belongs to one split")
            listed[name] = source
            size = common.check_image(image, skip_unreadable, skipped, name, context=source)
            if size is None:
                continue
            K = dist = None
            if cams is not None:
                cam = cams.get(_nvm_key(name))
                if cam is None:
                    no_camera.append(name)
                else:
                    K, dist = _intrinsics(cam, size, nvm, image)
            seq = name.rsplit("/", 1)[0] if "/" in name else ""
            m = _NUM_RE.findall(PurePosixPath(name).stem)
            index = int(m[-1]) if m else positions.get(seq, 0)
            positions[seq] = positions.get(seq, 0) + 1
            frames.append(Frame(name=name, image=image, q=q, t=t, sequence=seq, index=index,
                                split=split if official_split else "", K=K, distortion=dist))
    common.warn_left_out("unreadable images skipped", skipped, folder)
    common.warn_left_out(f"images without a camera in {nvm.name} (K is None)", no_camera, folder)
    return Dataset(format="cambridge", root=folder, scene=scene, units="m", frames=frames, skipped=skipped)
