"""`transcamp bench serve`: throughput, latency and memory of `transcamp serve` under concurrent clients.

One service (``python -m transcamp serve`` on 127.0.0.1, a free port) localizes the images of
``--images`` for ``N`` concurrent clients (``--clients 1,4,16``), each sending one request after
the other for ``--seconds`` seconds or ``--max-requests`` requests in all, whichever comes first.
Mode ``single`` sends each image alone; ``stream`` makes each client a stream of its own
(frames in order, each localized in a window with its previous frames). The service admits as
many requests at once as there are clients (``--max-concurrency``), so that none is refused.

The JSON (``--out``) holds per mode and client count the requests done, throughput (requests/s),
latency percentiles (p50/p95/p99, ms), errors (any answer but 200: must be 0), and the service's
resident memory (RSS, MiB) after the warm-up and after each run: flat when nothing accumulates.
Only loopback, only bounded loops: a benchmark, never a timed test.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from transcamp.client import Client, ServiceError
from transcamp.errors import TransCampError
from transcamp.hardware import cpu_model, usable_cores
from transcamp.io import write_atomic_text
from transcamp.localize import list_images

MODES = ("single", "stream")


def rss_mib(pid: int) -> float | None:
    """Resident memory of process ``pid`` in MiB (Linux ``/proc``; None elsewhere)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def start_service(run_dir: Path, concurrency: int, extra: list[str]) -> tuple[subprocess.Popen, str]:
    """The service on 127.0.0.1 (a free port) -> (its process, its URL once it listens)."""
    proc = subprocess.Popen([sys.executable, "-m", "transcamp", "serve", "--run", str(run_dir), "--host", "127.0.0.1",
                             "--port", "0", "--max-concurrency", str(concurrency), *extra],
                            stdout=subprocess.PIPE, text=True)
    ready, _, _ = select.select([proc.stdout], [], [], 300)
    line = proc.stdout.readline() if ready else ""
    if "listening on http://" not in line:
        proc.kill()
        proc.wait()
        raise TransCampError(f"bench serve: the service did not start ({line.strip() or 'no answer in 300 s'})")
    return proc, line.split("listening on ")[1].split()[0]


def load(url: str, images: list[bytes], clients: int, seconds: float, max_requests: int, mode: str) -> dict:
    """``clients`` threads sending ``images`` in turn for ``seconds`` or ``max_requests`` in all."""
    latencies: list[float] = []
    failures: list[str] = []
    lock = threading.Lock()
    budget = [max_requests]
    deadline = time.perf_counter() + seconds

    def client(k: int) -> None:
        c = Client(url)
        stream = f"bench-{mode}-{clients}-{k}" if mode == "stream" else None
        i = k
        while time.perf_counter() < deadline:
            with lock:
                if budget[0] <= 0:
                    return
                budget[0] -= 1
            t0 = time.perf_counter()
            try:
                c.localize(images[i % len(images)], stream=stream)
            except ServiceError as exc:
                with lock:
                    failures.append(str(exc))
            else:
                with lock:
                    latencies.append(time.perf_counter() - t0)
            i += 1

    start = time.perf_counter()
    threads = [threading.Thread(target=client, args=(k,)) for k in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - start
    ms = np.asarray(latencies) * 1000
    pct = {f"p{p}": float(np.percentile(ms, p)) for p in (50, 95, 99)} if ms.size else {}
    return {"mode": mode, "clients": clients, "requests": len(latencies), "seconds": wall,
            "throughput_rps": len(latencies) / wall if wall > 0 else 0.0,
            "latency_ms": pct | ({"mean": float(ms.mean()), "max": float(ms.max())} if ms.size else {}),
            "errors": len(failures), "first_errors": failures[:3]}


def bench(run_dir: Path, folder: Path, clients: list[int], seconds: float, max_requests: int,
          modes: list[str], warmup: int = 3, extra: list[str] | None = None) -> dict:
    paths = list_images(folder)
    images = [p.read_bytes() for p in paths]
    proc, url = start_service(run_dir, max(clients), list(extra or []))
    try:
        health = Client(url).health()
        for k in range(warmup):  # (untimed: the first requests create the runtimes' sessions)
            Client(url).localize(images[k % len(images)])
        rss_start = rss_mib(proc.pid)
        runs = []
        for mode in modes:
            for n in clients:
                print(f"[bench serve] {mode}, {n} client(s), {seconds:g} s ...", file=sys.stderr, flush=True)
                runs.append(load(url, images, n, seconds, max_requests, mode) | {"rss_mib_after": rss_mib(proc.pid)})
        rss_end = rss_mib(proc.pid)
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return {
        "run": str(run_dir), "images": str(folder), "frames": len(images), "engine": health["engine"],
        "machine": {"cpu": cpu_model(), "usable_cores": usable_cores(), "load_before": os.getloadavg()},
        "service": {"url": url, "max_concurrency": max(clients), "extra": list(extra or [])},
        "seconds_per_run": seconds, "max_requests_per_run": max_requests, "warmup_requests": warmup,
        "rss_mib": {"start": rss_start, "end": rss_end}, "runs": runs,
        "errors": sum(r["errors"] for r in runs),
    }


def format_result(result: dict) -> str:
    lines = [f"transcamp serve on {result['machine']['cpu']} ({result['machine']['usable_cores']} cores), engine "
             f"{result['engine']}, {result['frames']} images; RSS {result['rss_mib']['start']:.0f} -> "
             f"{result['rss_mib']['end']:.0f} MiB",
             f"{'mode':<8}{'clients':>8}{'requests':>10}{'req/s':>8}{'p50 ms':>9}{'p95 ms':>9}{'p99 ms':>9}"
             f"{'errors':>8}"]
    for r in result["runs"]:
        lat = r["latency_ms"]
        lines.append(f"{r['mode']:<8}{r['clients']:>8}{r['requests']:>10}{r['throughput_rps']:>8.1f}"
                     f"{lat.get('p50', float('nan')):>9.0f}{lat.get('p95', float('nan')):>9.0f}"
                     f"{lat.get('p99', float('nan')):>9.0f}{r['errors']:>8}")
    return "\n".join(lines)


def _counts(text: str) -> list[int]:
    try:
        out = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        out = []
    if not out or any(n < 1 for n in out):
        raise TransCampError(f"--clients {text!r}: comma-separated counts >= 1, e.g. 1,4,16")
    return out


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run", required=True, type=Path, help="run directory of `transcamp train`")
    parser.add_argument("--images", required=True, type=Path, help="folder of PNG or JPEG images to send")
    parser.add_argument("--clients", default="1,4,16", help="concurrent clients per run (default 1,4,16)")
    parser.add_argument("--seconds", type=float, default=20.0, help="length of each run (default 20)")
    parser.add_argument("--max-requests", type=int, default=2000, help="requests per run at most (default 2000)")
    parser.add_argument("--modes", default="single,stream", help="single (images alone), stream (default both)")
    parser.add_argument("--out", type=Path, default=Path("runs/bench/serve.json"), help="JSON file to write")


def run(args: argparse.Namespace) -> int:
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if not modes or any(m not in MODES for m in modes):
        raise TransCampError(f"--modes {args.modes!r}: choose from {', '.join(MODES)}")
    if not args.seconds > 0 or args.max_requests < 1:
        raise TransCampError(f"--seconds must be > 0 and --max-requests >= 1, got {args.seconds} and "
                             f"{args.max_requests}")
    result = bench(args.run, args.images, _counts(args.clients), args.seconds, args.max_requests, modes)
    write_atomic_text(args.out, json.dumps(result, indent=2) + "\n")
    print(format_result(result))
    print(f"wrote {args.out}")
    return 1 if result["errors"] else 0
