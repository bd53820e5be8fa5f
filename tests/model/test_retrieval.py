"""Retrieval baseline: nearest training image by cosine similarity."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from transcamp.errors import TransCampError
from transcamp.model import RetrievalLocalizer


def _index(M=20, C=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(M, C, generator=g)
    q = torch.nn.functional.normalize(torch.randn(M, 4, generator=g), dim=-1)
    return d, q, torch.randn(M, 3, generator=g)


def test_training_descriptors_return_their_own_poses():
    d, q, t = _index()
    loc = RetrievalLocalizer(d, q, t)
    pq, pt = loc.predict(d * 3.0)          # cosine similarity ignores scale
    assert torch.equal(pq, q) and torch.equal(pt, t)
    idx, sim = loc.nearest(d[5] + 0.01 * torch.randn(16))
    assert idx.tolist() == [5] and sim.item() > 0.99


def test_numpy_input_state_round_trip(tmp_path):
    d, q, t = _index()
    loc = RetrievalLocalizer(d.numpy(), q.numpy(), t.numpy())
    torch.save(loc.state(), tmp_path / "index.pt")
    again = RetrievalLocalizer.from_state(torch.load(tmp_path / "index.pt", weights_only=True))
    assert torch.equal(again.predict(d[:3])[1], t[:3])
    assert isinstance(np.asarray(again.predict(d[:1])[0]), np.ndarray)


def test_answers_the_networks_batch_interface():
    """``forward(batch)``: world-unit poses of the nearest training image for every node."""
    d, q, t = _index()
    loc = RetrievalLocalizer(d, q, t)
    out = loc({"features": torch.stack([d[[4, 7]], d[[1, 1]]])})
    assert out["retrieved"].tolist() == [[4, 7], [1, 1]]
    assert torch.equal(out["q"][0, 1], q[7]) and torch.equal(out["t_world"][1, 0], t[1]) and "t" not in out


def test_errors(tmp_path):
    d, q, t = _index()
    with pytest.raises(TransCampError):
        RetrievalLocalizer(d, q[:3], t)
    with pytest.raises(TransCampError):
        RetrievalLocalizer(d, q, t).predict(torch.zeros(2, 5))
    with pytest.raises(TransCampError, match="descriptors, q and t"):
        RetrievalLocalizer.from_state({"q": q})
