"""Local features for the view graph: OpenCV SIFT (default, no weights) or ORB.

Images are read in grey and resized so that their long side is ``long_side`` pixels (never
upscaled); keypoints live in the pixels of that resized image and carry the scale factor back to
the original image. Pixel convention: OpenCV's (pixel centres at integer coordinates), so the
normalised coordinate of ``x`` in an image ``w`` wide is ``(2 x + 1) / w - 1`` — the convention of
``torch.nn.functional.grid_sample(..., align_corners=False)``.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from transcamp.config_keys import FEATURE_METHODS
from transcamp.errors import TransCampError
from transcamp.io import read_gray

METHODS = FEATURE_METHODS
FEATURE_KEYS = ("features", "max_keypoints", "long_side")  # the settings that change a feature file
GLOBAL_SIZE = 16  # side of the thumbnail behind the global descriptor


@dataclass
class Keypoints:
    """Keypoints of one image.

    ``xy [K,2] float32`` pixel coordinates in the image features were computed on (``size`` =
    ``(w, h)``), ``desc [K,D]`` (float32 for SIFT, uint8 for ORB), ``scale = (sx, sy)`` original
    pixels per feature pixel (``(1, 1)`` when the image was not resized).
    """

    xy: np.ndarray
    desc: np.ndarray
    size: tuple[int, int]
    scale: tuple[float, float] = (1.0, 1.0)
    method: str = "sift"
    response: np.ndarray = field(default=None, repr=False)

    def __len__(self) -> int:
        return int(self.xy.shape[0])

    def original_xy(self) -> np.ndarray:
        """Keypoints in pixels of the original image (pixel centres kept at integers)."""
        s = np.asarray(self.scale, dtype=np.float32)
        return ((self.xy + 0.5) * s - 0.5).astype(np.float32)

    def normalized(self, xy: np.ndarray | None = None) -> np.ndarray:
        """Coordinates in ``[-1, 1]`` of ``xy`` (default: all keypoints) for this image size."""
        return normalize_xy(self.xy if xy is None else xy, self.size)

    def scaled_intrinsics(self, K: np.ndarray) -> np.ndarray:
        """Intrinsics of the original image (as in ``Frame.K``) expressed at the feature resolution."""
        K = np.asarray(K, dtype=np.float64)
        sx, sy = self.scale
        S = np.array([[1 / sx, 0, 0.5 / sx - 0.5], [0, 1 / sy, 0.5 / sy - 0.5], [0, 0, 1]])
        return S @ K


def normalize_xy(xy: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Pixel coordinates ``[...,2]`` -> ``[-1, 1]`` (``align_corners=False`` convention)."""
    w, h = size
    xy = np.asarray(xy, dtype=np.float32)
    return np.stack(((2 * xy[..., 0] + 1) / w - 1, (2 * xy[..., 1] + 1) / h - 1), -1).astype(np.float32)


def load_gray(path: str | Path, long_side: int | None = 640) -> tuple[np.ndarray, tuple[float, float]]:
    """Read an image in grey, resized so its long side is at most ``long_side`` (None: as stored).

    Returns ``(gray uint8 HxW, (sx, sy))`` with ``s`` = original pixels per returned pixel.
    """
    gray = read_gray(path)
    h, w = gray.shape
    if long_side and max(h, w) > long_side:
        f = long_side / max(h, w)
        nw, nh = max(1, round(w * f)), max(1, round(h * f))
        gray = cv2.resize(gray, (nw, nh), interpolation=cv2.INTER_AREA)
        return gray, (w / nw, h / nh)
    return gray, (1.0, 1.0)


def _detector(method: str, max_keypoints: int):
    if method == "sift":
        return cv2.SIFT_create(nfeatures=max_keypoints)
    if method == "orb":
        return cv2.ORB_create(nfeatures=max_keypoints)
    raise TransCampError(f"--features: unknown feature method {method!r} (choose from {', '.join(METHODS)})")


def extract(gray_uint8: np.ndarray, method: str = "sift", max_keypoints: int = 1024) -> Keypoints:
    """Detect and describe at most ``max_keypoints`` keypoints (strongest first, deterministic)."""
    gray = np.asarray(gray_uint8)
    if gray.ndim != 2 or gray.dtype != np.uint8:
        raise TransCampError(f"extract: expected a 2-d uint8 grey image, got {gray.dtype} {gray.shape}")
    if max_keypoints < 1:
        raise TransCampError(f"--max-keypoints must be positive, got {max_keypoints}")
    det = _detector(method, max_keypoints)
    kps, desc = det.detectAndCompute(gray, None)
    dim, dtype = (32, np.uint8) if method == "orb" else (128, np.float32)
    if desc is None or not kps:
        return Keypoints(
            np.zeros((0, 2), np.float32),
            np.zeros((0, dim), dtype),
            (gray.shape[1], gray.shape[0]),
            method=method,
            response=np.zeros(0, np.float32),
        )
    xy = np.array([k.pt for k in kps], dtype=np.float32)
    resp = np.array([k.response for k in kps], dtype=np.float32)
    order = np.lexsort((xy[:, 1], xy[:, 0], -resp))[:max_keypoints]
    return Keypoints(
        xy[order],
        np.ascontiguousarray(desc[order].astype(dtype)),
        (gray.shape[1], gray.shape[0]),
        method=method,
        response=resp[order],
    )


def extract_file(
    path: str | Path, method: str = "sift", max_keypoints: int = 1024, long_side: int | None = 640
) -> Keypoints:
    """:func:`load_gray` then :func:`extract`, with the scale factor recorded."""
    gray, scale = load_gray(path, long_side)
    kp = extract(gray, method, max_keypoints)
    kp.scale = scale
    return kp


def global_descriptor(kp_gray: np.ndarray) -> np.ndarray:
    """Cheap global descriptor: 16x16 grey thumbnail, zero mean, unit norm (cosine = dot)."""

    g = (
        cv2.resize(kp_gray, (GLOBAL_SIZE, GLOBAL_SIZE), interpolation=cv2.INTER_AREA)
        .astype(np.float32)
        .ravel()
    )
    g -= g.mean()
    return (g / max(float(np.linalg.norm(g)), 1e-6)).astype(np.float32)


def feature_arrays(settings, image: str | Path, name: str) -> dict[str, np.ndarray]:
    """The feature file of one image: local features, global descriptor, time taken.

    ``settings``: anything with the feature settings' fields (``GraphSettings``, :class:`FeatureSettings`).
    """
    t0 = time.perf_counter()
    gray, scale = load_gray(image, settings.long_side)
    kp = extract(gray, settings.features, settings.max_keypoints)
    glob = global_descriptor(gray)
    sec = time.perf_counter() - t0
    return dict(xy=kp.xy, desc=kp.desc, size=np.array(kp.size, np.int64), scale=np.array(scale, np.float64),
                response=kp.response, glob=glob, seconds=np.float64(sec), name=np.array(name))


@dataclass(frozen=True)
class FeatureSettings:
    """The settings that change a feature file (:data:`FEATURE_KEYS`), without the rest of ``GraphSettings``."""

    features: str
    max_keypoints: int
    long_side: int | None

    def matches(self, settings) -> bool:
        return all(getattr(self, k) == getattr(settings, k) for k in FEATURE_KEYS)


class FeatureThread:
    """Feature files of ``images [(name, path)]``, in order, computed in a background thread.

    ``transcamp localize`` starts one before it imports torch and the network (3-4 s on a small
    machine): OpenCV releases the interpreter lock while it decodes and runs SIFT, so the images
    are described on the core the imports leave idle. :meth:`collect` stops after the image in
    hand and returns what is done; the pool computes the rest. An image that fails is left to
    the pool, which reports it.
    """

    def __init__(self, settings: FeatureSettings, images: list[tuple[str, Path]]):
        self.settings = settings
        self._images = list(images)
        self._done: dict[str, dict[str, np.ndarray]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._work, name="transcamp-features", daemon=True)
        self._thread.start()

    def _work(self) -> None:
        for name, path in self._images:
            if self._stop.is_set():
                return
            try:
                self._done[name] = feature_arrays(self.settings, path, name)
            except Exception:  # noqa: BLE001 - the pool extracts this image again and reports its error
                return

    def collect(self) -> dict[str, dict[str, np.ndarray]]:
        """Stop, and the feature arrays of the images done, by name."""
        self._stop.set()
        self._thread.join()
        return dict(self._done)
