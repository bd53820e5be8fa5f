"""Graph loss (paper §4.4): graph consistency of the edges + accuracy of the absolute poses.

::

    L = α  · mean_(i,j) ρ(d_R(ω_ij, ω_i⁻¹ω_j)) + α′ · mean_(i,j) ρ′(|t_ij − R_iᵀ(t_j − t_i)|)
      + β  · mean_i ρ(d_R(ω_i, ω̄_i))          + β′ · mean_i ρ′(|t_i − t̄_i|)

over real edges ``i ≠ j`` and real nodes. Our relative pose of ``j`` seen from ``i`` is
``T_i⁻¹T_j`` (:func:`transcamp.poses.relative_qt`); the paper's ``ω_j ω_i⁻¹`` is the same motion
written with world-to-camera rotations. Means (not sums) keep the scale independent of the window.

The edge target is chosen by ``edge_supervision``:
``consistency`` — the relative pose implied by the *predicted* absolute poses (paper eq. 1;
gradients reach both the edge and the node outputs); ``gt`` — the ground-truth relative pose;
``both`` — the average of the two.
"""

from __future__ import annotations

import math
from typing import Dict, List, Tuple

import torch
from torch import nn

from .poses import relative_qt, rotation_distance

ROBUST = ("huber", "l1", "l2")
ROT_DISTANCES = ("geodesic", "chordal", "quat")
EDGE_SUPERVISION = ("consistency", "gt", "both")
TERMS = ("rel_rot", "rel_trans", "abs_rot", "abs_trans")


def robust(x: torch.Tensor, kind: str = "huber", delta: float = 1.0) -> torch.Tensor:
    """ρ of a non-negative distance: ``huber`` ``x²/2δ`` below δ, ``x − δ/2`` above (continuous
    slope, unit asymptotic slope); ``l1`` ``x``; ``l2`` ``x²/2``."""
    if kind == "huber":
        return torch.where(x < delta, 0.5 * x * x / delta, x - 0.5 * delta)
    if kind == "l1":
        return x
    if kind == "l2":
        return 0.5 * x * x
    raise ValueError(f"unknown robust cost {kind!r}: use one of {ROBUST}")


def _trans_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Euclidean distance with a tiny epsilon so that its gradient is finite at zero."""
    return torch.sqrt(((a - b) ** 2).sum(-1) + 1e-12) - 1e-6


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp_min(1.0)


class GraphLoss(nn.Module):
    """``GraphLoss(...)(out, batch) -> (total, {"rel_rot", "rel_trans", "abs_rot", "abs_trans"})``.

    ``out``: the model outputs ``q [B,N,4]``, ``t [B,N,3]``, ``edge_q [B,N,N,4]``, ``edge_t
    [B,N,N,3]``, and ``start_t [B,N,3]`` of a model with learned ray weights (its start alone, whose
    translation term is added to ``abs_trans``); ``batch``: ``q_gt``, ``t_gt``, ``node_mask`` and
    ``edge_mask``. The terms are the unweighted means; ``total`` applies α, α′, β, β′.
    """

    def __init__(self, alpha: float = 1.0, alpha_t: float = 1.0, beta: float = 1.0, beta_t: float = 1.0,
                 rho: str = "huber", rot_distance: str = "geodesic", edge_supervision: str = "consistency",
                 huber_delta: float = 1.0):
        super().__init__()
        if rho not in ROBUST:
            raise ValueError(f"unknown robust cost {rho!r}: use one of {ROBUST}")
        if rot_distance not in ROT_DISTANCES:
            raise ValueError(f"unknown rotation distance {rot_distance!r}: use one of {ROT_DISTANCES}")
        if edge_supervision not in EDGE_SUPERVISION:
            raise ValueError(f"unknown edge supervision {edge_supervision!r}: use one of {EDGE_SUPERVISION}")
        self.alpha, self.alpha_t, self.beta, self.beta_t = alpha, alpha_t, beta, beta_t
        self.rho = rho
        self.rot_distance = rot_distance
        self.edge_supervision = edge_supervision
        self.huber_delta = huber_delta

    def _rho(self, x: torch.Tensor) -> torch.Tensor:
        return robust(x, self.rho, self.huber_delta)

    def _edge_terms(self, eq, et, tq, tt, mask) -> Tuple[torch.Tensor, torch.Tensor]:
        r = _masked_mean(self._rho(rotation_distance(eq, tq, self.rot_distance)), mask)
        t = _masked_mean(self._rho(_trans_distance(et, tt)), mask)
        return r, t

    def forward(self, out: Dict[str, torch.Tensor], batch: Dict[str, torch.Tensor]):
        q, t = out["q"], out["t"]
        node_mask = batch["node_mask"]
        N = q.shape[1]
        eye = torch.eye(N, dtype=torch.bool, device=q.device)
        edges = batch["edge_mask"] & ~eye & node_mask.unsqueeze(2) & node_mask.unsqueeze(1)
        q_gt = batch["q_gt"].to(q.dtype)
        t_gt = batch["t_gt"].to(t.dtype)

        abs_rot = _masked_mean(self._rho(rotation_distance(q, q_gt, self.rot_distance)), node_mask)
        abs_trans = _masked_mean(self._rho(_trans_distance(t, t_gt)), node_mask)
        if "start_t" in out:  # learned ray weights: their meeting point alone is supervised too
            abs_trans = abs_trans + _masked_mean(self._rho(_trans_distance(out["start_t"], t_gt)), node_mask)

        eq, et = out["edge_q"], out["edge_t"]
        parts: List[Tuple[torch.Tensor, torch.Tensor]] = []
        if self.edge_supervision in ("consistency", "both"):
            iq, it = relative_qt(q[:, :, None], t[:, :, None], q[:, None, :], t[:, None, :])
            parts.append(self._edge_terms(eq, et, iq, it, edges))
        if self.edge_supervision in ("gt", "both"):
            gq, gt = relative_qt(q_gt[:, :, None], t_gt[:, :, None], q_gt[:, None, :], t_gt[:, None, :])
            parts.append(self._edge_terms(eq, et, gq, gt, edges))
        rel_rot = sum(p[0] for p in parts) / len(parts)
        rel_trans = sum(p[1] for p in parts) / len(parts)

        terms = {"rel_rot": rel_rot, "rel_trans": rel_trans, "abs_rot": abs_rot, "abs_trans": abs_trans}
        total = (self.alpha * rel_rot + self.alpha_t * rel_trans
                 + self.beta * abs_rot + self.beta_t * abs_trans)
        return total, terms


def nonfinite_terms(total: torch.Tensor, terms: Dict[str, torch.Tensor]) -> List[str]:
    """Names of the loss parts that are NaN or infinite (``"total"`` included); empty when fine."""
    bad = [name for name, v in terms.items() if not math.isfinite(float(v.detach()))]
    if not math.isfinite(float(total.detach())):
        bad.append("total")
    return bad


def describe_terms(total: torch.Tensor, terms: Dict[str, torch.Tensor], names: List[str]) -> str:
    """``name=value, ...`` of the named loss parts (``"total"`` is the total), for error messages."""
    return ", ".join(f"{k}={float(terms[k].detach()) if k in terms else float(total.detach())}" for k in names)
