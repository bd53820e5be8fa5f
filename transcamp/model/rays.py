"""Learned ray weights (``model.anchor_ray_weights: learned``): where a node's anchors' rays meet, the
graph decides how much each ray counts.

* :func:`ray_inputs` – what each ray says of itself, free of the scene's scale.
* :class:`RayWeights` – the head: the node's final features and a ray's inputs -> the ray's weight.
* :func:`weighted_meeting` – the rays' meeting point with those weights.
"""

from __future__ import annotations

import math
from typing import Tuple

import torch
import torch.nn.functional as F
from torch import nn

from ..poses import intersect_rays_tensor

RAY_INPUTS = 7  # the width of ray_inputs' last axis


def ray_inputs(x: torch.Tensor, anchor_feat: torch.Tensor, score: torch.Tensor, origins: torch.Tensor,
               rays: torch.Tensor, valid: torch.Tensor, point: torch.Tensor, sigma: float) -> torch.Tensor:
    """``[B,N,k,RAY_INPUTS]`` of the node features ``x [B,N,C]``, its anchors' features ``anchor_feat
    [B,N,k,C]``, their pairs' scores ``score [B,N,k]`` and rays (``origins``, ``rays [B,N,k,3]`` and
    ``valid [B,N,k]`` in float64) that meet at ``point [B,N,3]`` with fixed weights: valid, the score,
    ``log(1 + a/σ)`` of the ray's angle ``a`` to the point, the log of its distance to the point over the
    rays' mean, whether the point is in front, its rank among the anchors by similarity (training draws
    the anchors in random order, prediction takes them best first: the rank by similarity is the same in
    both), and the cosine similarity of the node's and the anchor's features. Zero where not valid."""
    eps = 1e-12
    u = rays / (rays * rays).sum(-1, keepdim=True).sqrt().clamp_min(eps)
    offset = point.double().unsqueeze(-2) - origins
    depth = (offset * u).sum(-1)
    dist = (offset * offset).sum(-1).sqrt()
    across = offset - depth.unsqueeze(-1) * u
    sine = (across * across).sum(-1).sqrt() / dist.clamp_min(eps)
    mean = (dist * valid).sum(-1, keepdim=True) / valid.sum(-1, keepdim=True).clamp_min(1.0)
    ratio = (dist.clamp_min(eps) / mean.clamp_min(eps)).log().clamp(-3.0, 3.0)
    scale = sigma if sigma > 0.0 else math.radians(1.0)
    sim = (F.normalize(x, dim=-1).unsqueeze(-2) * F.normalize(anchor_feat, dim=-1)).sum(-1)
    rank = torch.argsort(torch.argsort(-sim, dim=-1), dim=-1).double() / float(max(anchor_feat.shape[-2] - 1, 1))
    parts = [valid, score.double(), torch.log1p(sine / scale), ratio, (depth > 0).double(), rank, sim.double()]
    return (torch.stack(parts, -1) * valid.unsqueeze(-1)).to(x.dtype)


class RayWeights(nn.Module):
    """How much each anchor's ray counts where the rays meet: ``w = softplus(MLP([h_i ⊕ r_ik])) [B,N,k]``.

    ``h [B,N,D]`` the node's final features, ``rays [B,N,k,F]`` each ray's :func:`ray_inputs`. The last
    layer starts at zero with the bias of ``softplus(b) = 1``: every ray starts at weight 1, the fixed
    robust meeting point.
    """

    def __init__(self, dim: int, ray_dim: int = RAY_INPUTS):
        super().__init__()
        hidden = max(16, dim // 4)
        self.node = nn.Linear(dim, hidden)
        self.mlp = nn.Sequential(nn.Linear(hidden + ray_dim, hidden), nn.ReLU(), nn.Linear(hidden, 1))
        nn.init.zeros_(self.mlp[2].weight)
        nn.init.constant_(self.mlp[2].bias, math.log(math.e - 1.0))

    def forward(self, h: torch.Tensor, rays: torch.Tensor) -> torch.Tensor:
        node = torch.relu(self.node(h)).unsqueeze(-2).expand(-1, -1, rays.shape[-2], -1)
        return F.softplus(self.mlp(torch.cat((node, rays.to(h.dtype)), -1))).squeeze(-1)


def weighted_meeting(weights: torch.Tensor, origins: torch.Tensor, rays: torch.Tensor, valid: torch.Tensor,
                     sigma: float) -> Tuple[torch.Tensor, torch.Tensor]:
    """``(point [B,N,3], ok [B,N])`` where the rays meet with ``weights [B,N,k]`` (times ``valid``), rescaled to
    the valid rays' count: the weights are relative, and the count decides whether the rays met."""
    w = weights.double() * valid
    w = w * (valid.sum(-1, keepdim=True) / w.sum(-1, keepdim=True).clamp_min(1e-12))
    point, _, ok = intersect_rays_tensor(origins, rays, w, sigma)
    return point, ok
