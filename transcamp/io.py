"""Files on disk: atomic writes of every kind, and the one image reader.

Every file the package writes goes to a temporary name in the same folder and is renamed with
``os.replace``, so a file that exists is complete and an interrupted command leaves no half file.
Every command checks its ``--out`` with :func:`check_output` before any work, and a command that
writes into a folder for long (``train``) holds the folder's :func:`folder_lock`.

:func:`read_rgb` and :func:`read_gray` are the only image decoders: the CNN (``preprocess``) and
the local features (``graph.features``) see the same pixels, RobotCar's raw Bayer images are
demosaiced for both, and an image cut short on disk is refused with its name instead of being
decoded half grey.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import sys
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import cv2
import numpy as np

from transcamp.errors import TransCampError, one_line

# RobotCar's stereo cameras write raw Bayer PNGs under ``stereo/<camera>/<timestamp>.png``.
BAYER_CODE = cv2.COLOR_BayerGR2RGB
BAYER_CAMERA_FOLDERS = ("centre", "left", "right")


# --------------------------------------------------------------------------- atomic writes


def _read_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


UMASK = _read_umask()  # read once, at import (os.umask can only be read by setting it, racing other threads)


@contextmanager
def atomic_path(path: str | Path, private: bool = False) -> Iterator[Path]:
    """A temporary file next to ``path`` for the block to fill by name (for writers that only take a
    path, such as exporters), renamed to ``path`` when the block ends and removed when it raises
    (a full disk, KeyboardInterrupt): a kill may leave the hidden ``.NAME.*.tmp``, never a half ``path``.

    The file's mode follows the umask, as ``open`` would make it, so that runs and outputs can be
    shared with a group; ``private`` files (the caches' artefacts) are 0600 whatever the umask.
    An ``OSError`` (a full disk) is raised with ``path`` as its file name, which the CLI reports in one line.
    """
    path = Path(path)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        os.close(fd)
        tmp = Path(name)
        yield tmp
        os.chmod(tmp, 0o600 if private else 0o666 & ~UMASK)
        os.replace(tmp, path)
    except BaseException as exc:
        if tmp is not None:
            tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError) and (exc.filename is None or Path(str(exc.filename)).name.startswith(
                f".{path.name}.")):
            exc.filename = str(path)
        raise


def write_atomic_bytes(path: str | Path, data: bytes, private: bool = False) -> Path:
    """Write ``data`` to ``path`` through a temporary file and a rename (never a half file; :func:`atomic_path`)."""
    with atomic_path(path, private) as tmp, open(tmp, "wb") as fh:
        fh.write(data)
    return Path(path)


def private_dir(path: str | Path) -> Path:
    """Create ``path`` as a folder only its user can enter (0700), every missing folder above it
    0700 too (the cache root among them, when it is made: ``mkdir -p`` would leave it 0755), and
    refuse one that another user owns: caches hold artefacts that are loaded and trusted after
    their digest check, so nobody else may write them."""
    path = Path(path)
    missing, above = [], path
    while not above.exists() and above.parent != above:
        missing.append(above)
        above = above.parent
    try:
        for folder in reversed(missing):
            try:
                folder.mkdir(mode=0o700)
            except FileExistsError:
                pass
        st = path.stat()
    except OSError as exc:
        raise TransCampError(f"{path}: cannot create the cache folder ({exc.strerror or exc})") from exc
    if hasattr(os, "getuid") and st.st_uid != os.getuid():
        raise TransCampError(f"{path}: the cache folder belongs to another user (uid {st.st_uid}); "
                             "set $TRANSCAMP_CACHE to a folder of your own")
    if st.st_mode & 0o077:
        os.chmod(path, st.st_mode & 0o700)
    return path


def write_atomic_text(path: str | Path, text: str, private: bool = False) -> Path:
    return write_atomic_bytes(path, text.encode("utf-8"), private=private)


def write_atomic_json(path: str | Path, obj: Any, indent: int | None = 2, sort_keys: bool = False,
                      private: bool = False) -> Path:
    return write_atomic_text(path, json.dumps(obj, indent=indent, sort_keys=sort_keys) + "\n", private=private)


def write_atomic_npz(path: str | Path, private: bool = False, **arrays) -> Path:
    """``np.savez`` written atomically; the zip's CRC-32 of each array lets a reader tell a damaged file."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return write_atomic_bytes(path, buf.getvalue(), private=private)


def write_atomic_npy(path: str | Path, array: np.ndarray, private: bool = False) -> Path:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return write_atomic_bytes(path, buf.getvalue(), private=private)


def write_atomic_torch(path: str | Path, obj: Any) -> Path:
    """``torch.save`` of ``obj`` (tensors and plain data only, see ``runs``) written atomically."""
    import torch  # (on use: readers and `transcamp localize`'s early features must not wait for torch)

    buf = io.BytesIO()
    torch.save(obj, buf)
    return write_atomic_bytes(path, buf.getvalue())


@dataclass(frozen=True)
class OutputKind:
    """What a command writes to its ``--out``, for :func:`check_output`.

    A file (``folder=False``) may replace an existing file that is empty, or whose leading lines
    (its ``#`` comments and the first line after them) include a line starting with ``marker``,
    or that ``accepts``. A folder (``folder=True``) may be an empty one, one that holds only
    ``names`` (what the command writes there), or one that ``accepts``.
    """

    label: str
    folder: bool = False
    names: tuple[str, ...] = ()
    marker: str | None = None
    accepts: Callable[[Path], bool] | None = None

    def holds(self, path: Path) -> bool:
        """Whether the existing ``path`` is this kind of output (so that the command may replace it)."""
        if self.folder:
            return not foreign_entries(path, self.names) or bool(self.accepts and self.accepts(path))
        if path.stat().st_size == 0 or (self.accepts is not None and self.accepts(path)):
            return True
        return self.marker is not None and _leading_lines_mark(path, self.marker)


def _leading_lines_mark(path: Path, marker: str, limit: int = 1 << 24) -> bool:
    """Whether a line starting with ``marker`` comes among the ``#`` lines at the top of ``path`` or
    the first line after them (at most ``limit`` bytes are read)."""
    want, seen = marker.encode(), 0
    with open(path, "rb") as fh:
        while seen < limit:
            line = fh.readline(limit - seen)
            seen += len(line)
            if line.startswith(want):
                return True
            if not line or not line.startswith(b"#"):
                return False
    return False


def foreign_entries(folder: Path, names: Iterable[str] = ()) -> list[str]:
    """The entries of ``folder`` other than ``names``, the lock of :func:`folder_lock` and the
    temporary files of :func:`atomic_path`, sorted."""
    keep = set(names) | {LOCK_NAME}
    return sorted(e.name for e in folder.iterdir()
                  if e.name not in keep and not (e.name.startswith(".") and e.name.endswith(".tmp")))


def _identity(path: str | Path) -> tuple[int, int] | None:
    """``(device, inode)`` of an existing file (hard links and symlinks share it), else None."""
    try:
        st = os.stat(path)
    except (OSError, ValueError):
        return None
    return st.st_dev, st.st_ino


def files_of(*paths: str | Path | None) -> Iterator[Path]:
    """Each of ``paths`` (None skipped) and, for a folder, every file under it: a command's inputs
    for :func:`check_output`, listed lazily."""
    for path in paths:
        if path is None:
            continue
        path = Path(path)
        yield path
        if path.is_dir():
            yield from (p for p in path.rglob("*") if p.is_file())


def check_output(path: str | Path, option: str, kind: OutputKind, inputs: Iterable[str | Path] = (),
                 force: bool = False) -> Path:
    """The one rule for every command's ``--out``, checked before any work is done: an output never
    replaces one of the command's inputs, nor (without ``--force``) another kind of file or folder;
    missing parent folders are created (by the atomic writers).

    ``path`` is refused when it is the other shape (a folder for a file, or a file for a folder),
    under a file, or (for a folder: one of ``kind.names`` in it) the same file as one of ``inputs``
    (iterated only when such an output exists: see :func:`files_of`), even with ``force``; and
    when it exists and is not ``kind`` of output (:meth:`OutputKind.holds`), unless ``force``.
    """
    path = Path(path)
    if kind.folder and path.exists() and not path.is_dir():
        raise TransCampError(f"{option} {path}: is a file, expected a folder")
    if not kind.folder and path.is_dir():
        raise TransCampError(f"{option} {path}: is a folder, expected a file name")
    above = path.parent
    while not above.exists() and above != above.parent:
        above = above.parent
    if not above.is_dir():
        raise TransCampError(f"{option} {path}: cannot write there: {above} is a file, not a folder")
    outputs = {_identity(p): p for p in ([path / n for n in kind.names] if kind.folder else [path])}
    outputs.pop(None, None)
    if outputs:
        for source in inputs:
            hit = outputs.get(_identity(source))
            if hit is not None:
                what = f"writing {hit.name} there would replace" if kind.folder else "is"
                named = "" if Path(source) == path else f" {source}"
                raise TransCampError(f"{option} {path}: {what} the input file{named}; choose another {option}")
    if force or not path.exists() or kind.holds(path):
        return path
    if kind.folder:
        others = foreign_entries(path, kind.names)
        more = f" and {len(others) - 1} more" if len(others) > 1 else ""
        raise TransCampError(f"{option} {path}: the folder holds {others[0]!r}{more}, not only {kind.label}; choose "
                             f"a new or empty folder, or pass --force to write into it")
    raise TransCampError(f"{option} {path}: the file exists and is not {kind.label}; choose another name, or pass "
                         "--force to replace it")


LOCK_NAME = ".transcamp.lock"
_HELD_LOCKS: set[int] = set()  # descriptors of the folder locks this process holds


def _drop_inherited_locks() -> None:
    """In a forked child (a worker pool): close its copies of the locks' descriptors, so that the
    lock ends with the process that took it, not with the last of its workers."""
    for fd in _HELD_LOCKS:
        os.close(fd)
    _HELD_LOCKS.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_drop_inherited_locks)


@contextmanager
def folder_lock(folder: Path, option: str) -> Iterator[None]:
    """Hold an exclusive lock on ``folder`` (``fcntl.flock`` on its :data:`LOCK_NAME`, created
    with the folder) while the block runs; a second process is refused at once, in one line that
    names the folder and the process holding it. The lock goes with the process (a kill included)."""
    import fcntl  # (POSIX only: imported here, so that the rest of this module serves other systems)

    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(folder / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as exc:
        raise TransCampError(f"{option} {folder}: cannot create the folder's lock ({exc.strerror or exc})") from exc
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 300, 0).decode("utf-8", "replace").strip() or "another process"
            raise TransCampError(f"{option} {folder}: in use by {holder}; wait for it to end, or choose another "
                                 f"{option}") from None
        os.ftruncate(fd, 0)
        command = " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]) if sys.argv else "python"
        os.pwrite(fd, f"pid {os.getpid()} on {os.uname().nodename} ({command})"[:300].encode(), 0)
        _HELD_LOCKS.add(fd)
        yield
    finally:
        _HELD_LOCKS.discard(fd)
        os.close(fd)


# --------------------------------------------------------------------------- images


def is_bayer_path(path: str | Path) -> bool:
    """Whether ``path`` is a raw RobotCar stereo image (``.../stereo/<camera>/<timestamp>.png``)."""
    path = Path(path)
    return (path.parent.name in BAYER_CAMERA_FOLDERS and path.parent.parent.name == "stereo"
            and path.stem.isdigit())


def demosaic(raw: np.ndarray) -> np.ndarray:
    """Raw Bayer image (HxW uint8) -> HxWx3 RGB uint8."""
    return cv2.cvtColor(np.ascontiguousarray(raw), BAYER_CODE)


def _truncated(data: np.ndarray) -> str | None:
    """Why an encoded JPEG or PNG is cut short, or None (other formats are not checked)."""
    head = data[:8].tobytes()
    tail = data[-64:].tobytes().rstrip(b"\x00\r\n ")
    if head[:3] == b"\xff\xd8\xff" and not tail.endswith(b"\xff\xd9"):
        return "the JPEG data ends before its end-of-image marker (file cut short?)"
    if head == b"\x89PNG\r\n\x1a\n" and b"IEND" not in tail[-12:]:
        return "the PNG data has no IEND chunk (file cut short?)"
    return None


def data_truncation(data: bytes) -> str | None:
    """:func:`truncation` of encoded image bytes held in memory (an upload)."""
    return _truncated(np.frombuffer(data, dtype=np.uint8)) if data else None


def truncation(path: str | Path) -> str | None:
    """Why the JPEG or PNG file ``path`` is cut short, or None; reads only its first and last bytes."""
    with open(path, "rb") as fh:
        head = fh.read(8)
        end = fh.seek(0, os.SEEK_END)
        fh.seek(max(end - 64, len(head)))
        tail = fh.read()
    return _truncated(np.frombuffer(head + tail, dtype=np.uint8)) if head else None


def _decode(path: str | Path, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """Decode an image file (uint8; as stored, or grey with ``IMREAD_GRAYSCALE``); errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise TransCampError(f"image {path} does not exist")
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise TransCampError(f"image {path}: cannot read it ({exc})") from exc
    if data.size:
        why = _truncated(data)
        if why:
            raise TransCampError(f"image {path} is unreadable: {why}")
    image = cv2.imdecode(data, flags) if data.size else None
    if image is None:
        raise TransCampError(f"image {path} is unreadable (not a decodable image file)")
    if image.dtype != np.uint8:
        image = (image / (np.iinfo(image.dtype).max / 255.0)).round().astype(np.uint8)
    return image


def read_rgb(path: str | Path) -> np.ndarray:
    """Full-resolution HxWx3 uint8 RGB; grey images replicated, RobotCar Bayer images demosaiced."""
    image = _decode(path)
    if image.ndim == 2:
        return demosaic(image) if is_bayer_path(path) else np.repeat(image[:, :, None], 3, 2)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_gray(path: str | Path) -> np.ndarray:
    """Full-resolution HxW uint8 grey; RobotCar Bayer images are demosaiced first, as in :func:`read_rgb`."""
    if is_bayer_path(path):
        return cv2.cvtColor(demosaic(_decode(path)), cv2.COLOR_RGB2GRAY)
    return _decode(path, cv2.IMREAD_GRAYSCALE)


# --------------------------------------------------------------------------- cache folders


def dataset_cache_dir(cache_root: str | Path, frames) -> Path:
    """The cache folder of the dataset ``frames`` come from (frame names are only unique per dataset).

    Named after the dataset root (each image path minus its frame name) and a hash of it.
    """
    roots = set()
    for f in frames:
        image = str(Path(f.image).resolve())
        roots.add(image[: -len(f.name)] if image.endswith(f.name) else str(Path(image).parent))
    first = sorted(roots)[0].rstrip("/\\")
    digest = hashlib.sha1("\n".join(sorted(roots)).encode()).hexdigest()[:10]
    return Path(cache_root) / f"{Path(first).name or 'data'}-{digest}"


# --------------------------------------------------------------------------- damaged cache files


class DamagedCacheFile(TransCampError):
    """A cache file that cannot be read as it was written: cut short, bytes flipped (the zip's
    CRC-32 or a JSON file's digest disagrees), other arrays, dtypes or shapes than expected.

    The caches catch it, delete the file and compute it again (:func:`discard_damaged`); where
    nothing can compute it again it reaches the user as this one line."""

    def __init__(self, path: str | Path, why: str):
        self.path, self.why = Path(path), why
        super().__init__(f"{path}: damaged cache file ({why}); delete it to rebuild it")

    def __reduce__(self):  # (raised in the feature workers: pickled back to the parent)
        return type(self), (str(self.path), self.why)


def discard_damaged(exc: DamagedCacheFile) -> None:
    """Delete the damaged file, with one warning line on stderr naming it (it is computed again)."""
    try:
        exc.path.unlink(missing_ok=True)
    except OSError as err:
        raise TransCampError(f"{exc.path}: damaged cache file ({exc.why}) that cannot be deleted "
                             f"({err.strerror or err}); delete it to rebuild it") from err
    print(f"transcamp: warning: {exc.path}: damaged cache file ({exc.why}); deleted, computing it again",
          file=sys.stderr, flush=True)


ArraySpec = tuple[Any, tuple]
"""What a cache file's array must be: a dtype (``"<f4"``; ``"U"``: any text) and a shape whose
entries are sizes, names of sizes shared by the arrays of one file (``"K"``), or None (any)."""


def read_cache_npz(path: str | Path, spec: dict[str, ArraySpec], keys=None) -> dict[str, np.ndarray]:
    """The arrays ``keys`` (default: all of ``spec``) of an ``.npz`` cache file, each read whole, so
    that zipfile checks its CRC-32, and checked against ``spec``; :class:`DamagedCacheFile` otherwise.

    Pickles are never loaded (``allow_pickle=False``: an object array is damage too)."""
    keys = list(spec) if keys is None else list(keys)
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in keys if k not in z.files]
            if missing:
                raise DamagedCacheFile(path, f"no array {missing[0]!r}")
            arrays = {k: z[k] for k in keys}
    except DamagedCacheFile:
        raise
    except Exception as exc:  # noqa: BLE001 - whatever a damaged file makes numpy or zipfile raise
        raise DamagedCacheFile(path, f"{type(exc).__name__}: {one_line(exc, 120)}") from exc
    sizes: dict[str, int] = {}
    for k in keys:
        arr, (dtype, shape) = arrays[k], spec[k]
        if (arr.dtype.kind != "U") if dtype == "U" else (arr.dtype != np.dtype(dtype)):
            want = "text" if dtype == "U" else np.dtype(dtype).name
            raise DamagedCacheFile(path, f"array {k!r} is {arr.dtype}, expected {want}")
        ok = arr.ndim == len(shape)
        for got, want in zip(arr.shape, shape):
            if isinstance(want, str):
                ok = ok and sizes.setdefault(want, got) == got
            elif want is not None:
                ok = ok and got == want
        if not ok:
            raise DamagedCacheFile(path, f"array {k!r} has shape {arr.shape}, expected {shape}")
    return arrays


def write_checked_json(path: str | Path, obj: Any) -> Path:
    """A private JSON cache file of ``obj`` (its keys in their order) with the SHA-256 of its text,
    which :func:`read_checked_json` checks."""
    digest = hashlib.sha256(json.dumps(obj).encode()).hexdigest()
    return write_atomic_json(path, {"sha256": digest, "value": obj}, private=True)


def read_checked_json(path: str | Path) -> Any:
    """What :func:`write_checked_json` wrote; :class:`DamagedCacheFile` when it is not that any more."""
    try:
        data = json.loads(Path(path).read_bytes().decode("utf-8"))
        value, digest = data["value"], data["sha256"]
        same = hashlib.sha256(json.dumps(value).encode()).hexdigest() == digest
    except Exception as exc:  # noqa: BLE001 - whatever a damaged file makes json raise
        raise DamagedCacheFile(path, f"{type(exc).__name__}: {one_line(exc, 120)}") from exc
    if not same:
        raise DamagedCacheFile(path, "its contents disagree with their digest")
    return value
