"""Content digests of input images: what the caches are keyed by (with the frame names).

A cache keyed by a frame's name alone answers with the old image's features, matches and poses
once the image is replaced; keyed by the bytes' hash it computes them again. Hashing is cheap
(SHA-256 runs at 1-2 GB/s; the 51 KITTI frames of ``kitti_seq1``, 14 MB, take about 8 ms) and
is done once per file and process: the digest is remembered with the file's size, modification
and change times, inode and device ("size and mtime backed by a content hash"), and a file
modified in the last seconds is hashed again each time (its timestamp may not yet tell a
later write apart). At most :data:`MEMO_FILES` digests are remembered, the least recently used
forgotten first, so that a long-running service localizing new files does not grow without bound.
"""

from __future__ import annotations

import hashlib
import os
import time
from collections import OrderedDict
from pathlib import Path

from transcamp.errors import TransCampError

DIGEST_CHARS = 32  # hex characters kept of the SHA-256 (128 bits)
RACY_NS = 2_000_000_000  # a file modified this recently is not remembered (coarse file system clocks)
MEMO_FILES = 65_536  # digests remembered per process (about 20 MB)

_MEMO: OrderedDict[str, tuple[tuple, str]] = OrderedDict()


def _stamp(st: os.stat_result) -> tuple:
    return st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino, st.st_dev


def image_digest(path: str | Path) -> str:
    """Hex digest of the bytes of the file ``path`` (hashed once per process while it is unchanged)."""
    key = os.path.abspath(path)
    try:
        st = os.stat(key)
        hit = _MEMO.get(key)
        if hit is not None and hit[0] == _stamp(st):
            _MEMO.move_to_end(key)
            return hit[1]
        with open(key, "rb") as fh:
            digest = hashlib.file_digest(fh, "sha256").hexdigest()[:DIGEST_CHARS]
        after = os.stat(key)
    except FileNotFoundError as exc:
        raise TransCampError(f"image {path} does not exist") from exc
    except OSError as exc:
        raise TransCampError(f"image {path}: cannot read it ({exc.strerror or exc})") from exc
    if _stamp(after) == _stamp(st) and time.time_ns() - max(st.st_mtime_ns, st.st_ctime_ns) > RACY_NS:
        _MEMO[key] = (_stamp(st), digest)
        _MEMO.move_to_end(key)
        while len(_MEMO) > MEMO_FILES:
            _MEMO.popitem(last=False)
    return digest
