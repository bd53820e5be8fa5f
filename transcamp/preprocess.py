"""Image loading/resizing, image normalisation, translation normalisation, photometric augmentation,
and the image loader of a fine-tuned backbone (:class:`FrameImages`).

Images are scaled so that the short side is 256 (the paper's 341x256 for 4:3 frames) keeping the
aspect ratio. Translations are normalised with training statistics — a mean and ONE scalar scale,
so that the geometry (angles, relative directions) is unchanged. Augmentation is photometric only:
anything geometric would invalidate the poses.
"""

from __future__ import annotations

import hashlib

import cv2
import numpy as np

from transcamp import poses
from transcamp.errors import TransCampError
from transcamp.io import read_rgb
from transcamp.lazy_torch import loaded, torch
from transcamp.model.weights import IMAGENET_MEAN, IMAGENET_STD, backbone_stats


def resized_shape(width: int, height: int, short_side: int) -> tuple[int, int]:
    """(width, height) with the short side scaled to ``short_side`` (aspect kept, rounded)."""
    s = short_side / min(width, height)
    return max(1, round(width * s)), max(1, round(height * s))


def load_image(path, short_side: int | None = 256) -> np.ndarray:
    """HxWx3 uint8 RGB with the short side resized to ``short_side`` (None: full resolution)."""
    image = read_rgb(path)
    if short_side is None:
        return image
    h, w = image.shape[:2]
    size = resized_shape(w, h, short_side)
    interp = cv2.INTER_AREA if size[0] < w else cv2.INTER_LINEAR
    return cv2.resize(image, size, interpolation=interp)


class ImageNormalizer:
    """uint8 HWC image -> float CHW tensor ``(x/255 - mean) / std`` (per channel, RGB)."""

    def __init__(self, mean=IMAGENET_MEAN, std=IMAGENET_STD):
        self.mean = np.asarray(mean, dtype=np.float64).reshape(3)
        self.std = np.asarray(std, dtype=np.float64).reshape(3)
        if np.any(self.std <= 0):
            raise TransCampError(f"image std must be positive, got {self.std.tolist()}")

    @classmethod
    def for_backbone(cls, name: str) -> "ImageNormalizer":
        """The statistics the pretrained backbone was trained with (``model.weights.backbone_stats``)."""
        return cls(*backbone_stats(name))

    def fit(self, frames, max_images: int = 200, short_side: int = 64) -> "ImageNormalizer":
        """Per-dataset mean/std (the paper subtracts the mean pixel) from up to ``max_images`` evenly spaced frames."""
        frames = list(frames)
        if not frames:
            raise TransCampError("ImageNormalizer.fit needs at least one frame")
        step = max(1, len(frames) // max_images)
        total = np.zeros(3)
        total_sq = np.zeros(3)
        count = 0
        for f in frames[::step][:max_images]:
            x = load_image(f.image, short_side).reshape(-1, 3) / 255.0
            total += x.sum(0)
            total_sq += (x * x).sum(0)
            count += len(x)
        self.mean = total / count
        self.std = np.sqrt(np.maximum(total_sq / count - self.mean**2, 0.0)).clip(min=1e-3)
        return self

    def __call__(self, image: np.ndarray) -> torch.Tensor:
        x = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float() / 255.0
        mean = torch.tensor(self.mean, dtype=torch.float32)[:, None, None]
        std = torch.tensor(self.std, dtype=torch.float32)[:, None, None]
        return (x - mean) / std

    def to_dict(self) -> dict:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "ImageNormalizer":
        return cls(d["mean"], d["std"])


class PoseNormalizer:
    """Translation normaliser ``t_norm = (t - mean) / scale`` with ONE scalar scale.

    ``scale`` is the RMS distance of the training camera centres to their mean (1 when they all
    coincide), so that normalised scenes have unit spread whatever their units.
    """

    def __init__(self, mean=(0.0, 0.0, 0.0), scale: float = 1.0):
        self.mean = np.asarray(mean, dtype=np.float64).reshape(3)
        self.scale = float(scale)
        if not np.isfinite(self.mean).all() or not (np.isfinite(self.scale) and self.scale > 0):
            raise TransCampError(f"invalid pose normaliser mean={self.mean.tolist()} scale={self.scale}")

    @classmethod
    def fit(cls, frames) -> "PoseNormalizer":
        """From training frames (objects with ``.t``) or an ``[N, 3]`` array of centres."""
        if isinstance(frames, np.ndarray):
            t = frames.astype(np.float64)
        else:
            t = np.array([np.asarray(f.t, dtype=np.float64) for f in frames]).reshape(-1, 3)
        if t.ndim != 2 or t.shape[1] != 3 or len(t) == 0:
            raise TransCampError("PoseNormalizer.fit needs at least one training frame")
        mean = t.mean(0)
        scale = float(np.sqrt(((t - mean) ** 2).sum(1).mean()))
        return cls(mean, scale if scale > 1e-12 else 1.0)

    def _cast(self, t):
        if loaded() and isinstance(t, torch.Tensor):  # (a tensor means torch is loaded)
            return (torch.as_tensor(self.mean, dtype=t.dtype, device=t.device), self.scale)
        return (self.mean, self.scale)

    def normalize(self, t):
        mean, scale = self._cast(t)
        return (t - mean) / scale

    def denormalize(self, t):
        mean, scale = self._cast(t)
        return t * scale + mean

    def normalize_pose(self, q, t):
        """(canonical unit quaternion, w >= 0; normalised translation)."""
        return poses.quat_canonical(poses.quat_normalize(q)), self.normalize(t)

    def to_dict(self) -> dict:
        return {"mean": self.mean.tolist(), "scale": self.scale}

    @classmethod
    def from_dict(cls, d: dict) -> "PoseNormalizer":
        try:
            return cls(d["mean"], d["scale"])
        except (KeyError, TypeError) as exc:
            raise TransCampError(f"pose normaliser needs 'mean' (3 numbers) and 'scale': {exc}") from None


class PhotometricAugment:
    """Random colour jitter of a uint8 HWC RGB image: brightness, contrast, saturation, hue.

    Strengths follow torchvision's ColorJitter (factor in [1-s, 1+s]; hue shift in [-h, h] turns).
    Pixels never move, so poses and correspondences stay valid. Deterministic given ``rng``.
    """

    def __init__(self, brightness: float = 0.3, contrast: float = 0.3, saturation: float = 0.3,
                 hue: float = 0.05):
        if min(brightness, contrast, saturation, hue) < 0 or hue > 0.5:
            raise TransCampError("PhotometricAugment strengths must be >= 0 (hue <= 0.5)")
        self.brightness, self.contrast, self.saturation, self.hue = brightness, contrast, saturation, hue

    def __call__(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        x = image.astype(np.float32)
        b = rng.uniform(1 - self.brightness, 1 + self.brightness)
        c = rng.uniform(1 - self.contrast, 1 + self.contrast)
        s = rng.uniform(1 - self.saturation, 1 + self.saturation)
        h = rng.uniform(-self.hue, self.hue)
        x = x * b
        grey = x @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
        x = (x - grey.mean()) * c + grey.mean()
        grey = (x @ np.array([0.299, 0.587, 0.114], dtype=np.float32))[..., None]
        x = (x - grey) * s + grey
        out = np.clip(x, 0, 255).round().astype(np.uint8)
        if h != 0.0:
            hsv = cv2.cvtColor(out, cv2.COLOR_RGB2HSV_FULL)
            hsv[..., 0] = (hsv[..., 0].astype(np.int32) + int(round(h * 256))) % 256
            out = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB_FULL)
        return out


def augmented_copy(image: np.ndarray, name: str, copy: int, seed: int = 0, crop: float = 0.0) -> np.ndarray:
    """Copy ``copy`` (>= 1) of frame ``name``: photometric jitter fixed by ``(seed, name, copy)``.

    ``crop`` > 0 also zooms in: a window of ``1 - u * crop`` of each side (u uniform in [0, 1]),
    at a random place, resized back to the full image. The camera's pose is unchanged, only its
    intrinsics (focal length, principal point) are, so the pose label stays right; the view
    graph is built from the original images, whose keypoints and intrinsics stay consistent.
    The same function makes the cached augmented features (frozen backbone) and the augmented
    images of a fine-tuned backbone, so both training modes see the same augmented copies.
    """
    frame_seed = int.from_bytes(hashlib.sha1(f"{name}#{copy}".encode()).digest()[:4], "little")
    rng = np.random.default_rng([seed, frame_seed])
    out = PhotometricAugment()(image, rng)
    if crop > 0:
        h, w = out.shape[:2]
        keep = 1.0 - rng.uniform(0.0, crop)
        cw, ch = max(1, int(round(w * keep))), max(1, int(round(h * keep)))
        x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
        out = cv2.resize(out[y0:y0 + ch, x0:x0 + cw], (w, h), interpolation=cv2.INTER_LINEAR)
    return out


class FrameImages:
    """Frames -> normalised image tensors ``[n,3,H,W]`` for a backbone that trains (fine-tuning).

    Images are resized to ``short_side`` as for the cached features; a batch needs one size, so
    every image is resized to the size of the first one this loader read (frames of one dataset
    share it; a dataset of another aspect ratio is stretched, and a one-time note says so).
    Decoded images are kept in memory up to ``cache_mb`` (they are read again every epoch).
    """

    def __init__(self, backbone: str, short_side: int = 256, seed: int = 0, cache_mb: float = 1024.0,
                 crop: float = 0.0):
        self.short_side, self.seed, self.crop = int(short_side), int(seed), float(crop)
        self.normalize = ImageNormalizer.for_backbone(backbone)
        self.size: tuple[int, int] | None = None
        self._cache: dict[str, np.ndarray] = {}
        self._bytes, self._limit = 0, int(cache_mb * 2**20)
        self._stretched = False

    def _image(self, frame) -> np.ndarray:
        key = str(frame.image)
        img = self._cache.get(key)
        if img is None:
            img = load_image(frame.image, self.short_side)
            h, w = img.shape[:2]
            if self.size is None:
                self.size = (w, h)
            elif (w, h) != self.size:
                if not self._stretched:
                    print(f"transcamp: note: image {frame.image} is {w}x{h} after resizing, the batch size is "
                          f"{self.size[0]}x{self.size[1]}: such images are stretched to it")
                    self._stretched = True
                img = cv2.resize(img, self.size, interpolation=cv2.INTER_AREA)
            if self._bytes + img.nbytes <= self._limit:
                self._cache[key] = img
                self._bytes += img.nbytes
        return img

    def __call__(self, frames, copies=None) -> torch.Tensor:
        """``[n,3,H,W]`` of ``frames``; ``copies[i] > 0`` takes augmented copy ``copies[i]``."""
        out = []
        for i, frame in enumerate(frames):
            img = self._image(frame)
            copy = int(copies[i]) if copies is not None else 0
            out.append(self.normalize(augmented_copy(img, frame.name, copy, self.seed, self.crop) if copy else img))
        return torch.stack(out)
