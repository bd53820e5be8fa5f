"""Windows: which frames of a split form one view graph.

A window is a list of indices into the split's frame list. ``frames`` may be any objects with
``.sequence`` and ``.index`` attributes (e.g. :class:`transcamp.datasets.Frame`) or plain sequence
ids (strings); frames of one sequence are taken in ``.index`` order (list order for plain ids).
Windows never mix sequences. ``skip`` counts positions in the split, not ``.index`` values: with
``skip=2`` a window is every second frame of its sequence.

* :func:`train_windows` – random windows for training.
* :func:`test_windows` – a tiling: every frame in exactly one window.
* :func:`neighbour_windows` – unordered sets: a frame plus its most similar frames.
* :func:`matching_skip` – the training skip whose windows are spaced as the query windows are.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from transcamp.errors import TransCampError

TRAIN_COVERAGE = 1.0
"""Default ``coverage`` of :func:`train_windows`: windows per epoch = ceil(coverage * frames / size)."""


def _check_size(size, name: str = "size") -> int:
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 1:
        raise TransCampError(f"window {name} must be an integer >= 1, got {size!r}")
    return int(size)


def _groups(frames: Sequence) -> list[list[int]]:
    """Split positions into sequences (first-appearance order), each sorted by frame index."""
    if len(frames) == 0:
        raise TransCampError("cannot build windows: the split has no frames")
    groups: dict[str, list[tuple[int, int]]] = {}
    for pos, fr in enumerate(frames):
        if isinstance(fr, str):
            seq, idx = fr, pos
        else:
            try:
                seq, idx = fr.sequence, fr.index
            except AttributeError:
                raise TransCampError(f"frame {pos} of the split has no .sequence/.index: {fr!r}") from None
        groups.setdefault(str(seq), []).append((int(idx), pos))
    return [[pos for _, pos in sorted(members)] for members in groups.values()]


def sequence_groups(frames: Sequence) -> list[list[int]]:
    """Positions of each sequence of the split, in capture order (sequences in first-seen order)."""
    return _groups(frames)


def train_windows(frames: Sequence, size: int, skip: int = 1, num: int | None = None,
                  rng: np.random.Generator | int | None = None,
                  coverage: float = TRAIN_COVERAGE) -> list[list[int]]:
    """``num`` random windows of ``size`` frames, every ``skip``-th frame of one sequence.

    A sequence is drawn with probability proportional to its length, then a start uniformly
    among those where the whole window fits (``(size - 1) * skip + 1`` consecutive frames).
    A sequence shorter than that gives a shorter window: every ``skip``-th frame from a random
    start in its first ``skip`` frames. ``num`` defaults to ``ceil(coverage * len(frames) / size)``
    (``coverage=1``: one epoch shows each frame about once). ``rng``: a numpy Generator or a seed
    (``None`` draws fresh entropy). Each window lists split positions in capture order.
    """
    size, skip = _check_size(size), _check_size(skip, "skip")
    groups = _groups(frames)
    if num is None:
        if not coverage > 0:
            raise TransCampError(f"train window coverage must be > 0, got {coverage!r}")
        num = math.ceil(coverage * len(frames) / size)
    if isinstance(num, bool) or not isinstance(num, (int, np.integer)) or num < 0:
        raise TransCampError(f"number of train windows must be an integer >= 0, got {num!r}")
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    lengths = np.array([len(g) for g in groups], dtype=np.float64)
    span = (size - 1) * skip + 1
    windows = []
    for g in gen.choice(len(groups), size=int(num), p=lengths / lengths.sum()):
        members = groups[g]
        if len(members) >= span:
            start = int(gen.integers(0, len(members) - span + 1))
            windows.append(members[start:start + span:skip])
        else:
            start = int(gen.integers(0, min(skip, len(members))))
            windows.append(members[start::skip][:size])
    return windows


def frame_spacing(frames: Sequence, skip: int = 1) -> float | None:
    """The median ``.index`` step between frames ``skip`` positions apart in one sequence (None: no such pair)."""
    steps = []
    for members in _groups(frames):
        idx = [frames[p].index if not isinstance(frames[p], str) else p for p in members]
        steps += [b - a for a, b in zip(idx, idx[skip:])]
    return float(np.median(steps)) if steps else None


def matching_skip(train: Sequence, queries: Sequence, max_skip: int = 16) -> int:
    """The training ``graph.skip`` whose windows step through the capture as windows of consecutive
    ``queries`` do (query skip 1): under an every-k-th protocol, k - 1; where the queries are whole
    sequences of consecutive frames, 1. The steps are compared on a log scale (the smaller skip on a tie);
    1 where either split has no two frames of one sequence."""
    target = frame_spacing(queries) if len(queries) else None
    if not target or target <= 0 or not len(train):
        return 1
    best, best_gap = 1, math.inf
    for skip in range(1, max_skip + 1):
        spacing = frame_spacing(train, skip)
        if spacing is None or spacing <= 0:
            break
        gap = abs(math.log(spacing / target))
        if gap < best_gap - 1e-9:
            best, best_gap = skip, gap
    return best


def test_windows(frames: Sequence, size: int, skip: int = 1) -> list[list[int]]:
    """Tile the split so that every frame is in exactly one window.

    Within each sequence, the frames are split into ``skip`` interleaved chains (positions
    ``r, r + skip, r + 2 skip, ...`` for ``r = 0 .. skip-1``) and each chain is cut into
    consecutive windows of ``size``; the last window of a chain may be shorter. Windows are
    ordered by sequence, then chain, then time.
    """
    size, skip = _check_size(size), _check_size(skip, "skip")
    windows = []
    for members in _groups(frames):
        for r in range(min(skip, len(members))):
            chain = members[r::skip]
            windows.extend(chain[i:i + size] for i in range(0, len(chain), size))
    return windows


def neighbour_windows(descriptors, size: int, cover: bool = False) -> list[list[int]]:
    """Windows for unordered sets from global descriptors ``[M, D]`` (numpy or torch) by cosine similarity.

    ``cover=False``: one window per frame ``i``, ``[i, j1, ..., j_{size-1}]`` with its
    ``size - 1`` most similar other frames (most similar first, ties by lower index); only the
    window's centre (first element) takes its prediction from that window, so every frame is
    predicted exactly once while appearing in several windows as context.
    ``cover=True``: a partition – greedily, the lowest unassigned frame becomes a centre and takes
    its ``size - 1`` most similar *unassigned* frames; every frame is in exactly one window and is
    predicted there (fewer windows; the last ones gather the leftovers and may be shorter).
    ``size`` larger than ``M`` is clipped to ``M``.
    """
    size = _check_size(size)
    if hasattr(descriptors, "detach"):   # a torch tensor, possibly on an accelerator
        descriptors = descriptors.detach().cpu().numpy()
    desc = np.asarray(descriptors, dtype=np.float64)
    if desc.ndim != 2:
        raise TransCampError(f"descriptors must be a 2-D array [frames, dim], got shape {desc.shape}")
    m = desc.shape[0]
    if m == 0:
        raise TransCampError("cannot build windows: the split has no frames (0 descriptors)")
    if not np.all(np.isfinite(desc)):
        raise TransCampError("descriptors contain NaN or infinite values")
    unit = desc / np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
    sim = unit @ unit.T
    np.fill_diagonal(sim, np.inf)
    order = np.argsort(-sim, axis=1, kind="stable")   # row i starts with i itself
    size = min(size, m)
    if not cover:
        return [[int(i)] + [int(j) for j in order[i] if j != i][: size - 1] for i in range(m)]
    assigned = np.zeros(m, dtype=bool)
    windows = []
    for i in range(m):
        if assigned[i]:
            continue
        members = [int(j) for j in order[i] if not assigned[j]][:size]
        assigned[members] = True
        windows.append(members)
    return windows
