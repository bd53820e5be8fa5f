"""The training window sampler: reversed windows (train.reverse_windows) and exact resume."""

from types import SimpleNamespace

import numpy as np
import torch

from transcamp.batch import batch_from_items
from transcamp.datasets import Frame
from transcamp.training.sampler import WindowSampler


def _part(n=40):
    frames = [Frame(f"s/{i}", f"s/{i}.png", np.array([1.0, 0, 0, 0]), np.zeros(3), "s", i, "train")
              for i in range(n)]
    return SimpleNamespace(train=frames, copies=1, neighbours=None, anchors=None, anchor_draws=1)


def _windows(reverse, steps=30, state=None, size=5):
    s = WindowSampler([_part()], size=size, skip=1, batch=2, seed=4, reverse=reverse)
    if state:
        s.load_state_dict(state)
    return [w for _ in range(steps) for _, w, *_ in s.next_batch()], s.state_dict()


def test_reverse_windows_flip_about_the_given_share():
    plain, _ = _windows(0.0)
    flipped, _ = _windows(0.5)
    assert all(w == sorted(w) for w in plain)  # off: capture order, as before the option
    backwards = [w for w in flipped if w == sorted(w, reverse=True)]
    assert 0.3 < len(backwards) / len(flipped) < 0.7
    assert all(w == sorted(w) or w == sorted(w, reverse=True) for w in flipped)
    assert all(w == sorted(w, reverse=True) for w in _windows(1.0)[0])
    assert _windows(0.5, size=1) == _windows(0.0, size=1)  # one-frame windows draw nothing


def test_reverse_windows_resume_exactly():
    full, _ = _windows(0.5, steps=20)
    first, state = _windows(0.5, steps=7)
    rest, _ = _windows(0.5, steps=13, state=state)
    assert first + rest == full


def test_triangulating_parts_draw_distinct_candidates_per_node():
    """``part.anchor_draws`` k > 1: each node draws k distinct candidates, and the batch ranks them
    ``[B,N,k]`` (with their geometry ``[B,N,k,8]``); k = 1 draws one index per node."""
    part = _part()
    rng = np.random.default_rng(0)
    part.anchors = rng.integers(0, 40, size=(40, 6))
    part.anchor_geometry = rng.normal(size=(40, 6, 8)).astype(np.float32)
    part.graph, part.images, part.normalizer, part.train_feats = None, None, None, torch.zeros(1, 40, 4)
    part.anchor_draws = 1
    single = WindowSampler([part], size=5, skip=1, batch=2, seed=1).next_batch()
    assert all(isinstance(j, int) for _, _, _, pick in single for j in pick)
    part.anchor_draws = 3
    items = WindowSampler([part], size=5, skip=1, batch=2, seed=1).next_batch()
    for _, w, _, pick in items:
        assert len(pick) == len(w) and all(len(set(p)) == 3 and all(0 <= j < 6 for j in p) for p in pick)
    batch, _ = batch_from_items([part], items)
    assert batch["anchor_index"].shape == (2, 5, 3) and batch["anchor_geom"].shape == (2, 5, 3, 8)
    _, w, _, pick = items[0]
    assert batch["anchor_index"][0].tolist() == [[int(part.anchors[i, j]) for j in p] for i, p in zip(w, pick)]
    assert torch.equal(batch["anchor_geom"][0, 1, 2], torch.as_tensor(part.anchor_geometry[w[1], pick[1][2]]))
