"""Frozen-backbone inference on the CPU through the fastest installed runtime.

The frozen backbone is the largest cost of ``prepare``-side embeddings, ``localize``, ``eval``
and ``bench speed``. On the CPU, ONNX Runtime and OpenVINO run the same EfficientNet-Lite0
three to four times faster than PyTorch (docs/usage.md, "Speed"), so the backbone is exported
once to ONNX and run there; PyTorch stays the fallback and the runtime on CUDA (AMP there).

* ``backbone.runtime`` / ``$TRANSCAMP_RUNTIME``: ``auto`` (ONNX Runtime, else OpenVINO, else
  PyTorch: the order measured fastest; random weights stay in PyTorch), ``torch``,
  ``onnxruntime`` or ``openvino`` (an error when that package is missing).
* The export (uint8 RGB images ``[B,H,W,3]`` in, the backbone's normalisation folded in, pooled
  features out; dynamic batch, height and width) is cached in
  ``CACHE/backbones/<backbone>-<weights id>-v<EXPORT_VERSION>.onnx`` (``CACHE`` =
  ``$TRANSCAMP_CACHE`` or ``~/.cache/transcamp``), keyed by the backbone and a hash of its
  weights file, written atomically and checked against PyTorch once when written.
* Cached exports (this backbone's, and the networks of ``transcamp.exported``) are checked, not
  trusted: each is written with a sidecar JSON (written last) holding the key it was made for and
  the sha256 of each of its files, recomputed whenever it is loaded (:func:`read_cached`); a
  mismatch, a missing sidecar or a foreign key is one warning line, and the files are deleted and
  made again. Their folders are private (``io.private_dir``), their files 0600, and an export in
  progress is written under a name that a later command recognises and removes once its process
  is dead (:func:`part_path`, :func:`cache_folder`), so that a killed command leaves nothing behind.
* Features agree with PyTorch's to ``ATOL`` (absolute, on features of magnitude ~1-10; measured
  about 1e-5): caches filled by either runtime are interchangeable.
"""

from __future__ import annotations

import hashlib
import importlib.util
import io
import json
import os
import re
import socket
import sys
import time
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from ..config import cache_root
from ..config_keys import BACKBONE_RUNTIMES
from ..errors import TransCampError, one_line
from ..hardware import resolve_count
from ..io import private_dir, write_atomic_bytes, write_atomic_json
from ..lazy_torch import torch
from .weights import BACKBONES, lite0_weights_path

RUNTIMES = BACKBONE_RUNTIMES
AUTO_ORDER = ("onnxruntime", "openvino")  # fastest first, start-up included (docs/usage.md, "Speed")
PACKAGES = {"onnxruntime": "onnxruntime", "openvino": "openvino"}
ENV_RUNTIME = "TRANSCAMP_RUNTIME"
ENV_THREADS = "TRANSCAMP_BACKBONE_THREADS"
ATOL = 1e-4
EXPORT_VERSION = 2
OPSET = 17
LEFTOVER_AGE_S = 3600  # a temporary export file this old is a leftover whatever its process


def installed(runtime: str) -> bool:
    """Whether ``runtime`` can run an export here (its package and ``onnx`` for the export)."""
    if runtime == "torch":
        return True
    return all(importlib.util.find_spec(p) is not None for p in (PACKAGES[runtime], "onnx"))


def requested_runtime(requested: str | None = None) -> str:
    """``requested``, else ``$TRANSCAMP_RUNTIME``, else ``auto``; ``auto`` (the config's default)
    also gives way to ``$TRANSCAMP_RUNTIME``, so that the variable works for every command."""
    if requested and requested != "auto":
        return requested
    return os.environ.get(ENV_RUNTIME) or "auto"


def device_type(device) -> str:
    """``cpu`` / ``cuda`` of a torch device or its name, without importing torch."""
    return getattr(device, "type", None) or str(device).split(":")[0]


def resolve_runtime(requested: str | None, device="cpu", weights: str = "imagenet") -> str:
    """The runtime that runs the backbone (see :func:`requested_runtime`): the fastest installed for ``auto``."""
    requested = requested_runtime(requested)
    if requested not in RUNTIMES:
        raise TransCampError(f"backbone.runtime: unknown runtime {requested!r} (choose from {', '.join(RUNTIMES)})")
    if device_type(device) != "cpu" or requested == "torch":
        return "torch"
    if requested == "auto":
        if str(weights) == "random":
            return "torch"
        return next((r for r in AUTO_ORDER if installed(r)), "torch")
    if not installed(requested):
        raise TransCampError(f"backbone.runtime={requested}: the package {PACKAGES[requested]} (and onnx, for the "
                             f"export) is not installed: pip install {PACKAGES[requested]} onnx, or use "
                             "backbone.runtime=auto")
    return requested


def resolve_threads(threads: int | None = None) -> int:
    """Backbone threads: ``threads``, else ``$TRANSCAMP_BACKBONE_THREADS``, else the usable cores."""
    return resolve_count(threads, ENV_THREADS, "backbone.threads")


def _file_sha(path: Path) -> str:
    h = hashlib.sha1()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:12]


def weights_id(name: str, weights: str) -> str | None:
    """A name of the backbone's weights that changes with them; None for random weights (not cached)."""
    weights = str(weights)
    if name not in BACKBONES:
        raise TransCampError(f"unknown backbone {name!r}: choose one of {', '.join(BACKBONES)}")
    if weights == "random":
        return None
    if weights == "imagenet":
        if name == "efficientnet_lite0":
            return f"imagenet-{_file_sha(lite0_weights_path())}"
        import torchvision  # only for ResNets: importing it costs ~2.5 s of start-up

        url = torchvision.models.get_model_weights(name).IMAGENET1K_V1.url
        return "imagenet-" + Path(url).stem.replace(".", "_")
    path = Path(weights)
    if not path.is_file():
        raise TransCampError(f"backbone weights file {path} does not exist")
    return f"file-{_file_sha(path)}"


def export_dir() -> Path:
    """Folder of the cached backbone exports (shared by every run and dataset)."""
    return cache_root({}) / "backbones"


def pooled_backbone(backbone):
    """``backbones.PooledBackbone`` of ``backbone`` in eval mode: what is exported, and what the
    PyTorch runtime runs (torch loads here, only where a backbone runs in PyTorch)."""
    from .backbones import PooledBackbone

    return PooledBackbone(backbone).eval()


def export_onnx_bytes(backbone) -> bytes:
    """The backbone (an ``nn.Module``) as ONNX: uint8 images ``[B,H,W,3]`` -> pooled ``[B,C]`` (dynamic B, H, W)."""
    net = pooled_backbone(backbone)
    buf = io.BytesIO()
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")
            torch.onnx.export(net, torch.zeros(1, 64, 96, 3, dtype=torch.uint8), buf, input_names=["images"],
                              output_names=["pooled"], dynamic_axes={"images": {0: "B", 1: "H", 2: "W"},
                                                                     "pooled": {0: "B"}},
                              opset_version=OPSET, dynamo=False, do_constant_folding=True)
    except Exception as exc:  # noqa: BLE001 - reported, the caller falls back to PyTorch
        raise ExportFailed(f"backbone export to ONNX failed: {type(exc).__name__}: {one_line(exc)}") from exc
    return buf.getvalue()


class RuntimeBackbone:
    """An exported backbone in ONNX Runtime or OpenVINO: ``uint8 [B,H,W,3] -> float32 [B,C]``.

    No reference cycles: the runtime's thread pool is released as soon as the object is dropped
    (a pool left to the garbage collector could be collected in a forked child, which then waits
    for threads that only exist in its parent).
    """

    def __init__(self, runtime: str, model: bytes | str | Path, threads: int = 1):
        self.runtime, self.threads = runtime, int(threads)
        data = model if isinstance(model, bytes) else Path(model).read_bytes()
        self._session = self._request = None
        if runtime == "onnxruntime":
            self._session = onnx_session(data, self.threads)
        elif runtime == "openvino":
            import openvino as ov

            core = ov.Core()
            compiled = core.compile_model(core.read_model(data), "CPU",
                                          {"INFERENCE_NUM_THREADS": self.threads, "PERFORMANCE_HINT": "LATENCY",
                                           # (on a CPU with bfloat16 units OpenVINO would compute in bf16:
                                           # features 0.1 off PyTorch's)
                                           "INFERENCE_PRECISION_HINT": "f32"})
            self._request = compiled.create_infer_request()
        else:
            raise TransCampError(f"backbone.runtime: {runtime!r} runs no ONNX export (onnxruntime or openvino)")

    def __call__(self, images: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(images, dtype=np.uint8)
        if self._session is not None:
            return self._session.run(None, {"images": x})[0]
        return np.array(self._request.infer({0: x})[0], dtype=np.float32, copy=True)


def onnx_session(model: bytes | str | Path, threads: int = 1):
    """An ONNX Runtime CPU session of ``model`` (bytes or a file) on ``threads`` threads that do not
    busy-wait between operators (the cores are shared with the feature workers)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = int(threads)
    so.inter_op_num_threads = 1
    so.log_severity_level = 3
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(model if isinstance(model, bytes) else str(model), so,
                                providers=["CPUExecutionProvider"])


def check_images(seed: int = 0, size: tuple[int, int] = (96, 128)) -> np.ndarray:
    """A deterministic test batch ``uint8 [2,H,W,3]`` (smooth random images)."""
    g = torch.Generator().manual_seed(seed)
    small = torch.rand(2, 3, size[0] // 8, size[1] // 8, generator=g)
    big = torch.nn.functional.interpolate(small, size=size, mode="bilinear", align_corners=False)
    return (big * 255).round().to(torch.uint8).permute(0, 2, 3, 1).contiguous().numpy()


def max_difference(run: RuntimeBackbone, backbone) -> float:
    """Largest absolute difference of ``run``'s pooled features from PyTorch's on :func:`check_images`."""
    x = check_images()
    with torch.inference_mode():
        ref = pooled_backbone(backbone)(torch.from_numpy(x)).numpy()
    return float(np.abs(run(x) - ref).max())


class ExportFailed(TransCampError):
    """The backbone cannot run exported in a runtime (its export fails, or gives other features):
    ``backbone.runtime: auto`` then runs it in PyTorch."""


def load_runtime_backbone(name: str, weights: str, runtime: str, build: Callable,
                          threads: int = 1, folder: str | Path | None = None) -> RuntimeBackbone:
    """The backbone ``name``/``weights`` in ``runtime``, from the export cache in ``folder``.

    ``build()`` gives the PyTorch backbone; it is only called when no cached export passes its
    check (:func:`read_cached`; the export is then written and checked against PyTorch to
    ``ATOL``). Random weights, and a folder that cannot be made private, are exported in memory.
    """
    wid = weights_id(name, weights)
    path = None if wid is None else Path(folder or export_dir()) / f"{name}-{wid}-v{EXPORT_VERSION}.onnx"
    if path is not None:
        try:
            cache_folder(path.parent)
        except TransCampError as exc:
            warn_cache(f"{exc}; the backbone export is not cached")
            path = None
    if path is not None and path.is_file():
        with entry_lock(path.with_suffix(".json")):
            try:
                return RuntimeBackbone(runtime, read_cached(path.with_suffix(".json"), path.stem)[path.name], threads)
            except Exception as exc:  # noqa: BLE001 - a cached export that fails its check or does not load is made again
                discard([path, path.with_suffix(".json")], exc)
    backbone = build()  # (its errors, e.g. a bad weights file, are the user's: never a fallback to PyTorch)
    data = export_onnx_bytes(backbone)
    try:
        run = RuntimeBackbone(runtime, data, threads)
        diff = max_difference(run, backbone)
    except TransCampError:
        raise
    except Exception as exc:  # noqa: BLE001 - the runtime's own failure: the caller may fall back to PyTorch
        raise ExportFailed(f"backbone {name} does not run in {runtime}: {type(exc).__name__}: "
                           f"{one_line(exc)}") from exc
    if not diff <= ATOL:
        raise ExportFailed(f"backbone {name} in {runtime}: features differ from PyTorch's by {diff:.3g} "
                           f"(> {ATOL:g}); use backbone.runtime=torch")
    if path is not None:
        try:
            write_cached(path.with_suffix(".json"), path.stem, {path: data}, backbone=name, weights=str(weights),
                         weights_id=wid, opset=OPSET, torch=torch.__version__, checked_with=runtime,
                         max_abs_difference=diff, atol=ATOL)
        except OSError as exc:
            warn_cache(f"{path}: cannot cache the backbone export ({exc}); it is made again next time")
    return run


# --------------------------------------------------------------------------- cached exports: checked, private


class StaleCache(TransCampError):
    """Why cached files cannot be used (they are deleted and made again)."""


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


@contextmanager
def entry_lock(sidecar: Path) -> Iterator[None]:
    """Hold the lock of the cache entry ``sidecar`` names (``fcntl.flock`` on ``.<stem>.lock``
    beside it, waiting for it) while its files are read, checked, deleted or written: a process
    that reads an entry another is writing would otherwise find its files without their sidecar,
    and delete them as damaged. (Without ``fcntl``, no lock.)"""
    try:
        import fcntl
    except ImportError:
        yield
        return
    fd = os.open(private_dir(sidecar.parent) / f".{sidecar.stem}.lock", os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def write_cached(sidecar: Path, key: str, files: dict[Path, bytes], **extra) -> None:
    """Write the cached artefacts ``files`` (private, atomically, beside ``sidecar``) and then,
    last, ``sidecar``: the ``key`` they were made for and the sha256 of each (plus ``extra``),
    all under the entry's lock (:func:`entry_lock`)."""
    with entry_lock(sidecar):
        for path, data in files.items():
            write_atomic_bytes(path, data, private=True)
        write_atomic_json(sidecar, {"key": key, "sha256": {Path(p).name: sha256_hex(d) for p, d in files.items()},
                                    **extra}, private=True)


def read_cached(sidecar: Path, key: str) -> dict[str, bytes]:
    """The artefacts listed in ``sidecar`` (file name -> bytes), read once and checked against
    it: made for ``key``, each file's sha256 as written. Raises :class:`StaleCache` saying why."""
    try:
        meta = json.loads(sidecar.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise StaleCache(f"{sidecar}: no sidecar (the digests of the cached files)") from None
    except (OSError, ValueError) as exc:
        raise StaleCache(f"{sidecar}: unreadable sidecar ({type(exc).__name__})") from None
    digests = meta.get("sha256") if isinstance(meta, dict) else None
    if not isinstance(digests, dict) or not digests:
        raise StaleCache(f"{sidecar}: not a sidecar of cached files (no sha256 table)")
    if meta.get("key") != key:
        raise StaleCache(f"{sidecar}: made for key {meta.get('key')!r}, not {key!r}")
    out = {}
    for name, digest in digests.items():
        if not isinstance(name, str) or Path(name).name != name:
            raise StaleCache(f"{sidecar}: lists {name!r}, not a file beside it")
        try:
            data = (sidecar.parent / name).read_bytes()
        except OSError as exc:
            raise StaleCache(f"{sidecar.parent / name}: cannot read it ({exc.strerror or exc})") from None
        if sha256_hex(data) != digest:
            raise StaleCache(f"{sidecar.parent / name}: its sha256 differs from the one recorded in {sidecar.name}")
        out[name] = data
    return out


def warn_cache(message: str) -> None:
    """One warning line on stderr about a cache (a cache only costs time: the command goes on)."""
    print(f"transcamp: warning: {message}", file=sys.stderr)


def discard(paths: list[Path], why: BaseException | str) -> None:
    """Warn in one line why the cached files ``paths`` cannot be used, and delete them."""
    text = str(why).splitlines()[0] if str(why) else type(why).__name__
    if not isinstance(why, (TransCampError, str)):  # (whose messages name the file)
        text = f"{paths[0]}: cannot be loaded ({type(why).__name__}: {text})"
    warn_cache(f"{text}; deleted, it is made again")
    for path in paths:
        path.unlink(missing_ok=True)


HOST = re.sub(r"[^A-Za-z0-9-]", "-", socket.gethostname())[:40] or "host"
PART = re.compile(r"\.(?P<host>[A-Za-z0-9-]+)-(?P<pid>\d+)\.part(\.\w+)*$")  # (also io.atomic_path's temporary)


def cache_folder(folder: Path) -> Path:
    """``folder`` of cached exports, before one is read or written there: made private
    (``io.private_dir``: a ``TransCampError`` when another user owns it), with the leftovers of
    killed exports removed (:func:`remove_leftovers`)."""
    remove_leftovers(private_dir(folder))
    return Path(folder)


def part_path(path: Path) -> Path:
    """The temporary name an export to ``path`` is written to first, ``<stem>.<host>-<pid>.part<suffix>``:
    :func:`remove_leftovers` recognises it, and ``io.atomic_path``'s temporary files of it
    (``.<that name>.<random>.tmp``), once its process is dead."""
    return path.with_name(f"{path.stem}.{HOST}-{os.getpid()}.part{path.suffix}")


def _alive(pid: int) -> bool:
    if os.name != "posix":  # (elsewhere os.kill terminates: such files go by their age alone)
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True
    return True


def remove_leftovers(folder: Path) -> list[Path]:
    """Delete the temporary files of exports that will never finish: the files of
    :func:`part_path` whose process is dead (on this host) or that are older than
    ``LEFTOVER_AGE_S``, and ``io.write_atomic_*``'s other ``.tmp`` files older than that. Returns them."""
    removed = []
    now = time.time()
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    for entry in entries:
        part = PART.search(entry.name)
        if part is None and not (entry.name.startswith(".") and entry.name.endswith(".tmp")):
            continue
        try:
            old = now - entry.stat(follow_symlinks=False).st_mtime > LEFTOVER_AGE_S
        except OSError:
            continue
        dead = part is not None and part["host"] == HOST and not _alive(int(part["pid"]))
        if old or dead:
            try:
                os.unlink(entry.path)
            except OSError:
                continue
            removed.append(Path(entry.path))
    return removed


def describe(runtime: str, threads: int) -> str:
    """``onnxruntime 1.x (2 threads)`` for logs and benchmark reports."""
    version = "" if runtime == "torch" else f" {_version(runtime)}"
    return f"{runtime}{version} ({threads} thread{'s' if threads != 1 else ''})"


def _version(runtime: str) -> str:
    try:
        return str(__import__(PACKAGES[runtime]).__version__)
    except Exception:  # noqa: BLE001
        return "?"
