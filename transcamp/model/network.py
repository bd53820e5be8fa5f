"""TransCamP and its ablation variants: batch dict in, poses per node and per edge out.

Pipeline (``variant="transcamp"``)::

    x_i = backbone(I_i)  or  batch["features"]                 image feature (the information part)
    p_i = (1,0,0,0, 0,0,0)                                       pose part (the learning part)
    z_i = W_in [x_i ⊕ p_i]                                       node embedding
    e_ij = W_e [rel_init_ij ⊕ m_ij]                              edge embedding
    z   = MPNN^L(z, A)            (paper eq. 3)                  skipped by ``no-mpnn``
    z, e, att = GraphTransformer^L(z, e, A)   (eqs. 4-7)         skipped by ``temporal``
    z   = TemporalEncoder^L(z, order)                            skipped by ``graph``
    (ω_i, t_i) = AbsHead(z_i, p_i);  (ω_ij, t_ij) = RelHead(e_ij | z_i, z_j, rel_init_ij)

``posenet`` regresses each image alone (MLP on ``x_i``); its edge outputs are the relative poses
implied by its absolute predictions and its attention the identity.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Dict, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from ..config import NETWORK_VARIANTS
from ..errors import TransCampError
from ..poses import quat_multiply_tensor
from .backbones import OUT_DIMS, build_backbone
from .graph_transformer import GraphTransformerLayer
from .heads import AbsolutePoseHead, RelativePoseHead, unit_canonical
from .mpnn import CorrespondenceEncoder, MPNNLayer
from .temporal import TemporalEncoder

VARIANTS = NETWORK_VARIANTS


@dataclass
class ModelConfig:
    """Model hyper-parameters (saved in checkpoints with :meth:`to_dict`)."""

    variant: str = "transcamp"
    backbone: str = "efficientnet_lite0"   # or resnet18/34/50, or "none" (features only)
    backbone_weights: str = "imagenet"     # "imagenet" | "random" | path
    freeze: str = "all"                    # "all" | "partial" | "none"
    train_bn: bool = False                 # fine-tuning: BatchNorm statistics update (default: ImageNet's kept)
    feature_dim: int = 0                   # 0: the backbone's pooled dim (required if backbone=none)
    hidden_dim: int = 256
    heads: int = 4
    mpnn_layers: int = 2
    graph_layers: int = 2
    temporal_layers: int = 2
    attention_scope: str = "edges"         # "edges" | "global"
    use_corr: bool = True                  # correspondence statistics in the MPNN messages
    use_fmap: bool = False                 # also sample backbone feature maps at keypoints (images)
    norm: str = "layer"                    # "layer" | "batch" (graph transformer)
    ffn_mult: int = 2
    dropout: float = 0.0                   # the paper trains without dropout
    edge_head: str = "edge"                # "edge" | "nodes" (forced "nodes" without graph layers)
    input_norm: str = "none"               # "none" | "l2": image features scaled to length sqrt(C) first

    def __post_init__(self) -> None:
        for f in fields(self):
            value, default = getattr(self, f.name), f.default
            kind = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}[type(default)]
            ok = isinstance(value, bool) if isinstance(default, bool) else (
                isinstance(value, type(default)) or (isinstance(default, float) and isinstance(value, int))
            ) and not isinstance(value, bool)
            if not ok:
                raise TransCampError(f"model.{f.name}: expected {kind}, got {value!r}")
        if self.variant not in VARIANTS:
            raise TransCampError(f"unknown model variant {self.variant!r}: "
                                 f"choose one of {', '.join(VARIANTS)}")
        if self.input_norm not in ("none", "l2"):
            raise TransCampError(f"unknown input_norm {self.input_norm!r}: use none or l2")
        if self.attention_scope not in ("edges", "global"):
            raise TransCampError(f"unknown attention scope {self.attention_scope!r}: use edges or global")
        if self.hidden_dim % self.heads or self.hidden_dim % 2:
            raise TransCampError(f"hidden_dim {self.hidden_dim} must be even and divisible by "
                                 f"heads {self.heads}")
        if self.backbone == "none" and self.feature_dim <= 0:
            raise TransCampError("backbone 'none' needs feature_dim > 0 (the size of the precomputed "
                                 "features)")
        if self.backbone not in OUT_DIMS and self.backbone != "none":
            raise TransCampError(f"unknown backbone {self.backbone!r}: "
                                 f"choose one of {', '.join(OUT_DIMS)} or none")

    @property
    def input_dim(self) -> int:
        return self.feature_dim if self.feature_dim > 0 else OUT_DIMS[self.backbone]

    def effective_layers(self) -> Dict[str, int]:
        """Layer counts after the variant switches (``no-mpnn`` -> 0 MPNN layers, ...)."""
        v = self.variant
        return {
            "mpnn": 0 if v in ("no-mpnn", "posenet") else self.mpnn_layers,
            "graph": 0 if v in ("temporal", "posenet") else self.graph_layers,
            "temporal": 0 if v in ("graph", "posenet") else self.temporal_layers,
        }

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise TransCampError(f"unknown model config keys: {', '.join(unknown)}")
        return cls(**d)


def _identity_pose(B: int, N: int, ref: torch.Tensor) -> torch.Tensor:
    p = torch.zeros(B, N, 7, dtype=ref.dtype, device=ref.device)
    p[..., 0] = 1.0
    return p


class TransCamP(nn.Module):
    """Graph-transformer camera relocaliser (and its variants, chosen by ``cfg.variant``).

    ``forward(batch) -> dict`` with the batch of docs/architecture.md (``features [B,N,C]`` or
    ``images [B,N,3,H,W]``, ``node_mask``, ``adj``, ``edge_mask``, ``rel_init``, ``order``,
    optional ``corr``/``corr_mask``) and outputs ``q [B,N,4]`` (unit, w >= 0), ``t [B,N,3]``,
    ``edge_q [B,N,N,4]``, ``edge_t [B,N,N,3]``, ``attention [B,N,N]``.
    Padded nodes never influence real ones; their outputs are identity poses.

    ``load_backbone_weights=False`` builds the backbone without loading ImageNet weights (for
    restoring a checkpoint, which carries them).
    """

    def __init__(self, cfg: Optional[ModelConfig] = None, load_backbone_weights: bool = True):
        super().__init__()
        cfg = cfg if cfg is not None else ModelConfig()
        self.cfg = cfg
        D = cfg.hidden_dim
        layers = cfg.effective_layers()
        self.is_posenet = cfg.variant == "posenet"
        self.input_l2 = cfg.input_norm == "l2"
        self.backbone = None
        if cfg.backbone != "none":
            if load_backbone_weights:
                self.backbone = build_backbone(cfg.backbone, cfg.backbone_weights, cfg.freeze, train_bn=cfg.train_bn)
            else:
                self.backbone = build_backbone(cfg.backbone, "random", cfg.freeze, warn_random=False,
                                               train_bn=cfg.train_bn)
        fmap_dim = self.backbone.fmap_dim if (self.backbone is not None and cfg.use_fmap) else 0
        self.use_corr = cfg.use_corr and layers["mpnn"] > 0
        self.corr_dim = D // 4 if self.use_corr else 0
        self.fmap_dim = fmap_dim

        posenet = self.is_posenet
        self.encoder = (nn.Sequential(nn.Linear(cfg.input_dim, D), nn.ReLU(), nn.Linear(D, D), nn.ReLU())
                        if posenet else None)
        self.node_in = None if posenet else nn.Linear(cfg.input_dim + 7, D)
        self.edge_in = None if posenet else nn.Linear(8, D)
        self.corr_enc = CorrespondenceEncoder(self.corr_dim, fmap_dim) if self.use_corr else None
        self.mpnn = nn.ModuleList([MPNNLayer(D, self.corr_dim, cfg.dropout) for _ in range(layers["mpnn"])])
        self.graph = nn.ModuleList([
            GraphTransformerLayer(D, cfg.heads, cfg.attention_scope, cfg.norm, cfg.ffn_mult, cfg.dropout)
            for _ in range(layers["graph"])
        ])
        self.temporal = (TemporalEncoder(D, cfg.heads, layers["temporal"], cfg.ffn_mult, cfg.dropout)
                         if layers["temporal"] > 0 else None)
        self.abs_head = AbsolutePoseHead(D)
        edge_mode = cfg.edge_head if layers["graph"] > 0 else "nodes"
        self.rel_head = None if self.is_posenet else RelativePoseHead(D, edge_mode)

    # ------------------------------------------------------------------ inputs
    def image_features(self, images: torch.Tensor,
                       node_mask: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, torch.Tensor]:
        """``images [B,N,3,H,W] -> (features [B,N,C], fmap [B,N,C',h,w])`` through the backbone.

        Only real nodes (``node_mask``) go through the backbone: padding costs nothing and never
        enters BatchNorm statistics; padded nodes get zero features.
        """
        backbone = self.backbone
        if backbone is None:
            raise RuntimeError("this model has no backbone (backbone: none): pass batch['features']")
        B, N = images.shape[0], images.shape[1]
        flat = images.flatten(0, 1)
        if node_mask is None:
            pooled, fmap = backbone(flat)
        else:
            real = node_mask.flatten().nonzero().flatten()
            p_real, f_real = backbone(flat[real])
            pooled = p_real.new_zeros((B * N,) + tuple(p_real.shape[1:])).index_copy(0, real, p_real)
            fmap = f_real.new_zeros((B * N,) + tuple(f_real.shape[1:])).index_copy(0, real, f_real)
        return pooled.reshape(B, N, -1), fmap.reshape(B, N, fmap.shape[1], fmap.shape[2], fmap.shape[3])

    def forward(self, batch: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        fmap: Optional[torch.Tensor] = None
        if "features" in batch:
            x = batch["features"]
        else:
            x, fmap = self.image_features(batch["images"], batch["node_mask"])
        node_mask = batch["node_mask"]
        B, N = x.shape[0], x.shape[1]
        if self.input_l2:  # the descriptor's direction only, as retrieval compares them
            x = F.normalize(x, dim=-1) * math.sqrt(x.shape[-1])
        keep = node_mask.unsqueeze(-1).to(x.dtype)
        x = x * keep
        p = _identity_pose(B, N, x)

        encoder = self.encoder
        if encoder is not None:
            q, t = self.abs_head(encoder(x), p)
            q = torch.where(node_mask.unsqueeze(-1), q, p[..., :4])
            t = t * keep
            qi, qj = q.unsqueeze(2).expand(-1, -1, N, -1), q.unsqueeze(1).expand(-1, N, -1, -1)
            ti, tj = t.unsqueeze(2).expand(-1, -1, N, -1), t.unsqueeze(1).expand(-1, N, -1, -1)
            qi_inv = qi * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=q.dtype, device=q.device)
            edge_q = unit_canonical(quat_multiply_tensor(qi_inv, qj))
            edge_t = _quat_rotate(qi_inv, tj - ti)
            eye = torch.eye(N, dtype=x.dtype, device=x.device).unsqueeze(0)
            pair = (node_mask.unsqueeze(2) & node_mask.unsqueeze(1)).to(x.dtype)
            return {"q": q, "t": t, "edge_q": edge_q, "edge_t": edge_t, "attention": eye * pair}

        adj = batch["adj"]
        edge_mask = batch["edge_mask"]
        pair_mask = edge_mask & node_mask.unsqueeze(2) & node_mask.unsqueeze(1)
        adj = adj * pair_mask.to(adj.dtype)
        rel_init = batch["rel_init"]
        node_in = self.node_in
        edge_in = self.edge_in
        rel_head = self.rel_head
        assert node_in is not None
        assert edge_in is not None
        assert rel_head is not None
        h = node_in(torch.cat((x, p), -1)) * keep
        e = edge_in(torch.cat((rel_init, adj.unsqueeze(-1)), -1)) * pair_mask.unsqueeze(-1).to(x.dtype)

        corr_feat: Optional[torch.Tensor] = None
        corr_enc = self.corr_enc
        if corr_enc is not None and "corr" in batch and "corr_mask" in batch:
            corr_mask = batch["corr_mask"] & pair_mask.unsqueeze(-1)
            corr_feat = corr_enc(batch["corr"], corr_mask, pair_mask, fmap)
        for layer in self.mpnn:
            h = layer(h, adj, edge_mask, node_mask, corr_feat)

        attention = adj
        for layer in self.graph:
            h, e, attention = layer(h, e, adj, edge_mask, node_mask)

        temporal = self.temporal
        if temporal is not None:
            h = temporal(h, batch["order"], node_mask)

        q, t = self.abs_head(h, p)
        q = torch.where(node_mask.unsqueeze(-1), q, p[..., :4])
        t = t * keep
        edge_q, edge_t = rel_head(h, e, rel_init)
        return {"q": q, "t": t, "edge_q": edge_q, "edge_t": edge_t, "attention": attention}


def _quat_rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate ``v [...,3]`` by the unit quaternion ``q [...,4]``: ``v + 2w(u×v) + 2u×(u×v)``."""
    w, u = q[..., :1], q[..., 1:]
    uv = torch.cross(u, v, dim=-1)
    return v + 2.0 * w * uv + 2.0 * torch.cross(u, uv, dim=-1)


def build_model(variant: str = "transcamp", cfg: Optional[ModelConfig] = None, load_backbone_weights: bool = True,
                **overrides) -> TransCamP:
    """``TransCamP`` of a variant: ``build_model("graph", hidden_dim=128)`` or ``build_model(v, cfg)``.

    ``load_backbone_weights=False`` skips reading pretrained backbone weights (a checkpoint
    restores them)."""
    base = cfg.to_dict() if cfg is not None else {}
    base.update(overrides)
    base["variant"] = variant
    return TransCamP(ModelConfig.from_dict(base), load_backbone_weights=load_backbone_weights)
