"""`transcamp serve`: an HTTP localization service on one in-memory localizer (docs/serve.md).

The run is loaded once (``localizer.Localizer.from_run``); FastAPI + uvicorn serve it:

* ``POST /localize``: one JPEG or PNG image, as the request body (``Content-Type: image/png`` or
  ``image/jpeg``, ``intrinsics`` and ``stream`` as query parameters) or as the multipart field
  ``image`` with ``intrinsics`` (a JSON 3x3 camera matrix of the image as sent) and ``stream``
  beside it. The answer: the pose (world-from-camera, quaternion w x y z, the training data's
  units), its confidence (verified inliers, refinement path, no-edge flag) and the seconds of
  each stage. Without a ``stream`` the image is localized alone (``localize --sequential
  --window 1`` of that image); with one, in a window of itself and the stream's previous
  ``window - 1`` frames (every ``localize.skip``-th, else ``graph.skip``-th), as the temporal graph was trained
  (``localize --sequential --skip 1`` of exactly those frames). A stream is created on its first
  frame and keeps only the encoded bytes of the frames its next windows need.
* ``GET /health``, ``GET /map`` (the run's scene, camera, units, variant, window); OpenAPI docs
  at ``/docs``.

Bad input is a 4xx with one JSON line ``{"error": "..."}`` and never stops the service: not a
PNG or JPEG image (400), cut short (400, ``io.data_truncation``), over ``--max-pixels`` (400),
intrinsics of the wrong shape, non-finite or not a camera matrix (400), a stream id of the wrong
form (400), a frame whose size or intrinsics differ from its stream's (409), a body over
``--max-bytes`` (413), another content type (415). At most ``--max-concurrency`` requests are
localized at once; one more is answered 503 with ``Retry-After`` (no queue). Streams expire
after ``--stream-idle`` seconds without a frame, and at most ``--max-streams`` are kept (the
least recently used is dropped). Bound to an address other than loopback the service needs a
token (``--token`` or ``$TRANSCAMP_TOKEN``), which clients send as ``Authorization: Bearer
TOKEN`` (compared with ``hmac.compare_digest``; without it: 401); ``/health`` and the docs stay open.
"""

from __future__ import annotations

import argparse
import asyncio
import hmac
import io
import ipaddress
import json
import os
import re
import socket
import tempfile
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import uvicorn
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from PIL import Image, UnidentifiedImageError
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException
from starlette.formparsers import MultiPartException, MultiPartParser

from transcamp.config import data_sections
from transcamp.datasets import load_section
from transcamp.errors import TransCampError, one_line
from transcamp.io import data_truncation, read_rgb
from transcamp.localizer import ENGINES, Localizer, check_intrinsics

TOKEN_ENV = "TRANSCAMP_TOKEN"
STREAM_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
POSE_CONVENTION = "world-from-camera (camera-to-world): x_world = R(q) x_camera + t"
IMAGE_TYPES = {"image/png": b"\x89PNG\r\n\x1a\n", "image/jpeg": b"\xff\xd8\xff"}
DEFAULT_PORT = 8000
DEFAULT_MAX_BYTES = 16 << 20
DEFAULT_MAX_PIXELS = 4096 * 4096


class ServiceError(Exception):
    """A request the service refuses: its HTTP status and one line saying why."""

    def __init__(self, status: int, message: str, headers: dict | None = None):
        super().__init__(message)
        self.status, self.message, self.headers = status, message, headers or {}


@dataclass(frozen=True)
class Limits:
    """What the service takes: requests localized at once, body bytes, image pixels, streams
    kept and the seconds a stream lives without a frame."""

    max_concurrency: int = 2
    max_bytes: int = DEFAULT_MAX_BYTES
    max_pixels: int = DEFAULT_MAX_PIXELS
    max_streams: int = 32
    stream_idle: float = 600.0

    def check(self) -> Limits:
        for name in ("max_concurrency", "max_bytes", "max_pixels", "max_streams"):
            if getattr(self, name) < 1:
                raise TransCampError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if not self.stream_idle > 0:
            raise TransCampError(f"--stream-idle must be > 0 seconds, got {self.stream_idle}")
        return self


@dataclass
class Stream:
    """One stream's camera (image size, intrinsics), its last frames' encoded bytes and count."""

    size: tuple[int, int]
    K: tuple | None
    frames: deque
    count: int = 0
    used: float = 0.0
    lock: threading.Lock = field(default_factory=threading.Lock)


class Streams:
    """The streams the service keeps: created on first use, at most ``limit`` (least recently
    used dropped first), expired after ``idle`` seconds without a frame (``clock`` seconds); each
    keeps ``keep`` frames."""

    def __init__(self, keep: int, limit: int, idle: float, clock=time.monotonic):
        self.keep, self.limit, self.idle, self.clock = keep, limit, idle, clock
        self._streams: OrderedDict[str, Stream] = OrderedDict()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self.ids())

    def ids(self) -> list[str]:
        """The streams kept, least recently used first."""
        with self._lock:
            return list(self._streams)

    def get(self, sid: str, size: tuple[int, int], K: np.ndarray | None) -> Stream:
        """Stream ``sid`` (new on first use) for a frame of ``size`` with intrinsics ``K``."""
        key = None if K is None else tuple(map(float, np.asarray(K).ravel()))
        now = self.clock()
        with self._lock:
            for old in [s for s, st in self._streams.items() if now - st.used > self.idle]:
                del self._streams[old]
            stream = self._streams.get(sid)
            if stream is None:
                while len(self._streams) >= self.limit:
                    self._streams.popitem(last=False)
                stream = self._streams[sid] = Stream(size, key, deque(maxlen=self.keep), used=now)
            self._streams.move_to_end(sid)
            stream.used = now
        if stream.size != size:
            raise ServiceError(409, f"stream {sid!r}: its frames are {stream.size[0]}x{stream.size[1]}, this one "
                                    f"{size[0]}x{size[1]}; send another camera's frames under another stream id")
        if stream.K != key:
            raise ServiceError(409, f"stream {sid!r}: these intrinsics differ from its first frame's; send another "
                                    "camera's frames under another stream id")
        return stream


def image_size(data: bytes, max_pixels: int) -> tuple[int, int]:
    """``(width, height)`` of PNG or JPEG bytes, read from their header: refused when they are
    not such an image, are cut short, or hold more than ``max_pixels`` pixels."""
    if not any(data.startswith(magic) for magic in IMAGE_TYPES.values()):
        raise ServiceError(400, "image: not a PNG or JPEG image")
    why = data_truncation(data)
    if why:
        raise ServiceError(400, f"image: {why}")
    try:
        with Image.open(io.BytesIO(data)) as im:
            w, h = im.size
    except (OSError, UnidentifiedImageError, Image.DecompressionBombError) as exc:
        raise ServiceError(400, f"image: not a decodable PNG or JPEG image ({one_line(exc)})") from None
    if w * h > max_pixels:
        raise ServiceError(400, f"image: {w}x{h} = {w * h} pixels, over the limit of {max_pixels} (--max-pixels)")
    return w, h


def decode(data: bytes) -> np.ndarray:
    """RGB uint8 of checked image bytes, decoded as ``localize`` decodes an image file (``io.read_rgb``)."""
    with tempfile.TemporaryDirectory(prefix="transcamp-upload-") as tmp:
        path = Path(tmp) / "upload"
        path.write_bytes(data)
        try:
            return read_rgb(path)
        except TransCampError:
            raise ServiceError(400, "image: not a decodable PNG or JPEG image") from None


def parse_intrinsics(text: str | None, size: tuple[int, int]) -> np.ndarray | None:
    """The ``intrinsics`` field: a JSON 3x3 camera matrix of the image as sent, its principal
    point inside the image (None when absent)."""
    if text is None or not text.strip():
        return None
    try:
        K = np.asarray(json.loads(text), dtype=np.float64)
    except (ValueError, TypeError):
        raise ServiceError(400, "intrinsics: expected a JSON 3x3 matrix of numbers, e.g. "
                                "[[500, 0, 320], [0, 500, 240], [0, 0, 1]]") from None
    try:
        return check_intrinsics(K, "intrinsics", size)
    except TransCampError as exc:
        raise ServiceError(400, str(exc)) from None


def scene_info(loc: Localizer) -> dict:
    """What ``GET /map`` answers: the run, its scene, camera, units and windows."""
    run = loc.run
    window, skip = loc.window_settings()
    info = {"run": str(run.run_dir), "variant": run.variant, "step": run.step, "engine": loc.engine.name,
            "window": window, "skip": skip, "pose": POSE_CONVENTION, "quaternion": "w x y z"}
    section = data_sections(run.config)[0]
    try:
        ds = load_section(section)
    except (TransCampError, OSError) as exc:
        return info | {"scene": None, "units": None, "intrinsics": None, "image_size": None,
                       "note": f"the training data cannot be read: {one_line(exc)}"}
    train = ds.split("train")
    cams = {tuple(np.asarray(f.K).ravel()) for f in train if f.K is not None}
    size = None
    if train:
        with Image.open(train[0].image) as im:
            size = list(im.size)
    return info | {"scene": {"format": ds.format, "root": str(ds.root), "name": ds.scene or Path(ds.root).name,
                             "training_frames": len(train)},
                   "units": ds.units,
                   "intrinsics": np.asarray(next(iter(cams))).reshape(3, 3).tolist() if len(cams) == 1 else None,
                   "image_size": size}


class Service:
    """The localizer, its streams and limits behind the HTTP endpoints (thread-safe)."""

    def __init__(self, localizer: Localizer, limits: Limits = Limits(), token: str | None = None):
        self.localizer, self.limits, self.token = localizer, limits.check(), token
        self.window, self.skip = localizer.window_settings()
        self.streams = Streams((self.window - 1) * self.skip, limits.max_streams, limits.stream_idle)
        self.info = scene_info(localizer)
        self.served = 0

    def authorize(self, header: str | None) -> None:
        """Refuse a request without the service's token (when it has one)."""
        if self.token is None:
            return
        given = header[7:].strip() if header and header.lower().startswith("bearer ") else ""
        if not hmac.compare_digest(given.encode(), self.token.encode()):
            raise ServiceError(401, "a token is required: send 'Authorization: Bearer TOKEN'",
                               {"WWW-Authenticate": "Bearer"})

    def localize(self, data: bytes, intrinsics: str | None = None, stream: str | None = None) -> dict:
        """The answer of ``POST /localize`` for the image bytes ``data`` (see the module doc)."""
        start = time.perf_counter()
        if stream is not None and not STREAM_ID.match(stream):
            raise ServiceError(400, f"stream {stream[:80]!r}: unknown stream id: ids are 1-64 characters of "
                                    "A-Z a-z 0-9 _ . - (a new id starts a stream)")
        size = image_size(data, self.limits.max_pixels)
        K = parse_intrinsics(intrinsics, size)
        rgb = decode(data)
        decoded = time.perf_counter() - start
        try:
            if stream is None:
                loc = self.localizer.localize_images([("image.png", rgb)], K, sequential=True, window=1)
                frame = None
            else:
                state = self.streams.get(stream, size, K)
                with state.lock:
                    name = f"{state.count:09d}.png"
                    before = list(reversed(state.frames))[self.skip - 1::self.skip][:self.window - 1][::-1]
                    images = [(n, decode(b)) for n, b in before] + [(name, rgb)]
                    loc = self.localizer.localize_images(images, K, sequential=True, window=self.window, skip=1)
                    state.frames.append((name, data))
                    frame = state.count
                    state.count += 1
        except TransCampError as exc:
            raise ServiceError(422, f"image: {exc}") from None
        self.served += 1
        i = len(loc.names) - 1
        return {
            "name": loc.names[i],
            "pose": {"convention": POSE_CONVENTION, "quaternion": "w x y z", "units": self.info["units"],
                     "q": [float(v) for v in loc.q[i]], "t": [float(v) for v in loc.t[i]]},
            "confidence": {"inliers": int(loc.inliers[i]), "no_edges": bool(loc.no_edge[i]),
                           "refinement": loc.paths[i]},
            "window": loc.windows[i],
            "stream": None if stream is None else {"id": stream, "frame": frame},
            "engine": loc.engine,
            "timings": {"decode": decoded, **loc.timings, "total": time.perf_counter() - start},
        }

    def health(self, busy: int) -> dict:
        return {"status": "ok", "run": self.info["run"], "engine": self.info["engine"], "served": self.served,
                "busy": busy, "max_concurrency": self.limits.max_concurrency, "streams": len(self.streams),
                "max_streams": self.limits.max_streams, "stream_idle_seconds": self.limits.stream_idle}


async def read_body(request: Request, max_bytes: int) -> bytes:
    """The request body, refused (413) past ``max_bytes`` before or while it arrives."""
    length = request.headers.get("content-length")
    if length is not None and length.isdigit() and int(length) > max_bytes:
        raise ServiceError(413, f"the request body is {int(length)} bytes, over the limit of {max_bytes} (--max-bytes)")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > max_bytes:
            raise ServiceError(413, f"the request body is over the limit of {max_bytes} bytes (--max-bytes)")
        chunks.append(chunk)
    return b"".join(chunks)


async def image_request(request: Request, max_bytes: int, intrinsics: str | None,
                        stream: str | None) -> tuple[bytes, str | None, str | None]:
    """``(image bytes, intrinsics, stream)`` of a ``POST /localize``, either form."""
    kind = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if kind not in (*IMAGE_TYPES, "multipart/form-data"):
        raise ServiceError(415, f"Content-Type {kind or 'none'!r}: send image/png or image/jpeg bytes, or "
                                "multipart/form-data with an 'image' field")
    body = await read_body(request, max_bytes)
    if kind != "multipart/form-data":
        return body, intrinsics, stream

    async def chunks():
        yield body
        yield b""

    try:
        form = await MultiPartParser(request.headers, chunks(), max_files=1, max_fields=8,
                                     max_part_size=max_bytes).parse()
    except MultiPartException as exc:
        raise ServiceError(400, f"multipart body: {exc.message}") from None
    image = form.get("image")
    if not isinstance(image, UploadFile):
        raise ServiceError(400, "multipart body: no file field 'image'")
    data = await image.read()
    fields = {k: form.get(k) for k in ("intrinsics", "stream")}
    if any(v is not None and not isinstance(v, str) for v in fields.values()):
        raise ServiceError(400, "multipart body: 'intrinsics' and 'stream' are text fields")
    return data, fields["intrinsics"] or intrinsics, fields["stream"] or stream


LOCALIZE_BODY = {"requestBody": {"required": True, "content": {
    "image/png": {"schema": {"type": "string", "format": "binary"}},
    "image/jpeg": {"schema": {"type": "string", "format": "binary"}},
    "multipart/form-data": {"schema": {"type": "object", "required": ["image"], "properties": {
        "image": {"type": "string", "format": "binary", "description": "PNG or JPEG bytes"},
        "intrinsics": {"type": "string", "description": "JSON 3x3 camera matrix of the image"},
        "stream": {"type": "string", "description": "stream id: [A-Za-z0-9_.-]{1,64}"}}}}}}}


def create_app(service: Service) -> FastAPI:
    """The FastAPI application of ``service``."""
    app = FastAPI(title="transcamp serve", version="1", description=(
        "Camera relocalization with a trained TransCamP run: POST an image, get its pose "
        f"({POSE_CONVENTION}; quaternion w x y z; the training data's units)."))
    slots = asyncio.Semaphore(service.limits.max_concurrency)
    busy = [0]

    def error(status: int, message: str, headers: dict | None = None) -> JSONResponse:
        return JSONResponse({"error": " ".join(str(message).split())}, status, headers)

    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: ServiceError):
        return error(exc.status, exc.message, exc.headers)

    @app.exception_handler(HTTPException)
    async def _http_error(request: Request, exc: HTTPException):
        return error(exc.status_code, exc.detail, getattr(exc, "headers", None))

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError):
        first = exc.errors()[0] if exc.errors() else {}
        where = ".".join(str(p) for p in first.get("loc", ()))
        return error(400, f"{where}: {first.get('msg', 'invalid request')}")

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception):
        return error(500, f"internal error: {type(exc).__name__}: {one_line(exc)}")

    @app.get("/health")
    async def health() -> dict:
        """The service is up: its run, engine, requests served and in progress, streams kept."""
        return service.health(busy[0])

    @app.get("/map")
    async def scene(request: Request) -> dict:
        """The run's scene: its data, training camera (intrinsics, image size), units, variant and windows."""
        service.authorize(request.headers.get("authorization"))
        return service.info

    @app.post("/localize", openapi_extra=LOCALIZE_BODY)
    async def localize(request: Request, intrinsics: str | None = None, stream: str | None = None) -> dict:
        """Localize one PNG or JPEG image (the body, or the multipart field ``image``); ``intrinsics``:
        its JSON 3x3 camera matrix; ``stream``: localize it in a window with the stream's last frames."""
        service.authorize(request.headers.get("authorization"))
        if slots.locked():
            raise ServiceError(503, f"busy: {service.limits.max_concurrency} requests in progress "
                                    "(--max-concurrency); retry shortly", {"Retry-After": "1"})
        async with slots:
            busy[0] += 1
            try:
                data, intrinsics, stream = await image_request(request, service.limits.max_bytes, intrinsics, stream)
                return await run_in_threadpool(service.localize, data, intrinsics, stream)
            finally:
                busy[0] -= 1

    return app


def is_loopback(host: str) -> bool:
    """Whether ``host`` is a loopback address (or ``localhost``)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def service_token(host: str, token: str | None) -> str | None:
    """The token in force: ``--token``, else ``$TRANSCAMP_TOKEN``; required off loopback."""
    token = token or os.environ.get(TOKEN_ENV) or None
    if token is None and not is_loopback(host):
        raise TransCampError(f"--host {host}: not a loopback address, so the service needs a token: give --token T "
                             f"or set {TOKEN_ENV} (clients send 'Authorization: Bearer T')")
    return token


def bind(host: str, port: int) -> socket.socket:
    """A listening socket on ``host:port`` (port 0: a free one)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise TransCampError(f"--host {host} --port {port}: cannot listen there ({exc.strerror or exc})") from None
    sock.listen(128)
    return sock


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run", required=True, type=Path, help="run directory of `transcamp train`")
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1; any other "
                                                           "needs a token)")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"port (default {DEFAULT_PORT}; 0: a free one)")
    parser.add_argument("--token", default=None, help=f"token clients must send (default ${TOKEN_ENV})")
    parser.add_argument("--max-concurrency", type=int, default=Limits.max_concurrency, metavar="N",
                        help="requests localized at once; one more is answered 503 (default %(default)s)")
    parser.add_argument("--max-bytes", type=int, default=DEFAULT_MAX_BYTES, metavar="B",
                        help="largest request body in bytes; larger: 413 (default %(default)s, 16 MiB)")
    parser.add_argument("--max-pixels", type=int, default=DEFAULT_MAX_PIXELS, metavar="P",
                        help="largest image in pixels (default %(default)s, 4096x4096)")
    parser.add_argument("--max-streams", type=int, default=Limits.max_streams, metavar="S",
                        help="streams kept; the least recently used is dropped (default %(default)s)")
    parser.add_argument("--stream-idle", type=float, default=Limits.stream_idle, metavar="SECONDS",
                        help="a stream without a frame for this long is dropped (default %(default)s)")
    parser.add_argument("--device", default="auto", help="auto, cpu or cuda[:N] (default auto)")
    parser.add_argument("--engine", default="auto", choices=ENGINES, help="the localizer's engine (default auto)")


def run(args: argparse.Namespace) -> int:
    token = service_token(args.host, args.token)
    limits = Limits(args.max_concurrency, args.max_bytes, args.max_pixels, args.max_streams, args.stream_idle).check()
    sock = bind(args.host, args.port)
    localizer = Localizer.from_run(args.run, args.engine, args.device, workers=1, resident=True)
    service = Service(localizer, limits, token)
    host, port = sock.getsockname()[:2]
    print(f"transcamp serve: listening on http://{host}:{port} (run {localizer.run.run_dir}, variant "
          f"{localizer.variant}, engine {localizer.engine.name}, windows of {service.window}; "
          f"{'token required' if token else 'no token'})", flush=True)
    config = uvicorn.Config(create_app(service), log_level="warning", access_log=False, timeout_graceful_shutdown=5)
    uvicorn.Server(config).run(sockets=[sock])  # (until SIGINT or SIGTERM)
    return 0
