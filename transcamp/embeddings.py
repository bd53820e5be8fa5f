"""Pooled backbone features of frames, computed once and cached on disk.

With a frozen backbone (the default on CPU) the network only ever sees each image through its
pooled feature vector, so the features are computed once per frame and stored under
``cache_dir/embeddings/<key>/`` where ``key`` names the backbone, its weights and the image size;
inside, shard files (``shard-NNNNNN.npz``: ``names``, ``digests`` and ``features``) map each frame's
name and the digest of its image's bytes (``digests.image_digest``) to its features, so that an
image replaced under the same name is encoded again. Work is saved after every batch, so an
interrupted computation resumes where it stopped. A shard that cannot be read as written (cut
short by a kill, flipped bytes, other arrays; also one of an older version, keyed by name only)
is deleted with a warning and its frames encoded again. With a runtime other than PyTorch and its
export cached, nothing here imports torch (``as_numpy=True``; docs/usage.md, "Localize without torch").

Augmentation with a frozen backbone means cached features of photometrically augmented copies:
``copies=K`` stores K augmented versions of every frame (copy ``k`` of a frame is always made
with the same seed, so the cache stays valid across runs).

On the CPU the backbone runs in the fastest installed runtime (``transcamp.model.runtime``:
ONNX Runtime, else OpenVINO, PyTorch as the fallback; ``runtime=`` or ``$TRANSCAMP_RUNTIME``
picks one), on CUDA in PyTorch with AMP (float16). The runtime is not part
of the cache key: a cache is filled by whichever runtime ran, and the CPU runtimes agree with
PyTorch to ``runtime.ATOL`` (1e-4 absolute; measured ~1e-5 on features of magnitude 1-10), far
below what the network can tell apart. CUDA AMP features differ from float32 by float16 rounding.
"""

from __future__ import annotations

import contextlib
import hashlib
import re
import warnings
from collections import Counter
from pathlib import Path
from typing import Sequence

import numpy as np
from tqdm import tqdm

from transcamp.digests import image_digest
from transcamp.errors import TransCampError
from transcamp.io import (
    DamagedCacheFile,
    dataset_cache_dir,
    discard_damaged,
    private_dir,
    read_cache_npz,
    write_atomic_npz,
)
from transcamp.lazy_torch import torch
from transcamp.model.runtime import (
    ExportFailed,
    device_type,
    load_runtime_backbone,
    pooled_backbone,
    requested_runtime,
    resolve_runtime,
    resolve_threads,
)
from transcamp.preprocess import augmented_copy, load_image

_SHARD_RE = re.compile(r"^shard-(\d+)\.(npz|pt)$")
SHARD_SPEC = {"names": ("U", ("N",)), "digests": ("U", ("N",)), "features": (np.float32, ("N", None))}


def cache_key(backbone: str, weights: str | None, short_side: int, copy: int = 0, seed: int = 0,
              crop: float = 0.0) -> str:
    """Folder name of one feature cache: backbone, weights, image size (and augmented copy)."""
    weights_tag = re.sub(r"[^A-Za-z0-9_.-]", "_", str(weights if weights is not None else "none"))
    if len(weights_tag) > 40:
        weights_tag = hashlib.sha1(weights_tag.encode()).hexdigest()[:12]
    key = f"{backbone}-{weights_tag}-s{int(short_side)}"
    if copy == 0:
        return key
    return f"{key}-aug{copy}-seed{seed}" + (f"-crop{float(crop):g}" if crop > 0 else "")


def frame_keys(frames: Sequence) -> list[tuple[str, str]]:
    """The keys of ``frames`` in a :class:`FeatureStore`: name and image digest."""
    return [(f.name, image_digest(f.image)) for f in frames]


class FeatureStore:
    """(frame name, image digest) -> feature vector store in one folder of shard files
    (append-only, resumable, private: 0700 and 0600)."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.features: dict[tuple[str, str], np.ndarray] = {}
        self._next = 0
        shards = []
        if self.folder.exists():
            for path in sorted(self.folder.iterdir()):
                m = _SHARD_RE.match(path.name)
                if not m:
                    continue
                self._next = max(self._next, int(m.group(1)) + 1)
                try:
                    if m.group(2) == "pt":
                        raise DamagedCacheFile(path, "a shard of an older version, keyed by frame name only")
                    shards.append((path, read_cache_npz(path, SHARD_SPEC)))
                except DamagedCacheFile as exc:
                    discard_damaged(exc)
        widths = Counter(z["features"].shape[1] for _, z in shards)
        for path, z in shards:
            width = z["features"].shape[1]
            if width != widths.most_common(1)[0][0]:
                discard_damaged(DamagedCacheFile(path, f"features {width} wide, the other shards' "
                                                       f"{widths.most_common(1)[0][0]}"))
                continue
            for name, digest, feat in zip(z["names"], z["digests"], z["features"]):
                self.features[(str(name), str(digest))] = feat

    def missing(self, keys: Sequence[tuple[str, str]]) -> list[tuple[str, str]]:
        return [k for k in keys if k not in self.features]

    def add(self, keys: Sequence[tuple[str, str]], feats: np.ndarray) -> None:
        """Store a batch and write it to a new shard at once (temp file + rename)."""
        feats = np.ascontiguousarray(feats, dtype=np.float32)
        private_dir(self.folder)
        write_atomic_npz(self.folder / f"shard-{self._next:06d}.npz", private=True,
                         names=np.asarray([k[0] for k in keys], dtype=str),
                         digests=np.asarray([k[1] for k in keys], dtype=str), features=feats)
        self._next += 1
        for key, feat in zip(keys, feats):
            self.features[key] = feat

    def stack(self, keys: Sequence[tuple[str, str]]) -> np.ndarray:
        return np.stack([self.features[k] for k in keys])


class BackboneEncoder:
    """A frozen backbone with its image normalisation: uint8 images -> pooled features [B,C].

    ``runtime``: ``auto`` (default; see ``transcamp.model.runtime``), ``torch``, ``onnxruntime`` or
    ``openvino``; ``threads``: CPU threads of the backbone (None: ``$TRANSCAMP_BACKBONE_THREADS``,
    else the usable cores). ``auto`` falls back to PyTorch, with a warning, when the export fails.
    ``self.runtime`` names the runtime in use.
    """

    def __init__(self, name: str, weights: str | None = "imagenet", short_side: int = 256,
                 device="cpu", runtime: str | None = None, threads: int | None = None,
                 export_folder: str | Path | None = None):
        self.name, self.weights, self.short_side = name, weights, int(short_side)
        self.device = device
        self.threads = resolve_threads(threads)
        self.net = self.session = None
        self.runtime = resolve_runtime(runtime, device, str(weights))
        if self.runtime != "torch":
            try:
                self.session = load_runtime_backbone(name, str(weights), self.runtime, self._torch_backbone,
                                                     self.threads, export_folder)
            except ExportFailed as exc:
                if requested_runtime(runtime) != "auto":
                    raise
                warnings.warn(f"backbone {name}: {exc}; running it in PyTorch", stacklevel=2)
                self.runtime = "torch"
        if self.runtime == "torch":  # the module the export is made from: the same normalisation
            self.device = torch.device(device)
            self.net = pooled_backbone(self._torch_backbone()).to(self.device)
            if self.device.type == "cpu":
                self.net = self.net.to(memory_format=torch.channels_last)

    def _torch_backbone(self):
        from transcamp.model.backbones import build_backbone

        net = build_backbone(self.name, weights=str(self.weights), freeze="all").to(device_type(self.device)).eval()
        for p in net.parameters():
            p.requires_grad_(False)
        return net

    def encode(self, images: Sequence[np.ndarray]) -> torch.Tensor:
        """uint8 HxWx3 images (same size) -> [B,C] float32 features on the CPU."""
        return torch.from_numpy(self.encode_arrays(images))

    def encode_arrays(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """:meth:`encode` as a numpy array (in ONNX Runtime or OpenVINO, without torch)."""
        x = np.ascontiguousarray(np.stack(images))
        if self.session is not None:  # the export normalises the uint8 images itself
            return self.session(x)
        x = torch.from_numpy(x)  # [B,H,W,3]: PooledBackbone's NCHW view of it is channels_last
        with torch.inference_mode():
            if self.device.type == "cuda":
                with torch.autocast("cuda", dtype=torch.float16):
                    return self.net(x.to(self.device)).float().cpu().numpy()
            with torch_threads(self.threads):
                return self.net(x).float().numpy().copy()


@contextlib.contextmanager
def torch_threads(n: int):
    """PyTorch's CPU threads set to ``n`` inside the block (the caller's setting restored)."""
    before = torch.get_num_threads()
    if n != before:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if n != before:
            torch.set_num_threads(before)


def compute_embeddings(frames: Sequence, cache_dir: str | Path, backbone: str = "efficientnet_lite0",
                       weights: str | None = "imagenet", short_side: int = 256, copies: int = 0,
                       seed: int = 0, batch_size: int = 16, device="cpu",
                       progress: bool = True, encoder: BackboneEncoder | None = None, runtime: str | None = None,
                       threads: int | None = None, crop: float = 0.0, as_numpy: bool = False):
    """Pooled features of ``frames``: ``[M,C]``, or ``[1+copies,M,C]`` when ``copies > 0`` (a
    float32 tensor, or a numpy array with ``as_numpy``).

    Entry 0 along the first axis is the plain image, entries ``1..copies`` augmented copies.
    Features already in ``cache_dir`` are read back, the rest computed and written batch by batch.
    ``runtime`` / ``threads``: see :class:`BackboneEncoder` (used only when features are missing).
    ``crop``: the zoom of the augmented copies (``preprocess.augmented_copy``).
    """

    frames = list(frames)
    if not frames:
        raise TransCampError("compute_embeddings: no frames given")
    names = [f.name for f in frames]
    if len(set(names)) != len(names):
        raise TransCampError("compute_embeddings: frame names are not unique (the cache is keyed by name)")
    by_name = {f.name: f for f in frames}
    keys = frame_keys(frames)
    root = Path(cache_dir) / "embeddings"
    out = []
    for copy in range(copies + 1):
        store = FeatureStore(root / cache_key(backbone, weights, short_side, copy, seed, crop))
        todo = store.missing(keys)
        if todo:
            if encoder is None:
                encoder = BackboneEncoder(backbone, weights, short_side, device, runtime, threads)
            label = f"embeddings {backbone}" + (f" (augmented copy {copy}/{copies})" if copy else "")
            bar = tqdm(total=len(todo), desc=label, unit="img", disable=not progress, leave=False)
            for start in range(0, len(todo), batch_size):
                chunk = todo[start:start + batch_size]
                images = []
                for name, _ in chunk:
                    try:
                        img = load_image(by_name[name].image, short_side=short_side)
                    except TransCampError:
                        raise
                    except Exception as exc:
                        raise TransCampError(
                            f"embeddings: cannot read image {by_name[name].image}: {exc}") from exc
                    images.append(augmented_copy(img, name, copy, seed, crop) if copy else img)
                store.add(chunk, _encode_mixed(encoder, images))
                bar.update(len(chunk))
            bar.close()
        out.append(store.stack(keys))
    feats = out[0] if copies == 0 else np.stack(out)
    return feats if as_numpy else torch.from_numpy(feats)


def _encode_mixed(encoder: BackboneEncoder, images: list[np.ndarray]) -> np.ndarray:
    """Encode images that may differ in size (grouped by shape, original order kept)."""
    feats: list[np.ndarray | None] = [None] * len(images)
    groups: dict[tuple, list[int]] = {}
    for i, img in enumerate(images):
        groups.setdefault(img.shape, []).append(i)
    for idx in groups.values():
        for i, f in zip(idx, encoder.encode_arrays([images[i] for i in idx])):
            feats[i] = f
    return np.stack(feats)


def embed(frames: Sequence, cache_root: str | Path, backbone_cfg: dict, device, copies: int = 0, seed: int = 0,
          progress: bool = True, as_numpy: bool = False, encoder: BackboneEncoder | None = None):
    """Cached frozen-backbone features of ``frames`` with a run's ``backbone`` settings
    (``[1+copies,M,C]``), in the per-dataset cache folder under ``cache_root``; ``encoder``: a
    loaded backbone of those settings to encode the missing ones with (else one is loaded)."""
    feats = compute_embeddings(frames, dataset_cache_dir(cache_root, frames), backbone_cfg["name"],
                               backbone_cfg["weights"], backbone_cfg["short_side"], copies=copies, seed=seed,
                               batch_size=int(backbone_cfg["batch_size"]), device=device, progress=progress,
                               encoder=encoder, runtime=backbone_cfg.get("runtime"),
                               threads=backbone_cfg.get("threads"), crop=augment_crop(backbone_cfg), as_numpy=as_numpy)
    return feats if copies else feats[None]


def augment_crop(backbone_cfg: dict) -> float:
    """``backbone.augment_crop``; 0 in the config of a run trained before the key existed (a run's
    ``config.yaml`` is read as it was written)."""
    return float(backbone_cfg.get("augment_crop") or 0.0)
