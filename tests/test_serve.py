"""`transcamp serve` as a real process on a free loopback port, through real HTTP clients: the poses
localize gives, streams, bad input that never takes it down, tokens, a busy answer, a restart."""

from __future__ import annotations

import json
import os
import select
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import copy_test_images

from transcamp.client import Client, ServiceError
from transcamp.localize import localize

httpx = pytest.importorskip("httpx")

WINDOW = 4  # the tiny runs' graph.window (graph.skip 1)
MAX_BYTES = 300_000
MAX_PIXELS = 100_000  # the synthetic images: 341x256 = 87296


def start_server(run_dir: Path, tmp_path: Path, *extra: str, env: dict | None = None) -> tuple[subprocess.Popen, str]:
    """``python -m transcamp serve`` on port 0 -> (the process, its URL once it listens)."""
    log = open(tmp_path / f"serve-{time.monotonic_ns()}.log", "w")  # noqa: SIM115 - the server's stderr
    proc = subprocess.Popen([sys.executable, "-m", "transcamp", "serve", "--run", str(run_dir), "--port", "0",
                             *extra], stdout=subprocess.PIPE, stderr=log, text=True, env=env)
    ready, _, _ = select.select([proc.stdout], [], [], 120)
    line = proc.stdout.readline() if ready else ""
    if "listening on http://" not in line:
        proc.kill()
        proc.wait()
        log.close()
        pytest.fail(f"the service did not start: {line!r} {Path(log.name).read_text()[-2000:]}")
    return proc, line.split("listening on ")[1].split()[0]


def stop(proc: subprocess.Popen, sig=signal.SIGTERM) -> None:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="module")
def images(tmp_path_factory, synth_scene) -> list[Path]:
    return sorted(copy_test_images(tmp_path_factory.mktemp("serve-images"), synth_scene, 5).iterdir())


@pytest.fixture(scope="module")
def server(run_dir, tmp_path_factory):
    """One service for the module: one request at a time, 300 kB bodies, 100k pixels."""
    proc, url = start_server(run_dir, tmp_path_factory.mktemp("serve"), "--max-concurrency", "1", "--max-bytes",
                             str(MAX_BYTES), "--max-pixels", str(MAX_PIXELS))
    yield url
    stop(proc)


def post(url: str, data: bytes, kind: str = "image/png", **params) -> httpx.Response:
    return httpx.post(f"{url}/localize", content=data, headers={"Content-Type": kind}, params=params, timeout=60)


def pose(answer: dict) -> np.ndarray:
    return np.array(answer["pose"]["t"] + answer["pose"]["q"])


def localized(run_dir: Path, folder: Path, out: Path, **kwargs) -> np.ndarray:
    """``localize --sequential`` of ``folder``'s images: ``[M, 7]`` poses ``t q``."""
    res = localize(run_dir, folder, out, sequential=True, device="cpu", progress=False, **kwargs)
    return np.concatenate([res.t, res.q], 1)


def test_an_image_alone_is_localized_as_localize_window_1(server, run_dir, images, tmp_path):
    """Without a stream: each image alone, as ``localize --sequential --window 1`` (each image its
    own window); the answer names its convention, units, confidence and stage timings."""
    ref = localized(run_dir, images[0].parent, tmp_path / "w1.txt", window=1)
    for k, path in enumerate(images):
        res = post(server, path.read_bytes())
        assert res.status_code == 200, res.text
        answer = res.json()
        np.testing.assert_allclose(pose(answer), ref[k], rtol=0, atol=1e-6)
    assert answer["pose"]["quaternion"] == "w x y z" and answer["pose"]["units"] == "m"
    assert answer["pose"]["convention"].startswith("world-from-camera (camera-to-world)")
    assert answer["window"] == ["image.png"] and answer["stream"] is None and answer["engine"] == "onnxruntime"
    assert answer["confidence"] == {"inliers": 0, "no_edges": False, "refinement": None}
    assert {"decode", "embeddings", "network", "total"} <= set(answer["timings"])


def test_a_stream_localizes_each_frame_with_its_previous_frames(server, run_dir, images, synth_scene, tmp_path):
    """With a stream (and intrinsics): frame i in the window of frames i-3..i, as ``localize
    --sequential --skip 1`` of exactly those frames, saved under the names the stream gives them."""
    K = np.loadtxt(synth_scene / "intrinsics.txt")
    for i, path in enumerate(images):
        res = post(server, path.read_bytes(), stream="walk", intrinsics=json.dumps(K.tolist()))
        assert res.status_code == 200, res.text
        answer = res.json()
        names = [f"{k:09d}.png" for k in range(max(0, i - WINDOW + 1), i + 1)]
        assert answer["name"] == names[-1] and answer["window"] == names
        assert answer["stream"] == {"id": "walk", "frame": i}
        folder = tmp_path / f"window-{i}"
        folder.mkdir()
        for name, src in zip(names, images[max(0, i - WINDOW + 1):i + 1]):
            shutil.copy(src, folder / name)
        ref = localized(run_dir, folder, tmp_path / f"w{i}.txt", window=WINDOW, skip=1,
                        intrinsics=synth_scene / "intrinsics.txt")
        np.testing.assert_allclose(pose(answer), ref[-1], rtol=0, atol=1e-6)
        assert (answer["confidence"]["inliers"] > 0) == (i > 0) and answer["confidence"]["no_edges"] == (i == 0)


def _png(w: int, h: int) -> bytes:
    """A flat grey PNG of ``w x h`` (a few hundred bytes)."""
    return cv2.imencode(".png", np.full((h, w, 3), 90, np.uint8))[1].tobytes()


def _bad_requests(url: str, good: bytes) -> dict:
    def chunked():
        for _ in range(0, MAX_BYTES + 50_000, 50_000):
            yield b"\x89PNG\r\n\x1a\n" + bytes(49_992)

    def multipart_without_image():
        return httpx.post(f"{url}/localize", files={"picture": ("a.png", good, "image/png")}, timeout=60)

    def size_changed():
        assert post(url, good, stream="cam-size").status_code == 200
        return post(url, _png(200, 150), stream="cam-size")

    return {
        "not an image": (lambda: post(url, b"hello, not an image"), 400, "not a PNG or JPEG"),
        "truncated": (lambda: post(url, good[:3000]), 400, "cut short"),
        "too many pixels": (lambda: post(url, _png(400, 300)), 400, "over the limit of 100000 (--max-pixels)"),
        "intrinsics shape": (lambda: post(url, good, intrinsics="[[1, 2], [3, 4]]"), 400, "3x3"),
        "intrinsics not finite": (lambda: post(url, good, intrinsics="[[NaN, 0, 1], [0, 1, 1], [0, 0, 1]]"), 400,
                                  "finite"),
        "intrinsics not json": (lambda: post(url, good, intrinsics="fx=300"), 400, "JSON 3x3"),
        "stream id": (lambda: post(url, good, stream="../etc"), 400, "unknown stream id"),
        "stream size changed": (size_changed, 409, "its frames are 341x256, this one 200x150"),
        "body over the limit": (lambda: post(url, good + bytes(MAX_BYTES)), 413, "--max-bytes"),
        "chunked body over the limit": (lambda: httpx.post(f"{url}/localize", content=chunked(), timeout=60,
                                                           headers={"Content-Type": "image/png"}), 413, "--max-bytes"),
        "content type": (lambda: post(url, good, kind="text/plain"), 415, "Content-Type 'text/plain'"),
        "multipart without image": (multipart_without_image, 400, "no file field 'image'"),
    }


BAD = ["not an image", "truncated", "too many pixels", "intrinsics shape", "intrinsics not finite",
       "intrinsics not json", "stream id", "stream size changed", "body over the limit", "chunked body over the limit",
       "content type", "multipart without image"]


@pytest.mark.parametrize("case", BAD)
def test_bad_input_is_one_json_line_and_the_next_request_is_served(case, server, images):
    good = images[0].read_bytes()
    before = post(server, good).json()
    send, status, needle = _bad_requests(server, good)[case]
    res = send()
    assert res.status_code == status, res.text
    body = res.json()
    assert list(body) == ["error"] and "\n" not in body["error"] and needle in body["error"], body
    after = post(server, good)
    assert after.status_code == 200 and pose(after.json()).tolist() == pose(before).tolist()


def test_multipart_with_a_jpeg_and_the_client(server, images):
    """The multipart form (a JPEG, intrinsics and stream beside it) and ``transcamp.client``."""
    jpeg = cv2.imencode(".jpg", cv2.imread(str(images[0])))[1].tobytes()
    res = httpx.post(f"{server}/localize", files={"image": ("f.jpg", jpeg, "image/jpeg")},
                     data={"stream": "jpeg-cam"}, timeout=60)
    assert res.status_code == 200 and res.json()["stream"] == {"id": "jpeg-cam", "frame": 0}
    client = Client(server)
    assert client.localize(images[1])["pose"] == post(server, images[1].read_bytes()).json()["pose"]
    assert client.health()["status"] == "ok" and client.health()["max_concurrency"] == 1
    scene = client.map()
    assert scene["window"] == WINDOW and scene["units"] == "m" and scene["image_size"] == [341, 256]
    assert scene["intrinsics"][0][0] > 0 and scene["variant"] == "transcamp"
    with pytest.raises(ServiceError, match="415: Content-Type 'application/octet-stream'") as err:
        client.localize(b"junk")
    assert err.value.status == 415
    assert httpx.get(f"{server}/docs", timeout=10).status_code == 200
    assert "/localize" in httpx.get(f"{server}/openapi.json", timeout=10).json()["paths"]


def test_over_the_concurrency_limit_is_503_with_retry_after(server, images):
    """One request in progress (its body still arriving) takes the only slot: the next is 503."""
    data, release, done = images[0].read_bytes(), threading.Event(), {}

    def slow():
        yield data[:1000]
        release.wait(30)
        yield data[1000:]

    worker = threading.Thread(target=lambda: done.update(res=httpx.post(
        f"{server}/localize", content=slow(), headers={"Content-Type": "image/png"}, timeout=60)))
    worker.start()
    try:
        deadline = time.monotonic() + 20
        while httpx.get(f"{server}/health", timeout=10).json()["busy"] != 1:
            assert time.monotonic() < deadline, "the slow request never took its slot"
            time.sleep(0.05)
        busy = post(server, data)
        assert busy.status_code == 503 and busy.headers["Retry-After"] == "1" and "busy" in busy.json()["error"]
    finally:
        release.set()
        worker.join(60)
    assert done["res"].status_code == 200
    assert post(server, data).status_code == 200


def test_a_token_is_required_and_a_killed_service_serves_the_same_poses(run_dir, images, tmp_path):
    """Started with ``$TRANSCAMP_TOKEN``: 401 without it or with another, ``/health`` open; after a
    SIGKILL, the restarted service gives the same poses, alone and in a stream."""
    env = {**os.environ, "TRANSCAMP_TOKEN": "s3cret"}
    proc, url = start_server(run_dir, tmp_path, env=env)
    try:
        assert httpx.get(f"{url}/health", timeout=10).status_code == 200
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": "s3cret"}):
            res = httpx.post(f"{url}/localize", content=images[0].read_bytes(), timeout=60,
                             headers={"Content-Type": "image/png", **headers})
            assert res.status_code == 401 and "token" in res.json()["error"]
        assert httpx.get(f"{url}/map", timeout=10).status_code == 401
        client = Client(url, token="s3cret")
        first = [client.localize(images[0])] + [client.localize(p, stream="s") for p in images[:3]]
    finally:
        stop(proc, signal.SIGKILL)
    assert proc.returncode == -signal.SIGKILL
    proc, url = start_server(run_dir, tmp_path, env=env)
    try:
        client = Client(url, token="s3cret")
        again = [client.localize(images[0])] + [client.localize(p, stream="s") for p in images[:3]]
    finally:
        stop(proc)
    assert [a["pose"] for a in again] == [a["pose"] for a in first]


def test_off_loopback_without_a_token_it_refuses_to_start(run_dir):
    env = {k: v for k, v in os.environ.items() if k != "TRANSCAMP_TOKEN"}
    res = subprocess.run([sys.executable, "-m", "transcamp", "serve", "--run", str(run_dir), "--host", "0.0.0.0",
                          "--port", "0"], capture_output=True, text=True, env=env, timeout=60)
    assert res.returncode == 2 and "not a loopback address" in res.stderr and "--token" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def test_streams_are_bounded_least_recently_used_first_and_expire():
    from transcamp.serve import ServiceError as Refused
    from transcamp.serve import Streams

    now = [0.0]
    streams = Streams(keep=3, limit=2, idle=10, clock=lambda: now[0])
    a = streams.get("a", (4, 4), None)
    streams.get("b", (4, 4), None)
    assert streams.get("a", (4, 4), None) is a and a.frames.maxlen == 3
    streams.get("c", (4, 4), None)            # over the limit: b, the least recently used, goes
    assert streams.ids() == ["a", "c"]
    now[0] = 10.5
    streams.get("d", (4, 4), None)            # a and c idle for more than 10 s: expired
    assert streams.ids() == ["d"] and streams.get("a", (4, 4), None) is not a
    with pytest.raises(Refused, match="these intrinsics differ"):
        streams.get("d", (4, 4), np.eye(3))
