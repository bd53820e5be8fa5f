"""The machine a command runs on: which torch device to use, and the report benchmarks write.

torch and OpenCV are imported where a function needs them, so that a process that only counts
cores or forks workers (``bench.jobs``' spawned workers, before their run) does not pay their
import (torch: 4-5 s here), and the CLI sets the allocator (:func:`keep_freed_memory`) for free.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import os
import platform
from pathlib import Path
from typing import TYPE_CHECKING

from transcamp.errors import TransCampError

if TYPE_CHECKING:
    import torch


def surely_cpu(requested: str = "auto") -> bool:
    """Whether ``--device requested`` resolves to the CPU, told without importing torch: ``cpu``,
    or ``auto`` where no GPU can be seen (``$CUDA_VISIBLE_DEVICES`` empty or ``-1``, or on Linux no
    NVIDIA, AMD or WSL GPU device node in /dev). False where unsure (macOS included):
    :func:`resolve_device` then decides."""
    requested = str(requested)
    if requested == "cpu":
        return True
    if requested != "auto":
        return False
    if os.environ.get("CUDA_VISIBLE_DEVICES", None) in ("", "-1"):
        return True
    dev = Path("/dev")
    return (platform.system() == "Linux" and not any(dev.glob("nvidia[0-9]*"))
            and not (dev / "kfd").exists() and not (dev / "dxg").exists())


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
    import cv2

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


MALLOC_ENV = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")  # glibc's own settings win over ours
MMAP_THRESHOLD = 32 << 20   # glibc's largest: buffers up to 32 MB come from the heap, not from mmap
TRIM_THRESHOLD = 256 << 20  # free heap kept for reuse before it is returned to the system


def keep_freed_memory() -> bool:
    """Let glibc reuse the large buffers that SIFT, matching and the backbone free, instead of
    returning each to the system and faulting its pages in again on the next image or pair.

    By default glibc maps a buffer above its (adaptive) threshold afresh and trims the heap above
    twice that, so every image's pyramid and every pair's distance matrix costs page faults:
    `transcamp localize` on 51 KITTI frames spent 4.1-6.0 s of system time, 1.8-2.7 s with this
    (CHANGELOG.md, 0.1.0, "Freed buffers kept for reuse"). Called once by the CLI: forked workers inherit the
    setting, and spawned ones (``bench --jobs``, the demo's PoseNet) read it from the two glibc
    variables, which it sets. False, doing nothing, off glibc or when ``MALLOC_MMAP_THRESHOLD_``
    or ``MALLOC_TRIM_THRESHOLD_`` is already set (the user's choice).
    """
    if any(k in os.environ for k in MALLOC_ENV) or platform.system() != "Linux":
        return False
    try:
        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3   # <malloc.h>
    if not (mallopt(m_mmap_threshold, MMAP_THRESHOLD) and mallopt(m_trim_threshold, TRIM_THRESHOLD)):
        return False
    os.environ.update(dict(zip(MALLOC_ENV, (str(MMAP_THRESHOLD), str(TRIM_THRESHOLD)))))  # spawned children
    return True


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
    import cv2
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
