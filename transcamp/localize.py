"""`transcamp localize`: poses of new images of a trained scene (a folder or a video).

Inputs: a folder of images (recursive, ``--glob`` to select, sorted by relative path; names in
the output are those paths) or a
video file (decoded with PyAV, OpenCV as fallback; frames saved as PNG in the work folder and
named ``VIDEO_STEM/frame-NNNNNN.png``, ``NNNNNN`` the frame's index in the video). ``--every K``
keeps every K-th image or video frame.

Graphs: ``--sequential`` (the default for a video) cuts the images, in order, into consecutive
windows of ``--window`` frames and matches each frame with the next ``(window - 1) * skip``
frames; ``--unordered`` (the default for a folder) gives every image a window of its most similar
images by backbone descriptor and matches the pairs inside those windows. Features, matches and
embeddings are computed with the run's graph settings into a temporary cache, where the matches
are only held in memory (``--cache DIR`` keeps the cache, match files included, for a rerun).
The images' local features start in a thread before anything heavy loads (:func:`early_features`).
The prediction itself is ``localizer.Localizer``'s: on the CPU the run's network is exported to
ONNX at its first localize and predicts from there in ONNX Runtime, so that later runs never
import torch (``transcamp.exported``, which says when the network stays in PyTorch;
``--engine`` chooses).

Output: a poses file ``name tx ty tz qw qx qy qz`` (camera-to-world, the training data's units)
with a ``#`` header naming the run, its engine (``pytorch`` or ``onnxruntime``), the input and
the mode. A frame whose window gave it no verified match still gets a pose (the network
regresses it from its image alone) and is flagged by a line ``# no-edges: NAME`` after the
header, one per such frame (``grep '^# no-edges:'``). Each pose line ends with its confidence,
``# inliers=I matches=M ratio=R path=P ok=0|1`` (``posefile.Confidence``, ``transcamp.confidence``):
``ok=0`` flags a pose not to be trusted (``grep 'ok=0'``).

``--refine`` (docs/refine.md) refines the poses against a map of the run's training views, with
the camera of ``--intrinsics`` or, without it, the training views' own camera for images of their
size: the poses file holds the refined poses, ``OUT_raw.txt`` (same folder and suffix) the
network's, and ``OUT_refine.csv`` the per-frame refine report.
"""

from __future__ import annotations

import argparse
import re
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

from transcamp.cliargs import (
    RefineRequest,
    add_correction_arguments,
    add_refine_arguments,
    correction_request,
    refine_request,
)
from transcamp.config import needs_graph
from transcamp.errors import TransCampError
from transcamp.exported import read_run_config
from transcamp.graph.features import FeatureSettings, FeatureThread
from transcamp.graph.prepare import graph_settings
from transcamp.io import OutputKind, check_output, files_of
from transcamp.localizer import ENGINES, Localizer, check_intrinsics, frame_name, query_frames, training_camera
from transcamp.posefile import POSES_FILE, Confidence, write_poses
from transcamp.refine import format_report
from transcamp.refine.pipeline import REPORT_COLUMNS
from transcamp.runs import RUN_FILES, run_folder

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")
VIDEO_EXTS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".flv")
NO_EDGES_PREFIX = "no-edges:"
REFINE_REPORT = OutputKind("a refine report", marker=",".join(REPORT_COLUMNS))


@dataclass
class LocalizeResult:
    """Predicted poses of the query images and where they were written."""

    out: Path
    names: list[str]
    q: np.ndarray
    t: np.ndarray
    no_edge: np.ndarray
    variant: str
    mode: str
    window: int
    refine: Any = None              # RefineReport with --refine (q, t are then the refined poses)
    q_raw: np.ndarray | None = None
    t_raw: np.ndarray | None = None
    windows: list | None = None     # the windows predicted (indices into names)
    engine: str = ""                # what predicted them (predict.Engine.name)
    confidence: Confidence | None = None  # each pose's (Prediction.confidence)


def is_video(path: Path) -> bool:
    return path.is_file() and path.suffix.lower() in VIDEO_EXTS


def list_images(folder: Path, every: int = 1, pattern: str = "*") -> list[Path]:
    """Image files under ``folder`` matching ``pattern`` (recursive), sorted by relative path, every ``every``-th."""
    if not folder.is_dir():
        raise TransCampError(f"--images {folder}: not a folder or video file")
    if Path(pattern).is_absolute() or ".." in Path(pattern).parts:
        raise TransCampError(f"--glob {pattern!r}: a pattern inside --images {folder} (no absolute path, no '..')")
    paths = sorted((p for p in folder.rglob(pattern) if p.is_file() and p.suffix.lower() in IMAGE_EXTS),
                   key=lambda p: p.relative_to(folder).as_posix())
    paths = paths[::every]
    if not paths:
        raise TransCampError(f"--images {folder}: no images matching {pattern!r} ({', '.join(IMAGE_EXTS)})")
    return paths


def _decode_pyav(path: Path, every: int):
    import av

    with av.open(str(path)) as container:
        if not container.streams.video:
            raise TransCampError(f"--images {path}: the file has no video stream")
        stream = container.streams.video[0]
        for i, frame in enumerate(container.decode(stream)):
            if i % every == 0:
                yield i, frame.to_ndarray(format="rgb24")


def _decode_opencv(path: Path, every: int):
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise TransCampError(f"--images {path}: OpenCV cannot open the video")
    try:
        i = 0
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            if i % every == 0:
                yield i, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            i += 1
    finally:
        cap.release()


def stated_frame_count(path: Path) -> int | None:
    """How many frames the container says the video has (None when it does not say)."""
    cap = cv2.VideoCapture(str(path))
    try:
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else 0
    finally:
        cap.release()
    return n if n > 0 else None


def decode_video(path: Path, out_dir: Path, every: int = 1, backend: str = "auto") -> list[Path]:
    """Decode every ``every``-th frame of a video to ``out_dir/STEM/frame-NNNNNN.png``.

    ``backend``: ``pyav``, ``opencv`` or ``auto`` (PyAV when installed, else OpenCV). A video that
    decodes to fewer frames than its container lists (a file cut short) gets a warning on stderr.
    """

    if backend not in ("auto", "pyav", "opencv"):
        raise TransCampError(f"--decoder {backend!r}: choose auto, pyav or opencv")
    if backend == "auto":
        try:
            import av  # noqa: F401

            backend = "pyav"
        except ImportError:
            backend = "opencv"
    decoder = _decode_pyav if backend == "pyav" else _decode_opencv
    folder = out_dir / path.stem
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    try:
        for i, rgb in decoder(path, every):
            target = folder / f"frame-{i:06d}.png"
            if not cv2.imwrite(str(target), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
                raise TransCampError(f"{target}: cannot write the decoded frame")
            written.append(target)
    except TransCampError:
        raise
    except Exception as exc:
        raise TransCampError(f"--images {path}: cannot decode the video with {backend}: "
                             f"{type(exc).__name__}: {exc}") from exc
    if not written:
        raise TransCampError(f"--images {path}: no frames decoded")
    stated = stated_frame_count(path)
    decoded = int(written[-1].stem.split("-")[-1]) + 1  # at least; up to every - 1 more were skipped
    if stated is not None and decoded + every - 1 < stated:
        print(f"transcamp localize: warning: --images {path}: decoded {decoded} of the {stated} frames the "
              "container lists (the file may be cut short); poses are written for the decoded frames only",
              file=sys.stderr)
    return written


def read_intrinsics(path: Path | None) -> np.ndarray | None:
    """``--intrinsics``: a 3x3 camera matrix in a text file (of the images as stored): positive
    focal lengths, last row ``0 0 1``, as the dataset readers require."""
    if path is None:
        return None
    try:
        K = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as exc:
        raise TransCampError(f"--intrinsics {path}: cannot read a 3x3 matrix ({exc})") from exc
    return check_intrinsics(K, f"--intrinsics {path}")


def check_intrinsics_sizes(K: np.ndarray | None, paths: Sequence[Path], option: Path | str | None) -> None:
    """One ``--intrinsics`` is one camera: refuse images of several sizes, or a principal point
    outside the images (a K given for another image size), before any work on them."""
    if K is None:
        return
    from PIL import Image, UnidentifiedImageError

    sizes: dict[tuple[int, int], list[Path]] = {}
    for p in paths:
        try:
            with Image.open(p) as im:
                sizes.setdefault(im.size, []).append(p)
        except (OSError, UnidentifiedImageError) as exc:
            raise TransCampError(f"image {p} is unreadable ({exc})") from exc
    if len(sizes) > 1:
        listed = "; ".join(f"{w}x{h}: {len(ps)}, e.g. {ps[0].name}" for (w, h), ps in sorted(sizes.items()))
        raise TransCampError(f"--intrinsics {option}: one camera matrix for images of {len(sizes)} sizes ({listed}); "
                             "localize the images of one camera at a time")
    (size,) = sizes
    check_intrinsics(K, f"--intrinsics {option}", size)


def early_features(checkpoint: str | Path, images: str | Path, every: int = 1,
                   pattern: str = "*") -> FeatureThread | None:
    """Start describing a folder's images in a thread, with the run's feature settings, before
    the run loads (``Localizer.from_run``; in PyTorch, 3-4 s of start-up); None where the run matches
    no pairs or the input is not a readable folder of images (:func:`localize` then reports what
    is wrong)."""
    cfg = read_run_config(run_folder(checkpoint, "--checkpoint"))
    try:
        graph, model = cfg["graph"], cfg["model"]
        if not (needs_graph(model["variant"]) or model.get("anchor_geometry")):
            return None
        settings = FeatureSettings(graph["features"], int(graph["max_keypoints"]), graph["long_side"])
        root = Path(images)
        paths = list_images(root, every, pattern) if root.is_dir() and every >= 1 else []
    except (OSError, TypeError, KeyError, ValueError, TransCampError):
        return None
    return FeatureThread(settings, [(frame_name(p, root), p.resolve()) for p in paths]) if paths else None


def refine_outputs(out: Path) -> tuple[Path, Path]:
    """The files ``--refine`` writes beside ``out``: the network's poses and the per-frame report."""
    return out.with_name(f"{out.stem}_raw{out.suffix}"), out.with_name(f"{out.stem}_refine.csv")


def check_outputs(out: str | Path, checkpoint: str | Path, images: str | Path, intrinsics: str | Path | None,
                  refine, force: bool = False) -> Path:
    """``--out`` (and with ``--refine`` the files beside it), before any work (``io.check_output``):
    never the run's files, the video or an image of the folder or the intrinsics; an existing
    one replaced only when it is a poses file (a refine report), or with ``force``."""
    out = Path(out)
    folder = run_folder(checkpoint, "--checkpoint")
    inputs = [Path(checkpoint), *(folder / n for n in RUN_FILES), intrinsics]
    refined = refine_outputs(out) if refine is not None else ()
    for path, kind in [(out, POSES_FILE), *zip(refined, (POSES_FILE, REFINE_REPORT))]:
        check_output(path, "--out", kind, files_of(images, *inputs), force)
    return out


def localize(checkpoint: str | Path, images: str | Path, out: str | Path, sequential: bool | None = None,
             window: int | None = None, skip: int | None = None, every: int = 1, device: str = "auto",
             cache_dir: str | Path | None = None, intrinsics: str | Path | None = None, decoder: str = "auto",
             pattern: str = "*", progress: bool = True, refine: RefineRequest | None = None,
             early: FeatureThread | None = None, correction: dict | None = None,
             force: bool = False, engine: str = "auto") -> LocalizeResult:
    """Predict the poses of a folder of images or a video and write the poses file ``out``
    (checked first: :func:`check_outputs`; ``force`` replaces a file of another kind).

    ``refine``: refine them against the map of the run's training views (``RefineRequest``;
    True: with the run's settings), with ``intrinsics`` or the training views' camera. ``early``:
    features of the images begun before (:func:`early_features`), taken where its settings are
    the run's. ``correction``: ``{"scale": S, "threshold": T}`` for an anchored run
    (``Run.set_correction``; None keeps the run's). ``engine``: ``Localizer.from_run``'s.
    """
    refine = RefineRequest.of(refine)
    out = check_outputs(out, checkpoint, images, intrinsics, refine, force)
    if every < 1:
        raise TransCampError(f"--every must be >= 1, got {every}")
    images = Path(images)
    if not images.exists():
        raise TransCampError(f"--images {images}: no such folder or video file")
    video = is_video(images)
    if images.is_file() and not video:
        raise TransCampError(f"--images {images}: not a folder or a video ({', '.join(VIDEO_EXTS)})")
    sequential = video if sequential is None else sequential
    loc = Localizer.from_run(checkpoint, engine, device, refine, correction, option="--checkpoint")
    run = loc.run
    window, skip = loc.window_settings(window, skip)
    K = read_intrinsics(Path(intrinsics) if intrinsics is not None else None)
    with tempfile.TemporaryDirectory(prefix="transcamp-localize-") as tmp:
        work = Path(tmp)
        if video:
            paths, root = decode_video(images, work / "frames", every, decoder), work / "frames"
        else:
            paths, root = list_images(images, every, pattern), images
        check_intrinsics_sizes(K, paths, intrinsics)
        distortion = None
        if refine is not None and K is None:
            K, distortion = training_camera(loc.training_frames(), paths)
            print(f"transcamp localize: --refine with the training views' camera (fx {K[0, 0]:g}, fy {K[1, 1]:g}, "
                  f"cx {K[0, 2]:g}, cy {K[1, 2]:g}{', with its distortion' if distortion is not None else ''}); "
                  "give --intrinsics for images of another camera", file=sys.stderr)
        frames = query_frames(paths, root, sequential, K, distortion)
        computed = None
        if early is not None:
            done = early.collect()
            if early.settings.matches(graph_settings(run.config["graph"])):
                computed = {f.name: done[f.name] for f in frames if f.name in done}
        pred = loc.predict(frames, Path(cache_dir) if cache_dir is not None else work / "cache", window, skip,
                           unordered=not sequential, persist=cache_dir is not None, computed=computed,
                           progress=progress)  # (a temporary cache: its matches are only held in memory)
    q, t, report, shrink = pred.q, pred.t, pred.report, loc.correction
    names = [f.name for f in frames]
    no_edge = np.asarray(pred.extras["no_edge"], bool) if pred.graph else np.zeros(len(frames), bool)
    confidence = pred.confidence(run.config)
    mode = "sequential" if sequential else "unordered"
    header = [f"transcamp localize: run {run.run_dir} (variant {run.variant}, step {run.step}, engine "
              f"{loc.engine.name})",
              f"input {images} ({'video' if video else 'folder'}, every {every}), {len(frames)} frames, "
              f"{mode} windows of {window} (skip {skip}); translation in the training data's units" +
              (f"; learned correction: scale {shrink['correction_scale']:g}, threshold "
               f"{shrink['correction_threshold']:g}" if shrink else ""),
              f"frames without a verified match in their window: {int(no_edge.sum())} "
              f"(listed as '# {NO_EDGES_PREFIX} NAME')" if pred.graph else
              f"variant {run.variant}: no view graph (every image regressed alone)",
              f"poses not to be trusted: {int((~confidence.ok).sum())} of {len(frames)} (ok=0 at the end of "
              "their line)"]
    header += [f"{NO_EDGES_PREFIX} {n}" for n, flag in zip(names, no_edge) if flag]
    if report is not None:
        raw_path, csv_path = refine_outputs(out)
        raw = write_poses(raw_path, names, pred.q_raw, pred.t_raw,
                          comment="\n".join(header + ["poses before --refine"]))
        report.write_csv(csv_path)
        header += [f"{format_report(report.summary())}", f"network poses in {raw.name}, per-frame report in "
                   f"{csv_path.name}"]
    out = write_poses(out, names, q, t, comment="\n".join(header), confidence=confidence)
    return LocalizeResult(out, names, q, t, no_edge, run.variant, mode, window, report, pred.q_raw, pred.t_raw,
                          pred.windows, loc.engine.name, confidence)


def read_engine(path: str | Path) -> str | None:
    """The engine named in the header of a poses file written by ``localize`` (None: not named)."""
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        if not line.startswith("#"):
            break
        found = re.search(r"\bengine (\w+)\)", line)
        if found:
            return found.group(1)
    return None


def read_no_edges(path: str | Path) -> list[str]:
    """Names flagged ``# no-edges: NAME`` in a poses file written by ``localize``."""
    out = []
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        body = line.lstrip("#").strip()
        if line.startswith("#") and body.startswith(NO_EDGES_PREFIX):
            out.append(body[len(NO_EDGES_PREFIX):].strip())
    return out


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, type=Path,
                        help="run directory of `transcamp train` (or its checkpoint.pt)")
    parser.add_argument("--images", required=True, type=Path, help="folder of images or a video file")
    parser.add_argument("--out", required=True, type=Path, help="poses file to write")
    parser.add_argument("--force", action="store_true",
                        help="replace an existing --out that is not a poses file (never an input)")
    order = parser.add_mutually_exclusive_group()
    order.add_argument("--sequential", dest="sequential", action="store_true", default=None,
                       help="images are a sequence: consecutive windows (default for a video)")
    order.add_argument("--unordered", dest="sequential", action="store_false",
                       help="images are a set: neighbour windows by descriptor (default for a folder)")
    parser.add_argument("--window", type=int, default=None, metavar="N", help="frames per graph (default: the run's)")
    parser.add_argument("--skip", type=int, default=None, metavar="S",
                        help="sequential: every S-th frame inside a window (default: the run's localize.skip, else "
                             "graph.skip)")
    parser.add_argument("--glob", default="*", metavar="PATTERN",
                        help="folder: only images matching PATTERN, e.g. '*.color.png' (default: all images)")
    parser.add_argument("--every", type=int, default=1, metavar="K", help="keep every K-th image / video frame")
    parser.add_argument("--intrinsics", type=Path, default=None,
                        help="3x3 camera matrix of the images as stored (text); enables essential-matrix checks")
    parser.add_argument("--decoder", default="auto", choices=("auto", "pyav", "opencv"), help="video decoder")
    add_refine_arguments(parser, "refine the poses geometrically against a map of the run's training views (with "
                                 "--intrinsics, else the training views' camera for images of their size; writes "
                                 "OUT_raw.txt and OUT_refine.csv too)")
    add_correction_arguments(parser)
    parser.add_argument("--cache", type=Path, default=None, help="keep features/matches here (default: temporary)")
    parser.add_argument("--device", default="auto", help="auto, cpu or cuda[:N] (default auto)")
    parser.add_argument("--engine", default="auto", choices=ENGINES,
                        help="auto: ONNX Runtime from the run's cached export where it can, else PyTorch (default)")
    parser.add_argument("--no-refine", action="store_true",
                        help="do not refine, even where the run chose to (localize.refine, set by `transcamp map`)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run_refines(checkpoint, refine: RefineRequest | None, no_refine: bool) -> RefineRequest | None:
    """What localize refines with: ``--refine``/``--refine-set``, else the run's own choice
    (``localize.refine``, which ``transcamp map`` sets where refinement won on validation), said on
    stderr; ``--no-refine``: never."""
    if no_refine:
        if refine is not None:
            raise TransCampError("--no-refine: not with --refine or --refine-set")
        return None
    if refine is None and ((read_run_config(run_folder(checkpoint, "--checkpoint")) or {}).get("localize")
                           or {}).get("refine"):
        print("transcamp localize: refining, as the run chose on its validation split (localize.refine; "
              "--no-refine gives the network's poses)", file=sys.stderr)
        return RefineRequest()
    return refine


def run(args: argparse.Namespace) -> int:
    refine = run_refines(args.checkpoint, refine_request(args), args.no_refine)
    read_intrinsics(args.intrinsics)  # (checked before the early features' thread starts)
    check_outputs(args.out, args.checkpoint, args.images, args.intrinsics, refine, args.force)
    early = early_features(args.checkpoint, args.images, args.every, args.glob)
    try:
        result = localize(args.checkpoint, args.images, args.out, args.sequential, args.window, args.skip,
                          args.every, args.device, args.cache, args.intrinsics, args.decoder, args.glob,
                          progress=not args.quiet, refine=refine, early=early, correction=correction_request(args),
                          force=args.force, engine=args.engine)
    finally:
        if early is not None:
            early.collect()  # (a thread still inside OpenCV when the interpreter exits aborts the process)
    if result.refine is not None:
        print(f"transcamp localize: {format_report(result.refine.summary())}")
    flagged = int(result.no_edge.sum())
    print(f"transcamp localize: {len(result.names)} poses ({result.mode} windows of {result.window}, "
          f"variant {result.variant}) written to {result.out}")
    untrusted = int((~result.confidence.ok).sum())
    if untrusted:
        print(f"transcamp localize: {untrusted} of {len(result.names)} pose(s) not to be trusted (ok=0 in "
              f"{result.out.name})", file=sys.stderr)
    if flagged:
        print(f"transcamp localize: warning: {flagged} frame(s) had no verified match in their window "
              f"(flagged '# {NO_EDGES_PREFIX}' in {result.out.name})", file=sys.stderr)
    return 0
