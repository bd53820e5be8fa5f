"""The machine a command runs on: which torch device to use, and the report benchmarks write.

torch is imported where a function needs it, so that a process that only counts cores or forks
workers (``bench.jobs``' spawned workers, before their run) does not pay its import (4-5 s here).
"""

from __future__ import annotations

import contextlib
import gc
import os
import platform
from pathlib import Path
from typing import TYPE_CHECKING

import cv2

from transcamp.errors import TransCampError

if TYPE_CHECKING:
    import torch


def resolve_device(requested: str = "auto", local_rank: int | None = None) -> torch.device:
    """``auto`` -> CUDA when available, else the CPU; ``cuda`` -> this process's GPU
    (``local_rank`` under torchrun); anything else as given. A GPU that is not there is an error."""
    import torch

    requested = str(requested)
    if requested == "auto":
        requested = "cuda" if torch.cuda.is_available() else "cpu"
    if requested.startswith("cuda"):
        if not torch.cuda.is_available():
            raise TransCampError(f"--device {requested}: CUDA is not available on this machine")
        if requested == "cuda":
            return torch.device("cuda", local_rank if local_rank is not None else torch.cuda.current_device())
    try:
        return torch.device(requested)
    except RuntimeError as exc:
        raise TransCampError(f"--device {requested!r}: not a device (cpu, cuda or cuda:N)") from exc


@contextlib.contextmanager
def fork_guard():
    """Fork worker processes inside this block safely.

    A forked child must never tear down a thread pool of its parent's (it would wait for threads
    that do not exist in the child): OpenCV's pool cannot even be resized there, so the block runs
    with OpenCV single-threaded (restored after); garbage (e.g. a dropped runtime session) is
    collected first, and what is left is frozen so that no child's collector frees it.
    """
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    gc.collect()
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()
        cv2.setNumThreads(threads)


ENV_WORKERS = "TRANSCAMP_WORKERS"  # the default count of worker processes (prepare's features and matching, synth)


THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@contextlib.contextmanager
def single_threaded_children():
    """Processes started inside this block (spawned: they read their environment at start-up) run
    OpenMP, OpenBLAS and MKL with one thread: a helper process beside a busy one must not run a
    second thread on the core the first one needs."""
    saved = {k: os.environ.get(k) for k in THREAD_ENV}
    os.environ.update({k: "1" for k in THREAD_ENV})
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask, else the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def resolve_count(value: int | None, env: str, key: str) -> int:
    """A per-stage thread or process count: ``value``, else ``$env``, else :func:`usable_cores`.

    ``key`` names the config key in the error for a value that is not a positive integer.
    """
    raw = value if value else os.environ.get(env)
    if not raw:
        return usable_cores()
    try:
        n = int(raw)
    except (TypeError, ValueError):
        raise TransCampError(f"{key} (or ${env}) = {raw!r}: expected a positive integer") from None
    if n < 1:
        raise TransCampError(f"{key} (or ${env}) must be >= 1, got {n}")
    return n


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what ``platform`` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_report() -> dict:
    """CPU model, usable cores, threads, GPU, library versions and the load when the report is made."""
    import torch

    usable = usable_cores()
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {
        "cpu": cpu_model(),
        "nproc": usable,
        "torch_threads": torch.get_num_threads(),
        "opencv_threads": cv2.getNumThreads(),
        "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "opencv": cv2.__version__,
        "platform": platform.platform(),
        "load_average_at_start": list(load) if load else None,
    }
