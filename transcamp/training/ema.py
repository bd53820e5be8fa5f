"""Exponential moving average of the weights (``train.ema``).

A few hundred training frames give noisy gradients, and the weights at the last step depend on
the last few batches: runs of different seeds end far apart. The average over the last few
hundred steps is a smoother estimate of the same minimum, and it is what validation, the
checkpoint's ``model`` and every later prediction use. The raw weights stay in the checkpoint
(``model_raw``) so that a resumed run continues exactly.
"""

from __future__ import annotations

from contextlib import contextmanager

import torch
from torch import nn


class WeightAverage:
    """EMA of a model's parameters and floating-point buffers.

    The decay ramps up as ``min(decay, (1 + n) / (10 + n))`` over the first updates, so the
    average does not remember the random initialisation.
    """

    def __init__(self, model: nn.Module, decay: float):
        if not 0.0 < float(decay) < 1.0:
            raise ValueError(f"EMA decay must be in (0, 1), got {decay}")
        self.decay = float(decay)
        self.updates = 0
        self.shadow = {k: v.detach().clone() for k, v in model.state_dict().items()}

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.updates += 1
        d = min(self.decay, (1.0 + self.updates) / (10.0 + self.updates))
        for k, v in model.state_dict().items():
            if v.dtype.is_floating_point:
                self.shadow[k].mul_(d).add_(v.detach(), alpha=1.0 - d)
            else:
                self.shadow[k].copy_(v)

    def load_state_dict(self, state: dict) -> None:
        self.updates = int(state["updates"])
        for k, v in state["shadow"].items():
            self.shadow[k].copy_(v)

    @contextmanager
    def applied(self, model: nn.Module):
        """The model with the averaged weights inside the block, its own weights afterwards."""
        raw = {k: v.detach().clone() for k, v in model.state_dict().items()}
        model.load_state_dict(self.shadow)
        try:
            yield model
        finally:
            model.load_state_dict(raw)
