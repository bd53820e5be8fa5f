"""Training batches, built ahead in ``DataLoader`` worker processes when images must be loaded.

With a fine-tuned backbone every window carries images (decoded, resized, photometrically
augmented: ``preprocess.FrameImages``), which costs as much as a training step on the CPU; with a
frozen backbone a batch is a few tensor lookups. So ``train.loader_workers`` (default: one worker
when the backbone is fine-tuned and the machine has two cores or more, else none) worker processes
of a ``torch.utils.data.DataLoader`` build the next batches while the model trains on this one.

The window sampler stays in the training process and draws the windows in the same order as
without workers; each batch travels with the sampler state right after its windows were drawn,
and the checkpoint stores the state of the last batch *trained on*, not of the ones prefetched,
so a resumed run sees exactly the same batches either way (``tests/training``). A batch is a pure
function of its windows (augmentation is seeded by frame and copy), so workers change nothing
but the time.
"""

from __future__ import annotations

import signal
from collections.abc import Iterator

import torch
from torch.utils.data import DataLoader, Dataset

from transcamp.batch import batch_from_items
from transcamp.hardware import fork_guard, usable_cores
from transcamp.training.sampler import WindowSampler


def loader_workers(cfg: dict, fine_tuned: bool) -> int:
    """``train.loader_workers``, or its default: 1 for a fine-tuned backbone on >= 2 cores, else 0."""
    value = cfg["train"].get("loader_workers")
    if value is not None:
        return int(value)
    return 1 if fine_tuned and usable_cores() >= 2 else 0


class _Batches(Dataset):
    """``(items, sampler state) -> (batch, window names, sampler state)`` (items index the dataset)."""

    def __init__(self, parts: list):
        self.parts = parts

    def __getitem__(self, request):
        items, state = request
        batch, names = batch_from_items(self.parts, items)
        return batch, names, state

    def __len__(self) -> int:  # pragma: no cover - the sampler below is endless
        raise TypeError("an endless stream of training batches")


class _Requests:
    """The DataLoader's sampler: the window sampler's batches, each with the state after drawing it."""

    def __init__(self, sampler: WindowSampler):
        self.sampler = sampler

    def __iter__(self):
        while True:
            items = self.sampler.next_batch()
            yield items, self.sampler.state_dict()


def training_batches(parts: list, sampler: WindowSampler, workers: int) -> Iterator[tuple[dict, list, dict]]:
    """Endless ``(batch, names, sampler state after it)``; built in ``workers`` processes (0: here)."""
    if workers <= 0:
        while True:
            items = sampler.next_batch()
            batch, names = batch_from_items(parts, items)
            yield batch, names, sampler.state_dict()
    loader = DataLoader(_Batches(parts), batch_size=None, sampler=_Requests(sampler), num_workers=workers,
                        prefetch_factor=2, persistent_workers=False, multiprocessing_context="fork",
                        worker_init_fn=_init_worker, generator=torch.Generator().manual_seed(0))
    # (its own generator: the workers' seed must not be drawn from the global RNG, which dropout uses)
    with fork_guard():
        batches = iter(loader)
    try:
        yield from batches
    finally:
        batches._shutdown_workers()  # at once, not when the garbage collector gets to it


def _init_worker(_: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C stops the training process, which ends the workers
    torch.set_num_threads(1)
