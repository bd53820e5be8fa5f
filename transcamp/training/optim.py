"""Loss, optimiser and learning-rate schedule of a training config.

The paper trains with SGD and a learning rate annealed geometrically from 1e-3 to 1e-5
(:func:`geometric_lr_factor`); Adam and AdamW are offered too. A fine-tuned backbone gets its own
parameter group at ``lr * backbone.lr_scale``, and learned ray weights theirs at ``lr * optim.ray_lr_scale``.

Adam and AdamW use the fused kernel (one pass over all parameters) where torch has it: on the CPU
it updates the 84 tensors of the benchmark's network in 2.6 ms against 13 ms for the per-tensor
loop (``scripts/training_speed.py``).
"""

from __future__ import annotations

import functools

import torch

from transcamp.errors import TransCampError
from transcamp.loss import GraphLoss


def build_loss(loss_cfg: dict):
    try:
        return GraphLoss(**loss_cfg)
    except (ValueError, TypeError) as exc:
        raise TransCampError(f"config: loss section: {exc}") from exc


def param_groups(model, backbone_lr_scale: float = 1.0, ray_lr_scale: float = 1.0) -> list[dict]:
    """Trainable parameters; a fine-tuned backbone's in their own group at ``lr * backbone_lr_scale``, and
    learned ray weights' (``model.anchor_ray_weights``) at ``lr * ray_lr_scale``."""
    head, body = [], []
    for name, p in model.named_parameters():
        if p.requires_grad:
            (body if name.startswith("backbone.") else head).append(p)
    rays = [p for n, p in model.named_parameters() if p.requires_grad and n.startswith("ray_head.")]
    head = [p for p in head if all(p is not r for r in rays)]
    groups = [{"params": head, "lr_scale": 1.0}]
    if rays:
        groups.append({"params": rays, "lr_scale": float(ray_lr_scale)})
    if body:
        groups.append({"params": body, "lr_scale": float(backbone_lr_scale)})
    return groups


def build_optimizer(groups: list[dict], optim_cfg: dict):
    """The optimiser of :func:`param_groups`, each group at ``lr_start * lr_scale``."""

    name, lr, wd = optim_cfg["name"], float(optim_cfg["lr_start"]), float(optim_cfg["weight_decay"])
    params = [dict(g, lr=lr * float(g["lr_scale"])) for g in groups]
    if name == "sgd":
        return torch.optim.SGD(params, lr=lr, momentum=float(optim_cfg["momentum"]),
                               nesterov=bool(optim_cfg["nesterov"]), weight_decay=wd)
    cls = torch.optim.Adam if name == "adam" else torch.optim.AdamW
    try:
        return cls(params, lr=lr, weight_decay=wd, fused=True)
    except RuntimeError:  # (torch < 2.4 has no fused kernel on the CPU)
        return cls(params, lr=lr, weight_decay=wd)


def geometric_lr_factor(step: int, steps: int, lr_start: float, lr_end: float) -> float:
    """``lr(step) / lr_start``: geometric from ``lr_start`` (step 0) to ``lr_end`` (last step)."""
    if steps <= 1:
        return 1.0
    return (lr_end / lr_start) ** (min(step, steps - 1) / (steps - 1))


def build_scheduler(optimizer, cfg: dict):
    factor = functools.partial(geometric_lr_factor, steps=int(cfg["train"]["steps"]),
                               lr_start=float(cfg["optim"]["lr_start"]), lr_end=float(cfg["optim"]["lr_end"]))
    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)

