"""Random training windows over every dataset of a run, as a resumable pure function of (seed, epoch)."""

from __future__ import annotations

import math

import numpy as np

from transcamp.windows import neighbour_windows, train_windows


class WindowSampler:
    """Epochs of random training windows over all parts, a pure function of (seed, epoch).

    Each epoch draws ``windows_per_epoch`` windows per part (default: one per ``window`` training
    frames), shuffles them, trims them to a multiple of ``batch * world`` and gives rank ``r``
    every ``world``-th. With augmented features each node also draws which copy it uses.
    ``reverse`` is the probability that a window is given in reverse capture order: test walks
    may go either way through a scene, and the temporal layers should not learn the training
    walks' direction. With anchor candidates (``part.anchors [M,K]``, ``model.anchor``) each node
    also draws which of its K candidates is its anchor (``part.anchor_draws`` distinct ones when
    the model triangulates from several). The state is just ``(epoch, position)``,
    so a resumed run sees exactly the same windows.
    """

    def __init__(self, parts: list, size: int, skip: int, batch: int, seed: int,
                 windows_per_epoch: int | None = None, rank: int = 0, world: int = 1, unordered: bool = False,
                 reverse: float = 0.0):
        self.parts, self.size, self.skip, self.batch = parts, int(size), int(skip), int(batch)
        self.seed, self.per_epoch, self.rank, self.world = int(seed), windows_per_epoch, rank, world
        self.unordered, self.reverse = bool(unordered), float(reverse)
        self.epoch, self.pos = 0, 0
        self._items: list | None = None

    def _build(self, epoch: int) -> list:
        rng = np.random.default_rng([self.seed, epoch])
        items = []
        for p, part in enumerate(self.parts):
            num = int(self.per_epoch or max(1, math.ceil(len(part.train) / self.size)))
            if self.unordered:
                if part.neighbours is None:
                    part.neighbours = neighbour_windows(part.train_feats[0].numpy(), self.size)
                chosen = [part.neighbours[i] for i in rng.integers(0, len(part.neighbours), size=num)]
            else:
                chosen = train_windows(part.train, self.size, skip=self.skip, num=num, rng=rng)
            items.extend((p, [int(i) for i in w]) for w in chosen)
        order = rng.permutation(len(items))
        items = [items[i] for i in order]
        chunk = self.batch * self.world
        while len(items) < chunk:
            items = items + items
        items = items[: len(items) - len(items) % chunk]
        out = []
        for p, w in items[self.rank::self.world]:
            copies = self.parts[p].copies
            sel = rng.integers(0, copies, size=len(w)).tolist() if copies > 1 else [0] * len(w)
            # no draw when off (such runs stay as they were) or for a one-frame window (nothing to turn)
            if self.reverse > 0 and len(w) > 1 and rng.random() < self.reverse:
                w, sel = w[::-1], sel[::-1]
            pick = _anchor_picks(self.parts[p], len(w), rng)
            out.append((p, w, sel, pick))
        return out

    def next_batch(self) -> list[tuple[int, list[int], list[int], list[int] | None]]:
        """``batch`` items ``(part, window frame indices, feature copy per node, anchor pick per node or None)``."""
        if self._items is None:
            self._items = self._build(self.epoch)
        if self.pos + self.batch > len(self._items):
            self.epoch, self.pos = self.epoch + 1, 0
            self._items = self._build(self.epoch)
        out = self._items[self.pos:self.pos + self.batch]
        self.pos += self.batch
        return out

    def state_dict(self) -> dict:
        return {"epoch": self.epoch, "pos": self.pos, "seed": self.seed}

    def load_state_dict(self, state: dict) -> None:
        self.epoch, self.pos, self.seed = int(state["epoch"]), int(state["pos"]), int(state["seed"])
        self._items = None


def _anchor_picks(part, n: int, rng: np.random.Generator):
    """Which of its anchor candidates each of a window's ``n`` nodes takes: one index per node, or
    ``part.anchor_draws`` distinct ones (a list per node) when the model triangulates; None without
    candidates."""
    if part.anchors is None:
        return None
    k = part.anchors.shape[1]
    if part.anchor_draws <= 1:
        return rng.integers(0, k, size=n).tolist()
    return np.argsort(rng.random((n, k)), axis=1)[:, :part.anchor_draws].tolist()
