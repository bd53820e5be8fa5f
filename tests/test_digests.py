"""Content digests of images: the SHA-256 of the bytes, remembered per process while the file is unchanged,
at most ``MEMO_FILES`` of them (least recently used forgotten first)."""

from __future__ import annotations

import hashlib

import pytest

from transcamp import digests
from transcamp.errors import TransCampError


def image(path, data: bytes):
    path.write_bytes(data)
    return path


def test_the_digest_is_the_bytes_hash_and_follows_a_change(tmp_path, monkeypatch):
    fresh = image(tmp_path / "new.png", b"just written")   # changed within the racy window: not remembered
    assert digests.image_digest(fresh) == hashlib.sha256(b"just written").hexdigest()[:digests.DIGEST_CHARS]
    assert str(fresh.resolve()) not in digests._MEMO
    monkeypatch.setattr(digests, "RACY_NS", -1)             # (as if it had been written long ago)
    first = image(tmp_path / "a.png", b"first image")
    assert digests.image_digest(first) == hashlib.sha256(b"first image").hexdigest()[:digests.DIGEST_CHARS]
    assert str(first.resolve()) in digests._MEMO
    image(first, b"another image, longer")
    assert digests.image_digest(first) == hashlib.sha256(b"another image, longer").hexdigest()[:digests.DIGEST_CHARS]


def test_the_memory_is_bounded_least_recently_used_first(tmp_path, monkeypatch):
    monkeypatch.setattr(digests, "MEMO_FILES", 3)
    monkeypatch.setattr(digests, "RACY_NS", -1)
    monkeypatch.setattr(digests, "_MEMO", type(digests._MEMO)())
    files = [image(tmp_path / f"{i}.png", bytes([i]) * (i + 1)) for i in range(5)]
    for f in files[:3]:
        digests.image_digest(f)
    digests.image_digest(files[0])          # used again: the most recent
    for f in files[3:]:
        digests.image_digest(f)
    assert list(digests._MEMO) == [str(files[i].resolve()) for i in (0, 3, 4)]


def test_a_missing_or_unreadable_image_is_one_line_naming_it(tmp_path):
    with pytest.raises(TransCampError, match="nope.png does not exist"):
        digests.image_digest(tmp_path / "nope.png")
    with pytest.raises(TransCampError, match="cannot read it"):
        digests.image_digest(tmp_path)   # a folder
