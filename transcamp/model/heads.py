"""Pose heads: absolute pose per node, relative pose per edge."""

from __future__ import annotations

from typing import Tuple

import torch
from torch import nn


def unit_canonical(q: torch.Tensor) -> torch.Tensor:
    """``q / |q|`` flipped to the hemisphere ``w >= 0`` (w-first quaternions ``[..., 4]``)."""
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True).clamp_min(1e-12)
    sign = torch.where(q[..., :1] < 0, -torch.ones_like(q[..., :1]), torch.ones_like(q[..., :1]))
    return q * sign


def _mlp(inp: int, dim: int, out: int) -> nn.Sequential:
    net = nn.Sequential(nn.Linear(inp, dim), nn.ReLU(), nn.Linear(dim, out))
    nn.init.normal_(net[2].weight, std=0.01)
    nn.init.zeros_(net[2].bias)
    return net


class AbsolutePoseHead(nn.Module):
    """Refines the node pose part: ``p_i' = p_i + MLP(h_i)``; ``ω_i = canon(p_i'[:4]/|p_i'[:4]|)``.

    ``h [B,N,D]``, ``p [B,N,7]`` (the learning part, identity/zero at input) ->
    ``(q [B,N,4] unit with w >= 0, t [B,N,3])``. :meth:`compose` adds a correction already
    computed (an anchored model shrinks ``MLP(h)`` first at prediction).
    """

    def __init__(self, dim: int):
        super().__init__()
        self.mlp = _mlp(dim, dim, 7)

    def forward(self, h: torch.Tensor, p: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        return self.compose(p, self.mlp(h))

    def compose(self, p: torch.Tensor, d: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        out = p + d
        return unit_canonical(out[..., :4]), out[..., 4:]


class RelativePoseHead(nn.Module):
    """Relative pose of each pair, refining the initial edge attribute ``p_ij`` (``rel_init``).

    ``mode="edge"``: ``p_ij' = p_ij + MLP(e_ij)`` (edge features of the graph transformer);
    ``mode="nodes"``: ``p_ij' = p_ij + MLP([h_i ⊕ h_j ⊕ e_ij])`` (when edges are not updated).
    ``h [B,N,D]``, ``e [B,N,N,D]``, ``p [B,N,N,7]`` -> ``(q [B,N,N,4] unit w >= 0, t [B,N,N,3])``.
    """

    def __init__(self, dim: int, mode: str = "edge"):
        super().__init__()
        if mode not in ("edge", "nodes"):
            raise ValueError(f"unknown relative head mode {mode!r}: use edge or nodes")
        self.from_nodes = mode == "nodes"
        self.mlp = _mlp(3 * dim if self.from_nodes else dim, dim, 7)

    def forward(self, h: torch.Tensor, e: torch.Tensor, p: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        if self.from_nodes:
            N = h.shape[1]
            x = torch.cat((h.unsqueeze(2).expand(-1, -1, N, -1), h.unsqueeze(1).expand(-1, N, -1, -1), e), -1)
        else:
            x = e
        out = p + self.mlp(x)
        return unit_canonical(out[..., :4]), out[..., 4:]


class CorrectionGate(nn.Module):
    """How far a node trusts its anchors' start: ``g = sigmoid(MLP([h_i ⊕ quality_i])) [B,N,1]`` in [0, 1].

    ``h [B,N,D]`` the node's final features, ``quality [B,N,Q]`` its start-quality inputs (the
    anchored network's :meth:`~transcamp.model.network.TransCamP._start_quality`). The last layer
    starts at zero, so every node starts at ``g = 0.5``: half the correction, trained from there.
    """

    def __init__(self, dim: int, quality_dim: int):
        super().__init__()
        hidden = max(8, dim // 4)
        self.mlp = nn.Sequential(nn.Linear(dim + quality_dim, hidden), nn.ReLU(), nn.Linear(hidden, 1))
        nn.init.zeros_(self.mlp[2].weight)
        nn.init.zeros_(self.mlp[2].bias)

    def forward(self, h: torch.Tensor, quality: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.mlp(torch.cat((h, quality.to(h.dtype)), -1)))

