"""Benchmark runs side by side: one process per core, each on its own torch thread.

The benchmark's networks are small, so one training keeps one core busy, and a second thread in
the same process gains little (and loses much when the cores are shared: ``--threads``). Runs are
independent, so ``bench accuracy --jobs N`` trains N of them at once in fresh (``spawn``)
processes, which import torch themselves and never inherit its thread pools (the thread count
reaches them as ``$OMP_NUM_THREADS``, read when a run imports torch). Each worker matches on one
core too (``$TRANSCAMP_WORKERS=1``), as the cores are already taken by the runs.

Ctrl-C reaches every process of the terminal: a worker in training checkpoints at the end of its
step and stops (``training.loop``), the rest are cancelled, and the same command resumes.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

from transcamp.hardware import ENV_WORKERS, usable_cores


def resolve_jobs(jobs: int | None, threads: int, device: str) -> int:
    """``--jobs``: as given, else 1 on a GPU and one run per ``threads`` usable cores on the CPU."""
    if jobs is not None:
        return jobs
    import torch

    if device.startswith("cuda") or (device == "auto" and torch.cuda.is_available()):
        return 1
    return max(1, usable_cores() // max(threads, 1))


def _init_worker(threads: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # training installs its own handler (checkpoint, then stop)
    os.environ[ENV_WORKERS] = "1"
    os.environ["OMP_NUM_THREADS"] = str(threads)  # torch's intra-op threads, once the run imports it
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(threads)


def run_all(fn: Callable, calls: Sequence[tuple], jobs: int, threads: int,
            started: Callable[[int], None], finished: Callable[[int, object], None],
            phases: Sequence[int] | None = None) -> list:
    """``[fn(*calls[0]), fn(*calls[1]), ...]``, ``jobs`` at a time.

    ``phases[i]`` (default all 0): a call starts only once every call of a lower phase has ended
    (``bench accuracy``'s ``+refine`` runs score runs that others train). ``started(i)`` is told
    when call i begins (with one job) or is queued (with several); ``finished(i, result)`` as each
    ends, in the order they end. The first error stops the rest and is raised here.
    """
    results: list = [None] * len(calls)
    phases = [0] * len(calls) if phases is None else list(phases)
    groups = [[i for i in range(len(calls)) if phases[i] == p] for p in sorted(set(phases))]
    if jobs <= 1 or len(calls) <= 1:
        for i in (i for group in groups for i in group):
            started(i)
            results[i] = fn(*calls[i])
            finished(i, results[i])
        return results
    pool = ProcessPoolExecutor(min(jobs, len(calls)), mp_context=mp.get_context("spawn"),
                               initializer=_init_worker, initargs=(threads,))
    try:
        for group in groups:
            futures = {}
            for i in group:
                started(i)
                futures[pool.submit(fn, *calls[i])] = i
            pending = set(futures)
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in sorted(done, key=futures.get):
                    results[futures[fut]] = fut.result()  # (raises a run's error)
                    finished(futures[fut], results[futures[fut]])
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
    return results
