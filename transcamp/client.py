"""A small client of ``transcamp serve`` (docs/serve.md), on the standard library alone.

    from transcamp.client import Client
    c = Client("http://127.0.0.1:8000", token=None)
    answer = c.localize("frame.png", intrinsics=[[500, 0, 320], [0, 500, 240], [0, 0, 1]], stream="cam0")
    answer["pose"]["q"], answer["pose"]["t"]   # world-from-camera, quaternion w x y z

A refused request raises :class:`ServiceError` with the HTTP status and the service's one-line error.
"""

from __future__ import annotations

import json
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

from transcamp.errors import TransCampError

CONTENT_TYPES = ((b"\x89PNG\r\n\x1a\n", "image/png"), (b"\xff\xd8\xff", "image/jpeg"))


class ServiceError(TransCampError):
    """A request the service refused (or could not answer): ``status`` (0: no answer) and its message."""

    def __init__(self, status: int, message: str, retry_after: str | None = None):
        super().__init__(f"{status}: {message}" if status else message)
        self.status, self.message, self.retry_after = status, message, retry_after


class Client:
    """``transcamp serve`` at ``url``; ``token``: what the service was started with."""

    def __init__(self, url: str, token: str | None = None, timeout: float = 120.0):
        self.url, self.token, self.timeout = url.rstrip("/"), token, timeout

    def _call(self, method: str, path: str, data: bytes | None = None, headers: dict | None = None) -> dict:
        req = urllib.request.Request(self.url + path, data=data, method=method, headers=dict(headers or {}))
        if self.token:
            req.add_header("Authorization", f"Bearer {self.token}")
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as resp:
                return json.loads(resp.read())
        except urllib.error.HTTPError as exc:
            body = exc.read()
            try:
                message = json.loads(body)["error"]
            except (ValueError, KeyError, TypeError):
                message = body.decode("utf-8", "replace").strip() or exc.reason
            raise ServiceError(exc.code, message, exc.headers.get("Retry-After")) from None
        except (urllib.error.URLError, OSError) as exc:
            raise ServiceError(0, f"{self.url}: no answer ({getattr(exc, 'reason', exc)})") from None

    def localize(self, image: bytes | str | Path, intrinsics=None, stream: str | None = None) -> dict:
        """The service's answer for one PNG or JPEG image (bytes, or a file's path); ``intrinsics``:
        its 3x3 camera matrix (nested lists or an array); ``stream``: the stream it belongs to."""
        data = image if isinstance(image, bytes) else Path(image).read_bytes()
        kind = next((k for magic, k in CONTENT_TYPES if data.startswith(magic)), "application/octet-stream")
        query = {}
        if intrinsics is not None:
            query["intrinsics"] = json.dumps([[float(v) for v in row] for row in intrinsics])
        if stream is not None:
            query["stream"] = stream
        path = "/localize" + ("?" + urllib.parse.urlencode(query) if query else "")
        return self._call("POST", path, data, {"Content-Type": kind})

    def health(self) -> dict:
        return self._call("GET", "/health")

    def map(self) -> dict:
        return self._call("GET", "/map")
