"""The training window sampler: reversed windows (train.reverse_windows) and exact resume."""

from types import SimpleNamespace

import numpy as np

from transcamp.datasets import Frame
from transcamp.training.sampler import WindowSampler


def _part(n=40):
    frames = [Frame(f"s/{i}", f"s/{i}.png", np.array([1.0, 0, 0, 0]), np.zeros(3), "s", i, "train")
              for i in range(n)]
    return SimpleNamespace(train=frames, copies=1, neighbours=None, anchors=None)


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
