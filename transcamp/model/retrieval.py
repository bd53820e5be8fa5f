"""Retrieval baseline: the pose of the most similar training image (no learning)."""

from __future__ import annotations

from typing import Dict

import torch
from torch import nn

from ..errors import TransCampError


class RetrievalLocalizer(nn.Module):
    """Nearest neighbour by cosine similarity of global descriptors.

    ``j* = argmax_j <d / |d|, d_j / |d_j|>``; the prediction is ``(q_j*, t_j*)``.
    ``train_descriptors [M,C]``, ``train_q [M,4]``, ``train_t [M,3]`` (torch or numpy; ``t`` in
    world units). It answers the networks' interface: ``forward(batch)`` takes the batch's
    ``features [B,N,C]`` and returns ``q [B,N,4]`` and, since its poses are already in world units,
    ``t_world [B,N,3]`` instead of a normalised ``t``, plus ``retrieved`` and ``similarity [B,N]``.
    """

    def __init__(self, train_descriptors, train_q, train_t):
        super().__init__()
        d, q, t = (torch.as_tensor(a).detach().float().cpu() for a in (train_descriptors, train_q, train_t))
        if d.dim() != 2 or q.shape != (d.shape[0], 4) or t.shape != (d.shape[0], 3):
            raise TransCampError(f"retrieval needs descriptors [M,C], q [M,4], t [M,3]; got "
                                 f"{tuple(d.shape)}, {tuple(q.shape)}, {tuple(t.shape)}")
        if d.shape[0] == 0:
            raise TransCampError("retrieval needs at least one training image")
        self.register_buffer("descriptors", d)
        self.register_buffer("q", q)
        self.register_buffer("t", t)
        self.register_buffer("_unit", d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12), persistent=False)

    def state(self) -> Dict[str, torch.Tensor]:
        """What a checkpoint stores (tensors only)."""
        return {"descriptors": self.descriptors.cpu(), "q": self.q.cpu(), "t": self.t.cpu()}

    @classmethod
    def from_state(cls, state: dict) -> "RetrievalLocalizer":
        try:
            return cls(state["descriptors"], state["q"], state["t"])
        except (KeyError, TypeError) as exc:
            raise TransCampError(f"retrieval state needs descriptors, q and t ({exc})") from None

    def nearest(self, descriptors) -> tuple[torch.Tensor, torch.Tensor]:
        """``descriptors [K,C] -> (index [K] long, cosine similarity [K])`` of the best match."""
        x = torch.as_tensor(descriptors).detach().float().to(self.descriptors.device)
        if x.dim() == 1:
            x = x.unsqueeze(0)
        if x.shape[-1] != self.descriptors.shape[1]:
            raise TransCampError(f"descriptor size {x.shape[-1]} differs from the training "
                                 f"descriptors' {self.descriptors.shape[1]}")
        sim = (x / x.norm(dim=-1, keepdim=True).clamp_min(1e-12)) @ self._unit.T
        best, idx = sim.max(dim=-1)
        return idx, best

    def predict(self, descriptors) -> tuple[torch.Tensor, torch.Tensor]:
        """``descriptors [K,C] -> (q [K,4], t [K,3])`` copied from the nearest training image."""
        idx, _ = self.nearest(descriptors)
        return self.q[idx].clone(), self.t[idx].clone()

    def forward(self, batch: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        feats = batch["features"]
        B, N, C = feats.shape
        idx, sim = self.nearest(feats.reshape(B * N, C))
        return {"q": self.q[idx].reshape(B, N, 4), "t_world": self.t[idx].reshape(B, N, 3),
                "retrieved": idx.reshape(B, N), "similarity": sim.reshape(B, N)}
