"""TransCamP and its ablation variants: batch dict in, poses per node and per edge out.

Pipeline (``variant="transcamp"``)::

    x_i = backbone(I_i)  or  batch["features"]                 image feature (the information part)
    p_i = (1,0,0,0, 0,0,0)                                       pose part (the learning part)
    z_i = W_in [x_i ⊕ p_i]                                       node embedding
          (``anchor="retrieval"``: p_i = pose of the nearest training frame a_i, and
           z_i = W_in [x_i ⊕ (x_i - x_a) ⊕ p_i]; see transcamp/anchors.py)
    e_ij = W_e [rel_init_ij ⊕ m_ij]                              edge embedding
    z   = MPNN^L(z, A)            (paper eq. 3)                  skipped by ``no-mpnn``
    z, e, att = GraphTransformer^L(z, e, A)   (eqs. 4-7)         skipped by ``temporal``
    z   = TemporalEncoder^L(z, order)                            skipped by ``graph``
    (ω_i, t_i) = AbsHead(z_i, p_i);  (ω_ij, t_ij) = RelHead(e_ij | z_i, z_j, rel_init_ij)
          (anchored, ``correction_gate="learned"``: p_i ⊕ g_i·Δ_i, g_i = Gate(z_i, start quality))
          (triangulated, ``anchor_ray_weights="learned"``: p_i's centre where the anchors' rays meet with
           weights w_ik = RayWeights(z_i, ray_ik): the graph decides which rays to trust)

``posenet`` regresses each image alone (MLP on ``x_i``); its edge outputs are the relative poses
implied by its absolute predictions and its attention the identity.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Dict, List, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from ..config import check_correction, uses_anchors
from ..config_keys import DEFAULTS, FREEZE_MODES, MODEL_CHECKS, NETWORK_VARIANTS, check_model_value
from ..errors import TransCampError
from ..poses import intersect_rays_tensor, quat_multiply_tensor
from .backbones import OUT_DIMS, build_backbone
from .graph_transformer import GraphTransformerLayer
from .heads import AbsolutePoseHead, CorrectionGate, RelativePoseHead, unit_canonical
from .mpnn import CorrespondenceEncoder, MPNNLayer
from .rays import RayWeights, ray_inputs, weighted_meeting
from .temporal import TemporalEncoder

VARIANTS = NETWORK_VARIANTS


_M = DEFAULTS["model"]
_B = DEFAULTS["backbone"]


@dataclass
class ModelConfig:
    """Model hyper-parameters (saved in checkpoints with :meth:`to_dict`): the config's model section,
    whose defaults and per-key checks live in ``config_keys.DEFAULTS["model"]`` and ``config_keys.MODEL_CHECKS``,
    and the backbone, from the backbone section (``feature_dim`` 0: the backbone's pooled size)."""

    variant: str = _M["variant"]
    backbone: str = _B["name"]             # or resnet18/34/50, or "none" (features only)
    backbone_weights: str = _B["weights"]  # "imagenet" | "random" | path
    freeze: str = _B["freeze"]             # "all" | "partial" | "none"
    train_bn: bool = _B["train_bn"]        # fine-tuning: BatchNorm statistics update (default: ImageNet's kept)
    feature_dim: int = 0                   # required with backbone "none": the size of the precomputed features
    hidden_dim: int = _M["hidden_dim"]
    heads: int = _M["heads"]
    mpnn_layers: int = _M["mpnn_layers"]
    graph_layers: int = _M["graph_layers"]
    temporal_layers: int = _M["temporal_layers"]
    attention_scope: str = _M["attention_scope"]
    use_corr: bool = _M["use_corr"]
    use_fmap: bool = _M["use_fmap"]
    norm: str = _M["norm"]
    ffn_mult: int = _M["ffn_mult"]
    dropout: float = _M["dropout"]
    edge_head: str = _M["edge_head"]
    input_norm: str = _M["input_norm"]
    anchor: str = _M["anchor"]
    anchor_votes: int = _M["anchor_votes"]
    anchor_frame: str = _M["anchor_frame"]
    anchor_geometry: bool = _M["anchor_geometry"]
    anchor_triangulate: int = _M["anchor_triangulate"]
    anchor_ray_sigma_deg: float = _M["anchor_ray_sigma_deg"]
    anchor_ray_weights: str = _M["anchor_ray_weights"]
    anchor_translation: str = _M["anchor_translation"]
    correction_scale: float = _M["correction_scale"]
    correction_threshold: float = _M["correction_threshold"]
    correction_gate: str = _M["correction_gate"]

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name in MODEL_CHECKS:
                check_model_value(f.name, getattr(self, f.name))
        if self.variant not in VARIANTS:
            raise TransCampError(f"unknown model variant {self.variant!r}: "
                                 f"choose one of {', '.join(VARIANTS)}")
        for key in ("backbone", "backbone_weights"):
            if not isinstance(getattr(self, key), str):
                raise TransCampError(f"model.{key}: expected a string, got {getattr(self, key)!r}")
        if self.freeze not in FREEZE_MODES:
            raise TransCampError(f"backbone.freeze must be one of {', '.join(FREEZE_MODES)}, got {self.freeze!r}")
        if not isinstance(self.train_bn, bool):
            raise TransCampError(f"backbone.train_bn must be true or false, got {self.train_bn!r}")
        if not isinstance(self.feature_dim, int) or isinstance(self.feature_dim, bool) or self.feature_dim < 0:
            raise TransCampError(f"model.feature_dim: expected an integer >= 0, got {self.feature_dim!r}")
        if uses_anchors(self.anchor, self.variant) and self.backbone != "none":
            raise TransCampError("model.anchor needs cached features (backbone.freeze: all): the anchor bank "
                                 "holds the training frames' cached descriptors; set model.anchor=none")
        if self.anchor_geometry and self.anchor == "none":
            raise TransCampError("model.anchor_geometry needs model.anchor: retrieval")
        check_correction(self.correction_scale, self.correction_threshold, "model.correction_scale",
                         "model.correction_threshold", regressed=self.anchor_translation == "regressed")
        if self.correction_gate != "none" and self.anchor == "none":
            raise TransCampError("model.correction_gate needs model.anchor: retrieval (it gates the correction of "
                                 "the anchors' start); set model.correction_gate=none")
        if self.anchor_ray_weights == "learned" and (not self.anchor_triangulate
                                                     or self.anchor_translation != "start"):
            raise TransCampError("model.anchor_ray_weights: learned weighs the rays of a triangulated start: it needs "
                                 "model.anchor_triangulate >= 2 and model.anchor_translation: start")
        if self.anchor_triangulate and not self.anchor_geometry:
            raise TransCampError("model.anchor_triangulate needs model.anchor_geometry: true (the rays are the "
                                 "two-view directions from the anchors)")
        if self.hidden_dim % self.heads:
            raise TransCampError(f"hidden_dim {self.hidden_dim} must be divisible by heads {self.heads}")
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

    ``cfg.anchor="retrieval"``: the model holds an anchor bank (:meth:`set_anchors`: training
    features and poses, saved with the weights) and starts each node's pose part at the pose of
    its anchor: ``batch["anchor_index"] [B,N]`` in training, else the nearest bank entry.
    ``anchor_index [B,N,k]`` ranks k anchors per node: in evaluation the first ``anchor_votes``
    each give one pass and the passes are averaged; in training only the first is the anchor.
    ``cfg.anchor_triangulate``: the centre starts where the rays from the first
    ``anchor_triangulate`` anchors meet (their two-view directions; :meth:`_triangulated`).
    ``cfg.anchor_translation="regressed"``: only the rotation starts at the anchor's; the centre
    is regressed as a plain model regresses it, the anchor's centre one of its inputs (where the
    rays are nearly parallel, as along a road, the meeting point is ill-posed).
    ``cfg.correction_gate="learned"``: each node also predicts ``gate [B,N]`` in [0, 1], the share
    of its correction it takes, in training too (:meth:`_start_quality` lists the gate's inputs).
    ``cfg.anchor_ray_weights="learned"``: the triangulated centre is solved again after the graph
    layers, each anchor's ray weighted by :class:`~transcamp.model.rays.RayWeights` from the node's
    final features and the ray's own inputs (:func:`~transcamp.model.rays.ray_inputs`); in training
    the output also holds that centre alone, ``start_t [B,N,3]``, which the loss supervises beside
    ``t`` (prediction at ``correction_scale 0`` is that start).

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
        self.anchored = uses_anchors(cfg.anchor, cfg.variant)
        self.anchor_votes = int(cfg.anchor_votes)
        self.camera_correction = self.anchored and cfg.anchor_frame == "camera"
        self.correction_scale = float(cfg.correction_scale) if self.anchored else 1.0
        self.correction_threshold = float(cfg.correction_threshold) if self.anchored else 0.0
        self.regressed_translation = self.anchored and cfg.anchor_translation == "regressed"
        self.anchor_geometry = self.anchored and cfg.anchor_geometry
        self.anchor_triangulate = int(cfg.anchor_triangulate) if self.anchor_geometry else 0
        self.ray_sigma = math.radians(float(cfg.anchor_ray_sigma_deg))
        anchor_in = ((cfg.input_dim if self.anchored else 0) + (4 if self.anchor_geometry else 0)
                     + (2 if self.anchor_triangulate else 0))
        self.node_in = None if posenet else nn.Linear(cfg.input_dim + anchor_in + 7, D)
        if self.anchored:
            self.register_buffer("anchor_feat", torch.zeros(0, cfg.input_dim))
            self.register_buffer("anchor_pose", torch.zeros(0, 7))
        else:  # plain attributes (not saved): TorchScript compiles the anchor code path either way
            self.anchor_feat = torch.zeros(0, cfg.input_dim)
            self.anchor_pose = torch.zeros(0, 7)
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
        self.gated = self.anchored and cfg.correction_gate == "learned"
        quality_dim = 2 + (1 if self.anchor_geometry else 0) + (4 if self.anchor_triangulate else 0)
        self.gate_head = CorrectionGate(D, quality_dim) if self.gated else None
        self.ray_weighted = self.anchor_triangulate > 0 and cfg.anchor_ray_weights == "learned"
        self.ray_head = RayWeights(D) if self.ray_weighted else None

    # ------------------------------------------------------------------ anchors
    def set_anchors(self, features: torch.Tensor, q: torch.Tensor, t: torch.Tensor) -> None:
        """The anchor bank: training ``features [M,C]``, quaternions ``q [M,4]`` and normalised ``t [M,3]``."""
        features, q, t = (torch.as_tensor(a, dtype=torch.float32) for a in (features, q, t))
        if not self.anchored:
            raise TransCampError("set_anchors: this model was built without model.anchor")
        if features.dim() != 2 or features.shape[1] != self.cfg.input_dim or q.shape != (features.shape[0], 4) \
                or t.shape != (features.shape[0], 3) or features.shape[0] == 0:
            raise TransCampError(f"set_anchors: expected features [M,{self.cfg.input_dim}], q [M,4], t [M,3] with "
                                 f"M >= 1, got {tuple(features.shape)}, {tuple(q.shape)}, {tuple(t.shape)}")
        if not (torch.isfinite(features).all() and torch.isfinite(q).all() and torch.isfinite(t).all()):
            raise TransCampError("set_anchors: the anchor bank has NaN or infinite values")
        device = self.anchor_feat.device
        self.anchor_feat = features.to(device)
        self.anchor_pose = torch.cat((unit_canonical(q), t), -1).to(device)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # the bank's size is the run's number of training frames: take it from the weights
        if self.anchored:
            for name in ("anchor_feat", "anchor_pose"):
                saved = state_dict.get(prefix + name)
                if isinstance(saved, torch.Tensor):
                    setattr(self, name, torch.zeros_like(saved, device=getattr(self, name).device))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def anchors_per_node(self) -> int:
        """How many anchors a node ranks at prediction: ``anchor_votes``, or ``anchor_triangulate`` when more."""
        return max(self.anchor_votes, self.anchor_triangulate)

    def nearest_anchors(self, x: torch.Tensor, k: int = 1) -> torch.Tensor:
        """``features [...,C] -> [...,k]`` indices of the most similar bank entries, best first
        (cosine, as the retrieval baseline; ``k`` is clipped to the bank's size)."""
        bank = self.anchor_feat
        if bank.shape[0] == 0:
            raise TransCampError("this anchored model has an empty anchor bank: set_anchors() first")
        sim = F.normalize(x, dim=-1) @ F.normalize(bank, dim=-1).T
        return sim.topk(min(k, bank.shape[0]), dim=-1).indices

    def _triangulated(self, idx: torch.Tensor, geom: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """``(centre [B,N,3], inputs [B,N,2])`` from anchors ``idx [B,N,k]`` and their geometry.

        Each anchor with a verified two-view pose casts a ray from its centre along its direction to
        the node, turned into the world by its rotation; the rays' least-squares meeting point
        (:func:`~transcamp.poses.intersect_rays_tensor`; robust to wrong rays with
        ``anchor_ray_sigma_deg``) is the node's starting centre where it is well posed (else each
        pass keeps its anchor's centre). ``inputs``: whether it was, and the
        square root of the rays' spread (about the sine of the angle between them).
        """
        origins, rays, valid = self._rays(idx, geom)
        return self._meeting(origins, rays, valid, geom.dtype)

    def _meeting(self, origins: torch.Tensor, rays: torch.Tensor, valid: torch.Tensor,
                 dtype: torch.dtype) -> Tuple[torch.Tensor, torch.Tensor]:
        """:meth:`_triangulated` of the rays :meth:`_rays` gave."""
        # in float64: the reweighted solve amplifies float32 rounding (an export would not match)
        point, spread, ok = intersect_rays_tensor(origins, rays, valid, self.ray_sigma)
        return point.to(dtype), torch.stack((ok.to(dtype), spread.clamp_min(0.0).sqrt().to(dtype)), -1)

    def _rays(self, idx: torch.Tensor, geom: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(origins, directions [B,N,k,3], valid [B,N,k])`` in float64 of anchors ``idx [B,N,k]``: each
        anchor's centre and its two-view direction to the node in the world; valid where the pair has a
        verified two-view pose."""
        pose = self.anchor_pose[idx].to(geom.dtype)
        direction = geom[..., 4:7]
        valid = (geom[..., 7] > 0) & ((direction * direction).sum(-1) > 0.25)
        rays = _quat_rotate(pose[..., :4], direction)
        return pose[..., 4:].double(), rays.double(), valid.double()

    def _agreement(self, idx: torch.Tensor) -> torch.Tensor:
        """``[B,N,2]``: how far the anchors ``idx [B,N,k]`` disagree, the RMS distance of their centres
        from their mean and the mean ``1 - (q_k·q_1)²`` of their rotations against the first's."""
        pose = self.anchor_pose[idx]
        centres = pose[..., 4:]
        spread = (centres - centres.mean(-2, keepdim=True)).pow(2).sum(-1).mean(-1).sqrt()
        turn = (1.0 - (pose[..., :4] * pose[..., :1, :4]).sum(-1).pow(2)).clamp_min(0.0).mean(-1)
        return torch.stack((spread, turn), -1)

    def _start_quality(self, adj: torch.Tensor, pair_mask: torch.Tensor, node_mask: torch.Tensor,
                       anchor_geom: Optional[torch.Tensor], centre: Optional[Tuple[torch.Tensor, torch.Tensor]],
                       agreement: Optional[torch.Tensor]) -> torch.Tensor:
        """The gate's inputs on how good a node's start is ``[B,N,Q]``: the mean ``m_ij`` of its edges
        and the share of the window's other nodes it has an edge with; with geometry, its anchor pair's
        score; with triangulation, whether the rays met and their spread, and the anchors' agreement
        (:meth:`_agreement`). Padded nodes get zeros."""
        N = adj.shape[1]
        off = pair_mask & ~torch.eye(N, dtype=torch.bool, device=adj.device).unsqueeze(0)
        degree = off.to(adj.dtype).sum(-1)
        others = (node_mask.to(adj.dtype).sum(-1, keepdim=True) - 1.0).clamp_min(1.0)
        parts = [((adj * off.to(adj.dtype)).sum(-1) / degree.clamp_min(1.0)).unsqueeze(-1),
                 (degree / others).unsqueeze(-1)]
        if anchor_geom is not None:
            parts.append(anchor_geom[..., 7:8].to(adj.dtype))
        if self.anchor_triangulate > 0:
            if centre is not None and agreement is not None:
                parts.append(centre[1].to(adj.dtype))
                parts.append(agreement.to(adj.dtype))
            else:
                parts.append(torch.zeros(adj.shape[0], N, 4, dtype=adj.dtype, device=adj.device))
        return torch.cat(parts, -1) * node_mask.unsqueeze(-1).to(adj.dtype)

    def _anchor_inputs(self, idx: torch.Tensor, geom: Optional[torch.Tensor], x: torch.Tensor, keep: torch.Tensor,
                       node_mask: torch.Tensor, centre: Optional[Tuple[torch.Tensor, torch.Tensor]]
                       ) -> Tuple[torch.Tensor, torch.Tensor]:
        """(extra node inputs, pose parts) of anchors ``idx [B,N]`` (and their geometry ``[B,N,8]``).

        The extra inputs are ``x - x_a`` and, with geometry, the unit direction from the anchor to
        the node (in the frame the correction is regressed in) and the pair's score; the pose part
        is the anchor's pose, its rotation turned by the two-view relative rotation when there is
        one. ``centre`` (:meth:`_triangulated`) replaces the anchor's centre and adds its two
        inputs. Padded nodes get zeros and the identity.
        """
        xa = self.anchor_feat[idx]
        if self.input_l2:
            xa = F.normalize(xa, dim=-1) * math.sqrt(xa.shape[-1])
        pose = self.anchor_pose[idx].to(x.dtype)
        extra = [x - xa.to(x.dtype)]
        if geom is not None:
            qa, q_rel, direction = pose[..., :4], geom[..., :4].to(x.dtype), geom[..., 4:7].to(x.dtype)
            if self.camera_correction:  # the direction in the frame of the turned rotation
                direction = _quat_rotate(_quat_conj(q_rel), direction)
            else:
                direction = _quat_rotate(qa, direction)
            extra = extra + [direction, geom[..., 7:].to(x.dtype)]
            t = pose[..., 4:]
            if centre is not None:
                t = torch.where(centre[1][..., :1] > 0.5, centre[0].to(x.dtype), t)
                extra = extra + [centre[1].to(x.dtype)]
            pose = torch.cat((unit_canonical(quat_multiply_tensor(qa, q_rel)), t), -1)
        identity = _identity_pose(idx.shape[0], idx.shape[1], x)
        p = torch.where(node_mask.unsqueeze(-1), pose, identity)
        return torch.cat(extra, -1) * keep, p

    def _shrunk(self, d: torch.Tensor) -> torch.Tensor:
        """The head's correction ``d [B,N,7]`` as prediction applies it (training: as it is).

        ``correction_threshold τ`` soft-thresholds it by the size of its shift: ``d · max(0, 1 −
        τ/|d_t|)``, so a node whose start the network would move by less than τ keeps its start and
        a larger move is shortened by τ (the correction is sparse: most starts are good, a few are
        off); ``correction_scale s`` then multiplies it. Both are chosen on validation.
        """
        if self.training:
            return d
        gate = torch.full_like(d[..., :1], self.correction_scale)
        if self.regressed_translation:  # only the rotation is a correction; the centre is the regression itself
            return torch.cat((d[..., :4] * gate, d[..., 4:]), -1)
        if self.correction_threshold > 0.0:
            shift = torch.linalg.vector_norm(d[..., 4:], dim=-1, keepdim=True).clamp_min(1e-12)
            gate = gate * (1.0 - self.correction_threshold / shift).clamp_min(0.0)
        return d * gate

    def _camera_correction(self, d: torch.Tensor, p: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """``anchor_frame="camera"``: the correction's 7 values ``d`` are a rotation and a shift in the
        anchor's camera frame, ``R = R_a dR`` and ``t = t_a + R_a dt``: a step forward looks alike
        anywhere in the scene, so the correction need not depend on where the anchor is."""
        qa = p[..., :4]
        dq = unit_canonical(d[..., :4] + _identity_pose(d.shape[0], d.shape[1], d)[..., :4])
        return unit_canonical(quat_multiply_tensor(qa, dq)), p[..., 4:] + _quat_rotate(qa, d[..., 4:])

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
        if self.input_l2:  # the descriptor's direction only, as retrieval compares them
            x = F.normalize(x, dim=-1) * math.sqrt(x.shape[-1])
        if not self.anchored:
            return self._forward_once(batch, x, fmap, None, None)
        node_shape = batch["node_mask"].shape
        ranked = batch.get("anchor_index")
        geom = batch.get("anchor_geom")
        if ranked is None:
            if self.anchor_geometry:
                raise TransCampError("this model reads the two-view geometry of its anchors: pass anchor_index "
                                     "and anchor_geom (predict_frames(anchors=anchors.query_anchors(...)))")
            ranked = self.nearest_anchors(x, self.anchors_per_node())
        elif ranked.dim() == 2:  # one anchor per node
            ranked = ranked.unsqueeze(-1)
            geom = geom.unsqueeze(-2) if geom is not None else None
        if ranked.shape[:2] != node_shape or ranked.dim() != 3:
            raise TransCampError(f"batch anchor_index has shape {ranked.shape}, expected {node_shape} or "
                                 f"{node_shape} + (votes,)")
        if self.anchor_geometry and (geom is None or geom.shape[:3] != ranked.shape or geom.shape[3] != 8):
            raise TransCampError(f"batch anchor_geom must be anchor_index's shape {ranked.shape} + (8,)")
        centre: Optional[Tuple[torch.Tensor, torch.Tensor]] = None
        agreement: Optional[torch.Tensor] = None
        rays: Optional[Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]] = None
        if self.anchor_triangulate > 0 and geom is not None:
            if ranked.shape[-1] < self.anchor_triangulate:
                raise TransCampError(f"this model triangulates from {self.anchor_triangulate} anchors per node, "
                                     f"batch anchor_index has {ranked.shape[-1]}")
            n = self.anchor_triangulate
            origins, directions, valid = self._rays(ranked[..., :n], geom[..., :n, :])
            centre = self._meeting(origins, directions, valid, geom.dtype)
            agreement = self._agreement(ranked[..., :n])
            if self.ray_weighted:
                rays = (origins, directions, valid, ray_inputs(x, self.anchor_feat[ranked[..., :n]], geom[..., :n, 7],
                                                               origins, directions, valid, centre[0], self.ray_sigma))
        passes = 1 if self.training else min(self.anchor_votes, ranked.shape[-1])
        outs = [self._forward_once(batch, x, fmap, ranked[..., k], geom[..., k, :] if geom is not None else None,
                                   centre, agreement, rays) for k in range(passes)]
        return outs[0] if len(outs) == 1 else _average_outputs(outs)

    def _forward_once(self, batch: Dict[str, torch.Tensor], x: torch.Tensor, fmap: Optional[torch.Tensor],
                      anchor_index: Optional[torch.Tensor], anchor_geom: Optional[torch.Tensor],
                      centre: Optional[Tuple[torch.Tensor, torch.Tensor]] = None,
                      agreement: Optional[torch.Tensor] = None,
                      rays: Optional[Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]] = None
                      ) -> Dict[str, torch.Tensor]:
        node_mask = batch["node_mask"]
        B, N = x.shape[0], x.shape[1]
        keep = node_mask.unsqueeze(-1).to(x.dtype)
        extra: Optional[torch.Tensor] = None
        if anchor_index is not None:
            extra, p = self._anchor_inputs(anchor_index, anchor_geom if self.anchor_geometry else None, x, keep,
                                           node_mask, centre)
        else:
            p = _identity_pose(B, N, x)
        x = x * keep

        encoder = self.encoder
        if encoder is not None:
            q, t = self.abs_head(encoder(x), p)
            q = torch.where(node_mask.unsqueeze(-1), q, p[..., :4])
            t = t * keep
            qi, qj = q.unsqueeze(2).expand(-1, -1, N, -1), q.unsqueeze(1).expand(-1, N, -1, -1)
            ti, tj = t.unsqueeze(2).expand(-1, -1, N, -1), t.unsqueeze(1).expand(-1, N, -1, -1)
            qi_inv = _quat_conj(qi)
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
        h = node_in(torch.cat([x, p] if extra is None else [x, extra, p], -1)) * keep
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

        start_t: Optional[torch.Tensor] = None
        ray_head = self.ray_head
        if ray_head is not None and rays is not None and centre is not None:
            point, ok = weighted_meeting(ray_head(h, rays[3]), rays[0], rays[1], rays[2], self.ray_sigma)
            met = (centre[1][..., 0] > 0.5) & ok   # where the fixed start was the rays' meeting point too
            start_t = torch.where(met.unsqueeze(-1), point.to(p.dtype), p[..., 4:]) * keep
            p = torch.cat((p[..., :4], start_t), -1)
        d = self.abs_head.mlp(h)
        gate: Optional[torch.Tensor] = None
        gate_head = self.gate_head
        if gate_head is not None:
            quality = self._start_quality(adj, pair_mask, node_mask, anchor_geom if self.anchor_geometry else None,
                                          centre, agreement)
            gate = gate_head(h, quality) * keep
            if self.regressed_translation:  # the centre is the regression itself: only the rotation is gated
                d = torch.cat((d[..., :4] * gate, d[..., 4:]), -1)
            else:
                d = d * gate
        if self.anchored:
            d = self._shrunk(d)
        if self.camera_correction:
            q, t = self._camera_correction(d, p)
        else:
            q, t = self.abs_head.compose(p, d)
        if self.regressed_translation:
            t = d[..., 4:]
        q = torch.where(node_mask.unsqueeze(-1), q, p[..., :4])
        t = t * keep
        edge_q, edge_t = rel_head(h, e, rel_init)
        out = {"q": q, "t": t, "edge_q": edge_q, "edge_t": edge_t, "attention": attention}
        if gate is not None:
            out["gate"] = gate.squeeze(-1)
        if start_t is not None and self.training:
            out["start_t"] = start_t
        return out


def _average_outputs(outs: List[Dict[str, torch.Tensor]]) -> Dict[str, torch.Tensor]:
    """Mean of several forward passes: translations and attention averaged, quaternions averaged on
    the first pass's hemisphere and normalised (close rotations: the chordal mean)."""
    first = outs[0]
    avg: Dict[str, torch.Tensor] = {}
    for key in first.keys():
        ref = first[key]
        total = torch.zeros_like(ref)
        for out in outs:
            v = out[key]
            if key in ("q", "edge_q"):
                v = torch.where((v * ref).sum(-1, keepdim=True) < 0, -v, v)
            total = total + v
        avg[key] = unit_canonical(total) if key in ("q", "edge_q") else total / len(outs)
    return avg


def _quat_conj(q: torch.Tensor) -> torch.Tensor:
    """Conjugate (the inverse of a unit quaternion), scriptable (``poses.quat_inverse`` takes numpy too)."""
    return q * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=q.dtype, device=q.device)


def _quat_rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate ``v [...,3]`` by the unit quaternion ``q [...,4]``: ``v + 2w(u×v) + 2u×(u×v)``."""
    if q.dtype != v.dtype:  # (under autocast one side may be bfloat16; torch.cross needs one dtype)
        dtype = torch.promote_types(q.dtype, v.dtype)
        q, v = q.to(dtype), v.to(dtype)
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
