"""``torch``, imported on first use.

``import torch`` costs 2-4 CPU-seconds on a small machine, a fifth of the CPU time of a
``transcamp localize`` of 51 KITTI frames. The modules that localize runs when it predicts from the run's ONNX
export (poses, the view graph, batches, embeddings, prediction; docs/usage.md, "Localize without
torch") name torch at module level through :data:`torch`, which imports it when one of its
attributes is first read (``isinstance(x, torch.Tensor)`` included; :func:`loaded` tells first
whether torch is there at all). Modules that define ``nn.Module`` classes import torch itself.
"""

from __future__ import annotations

import importlib
import sys
import types


class _LazyModule(types.ModuleType):
    """A module's attributes, the module imported when the first one is read. A module object
    itself, so that TorchScript resolves ``torch.X`` in the functions it compiles through it."""

    def __getattr__(self, attr: str):
        value = getattr(importlib.import_module(self.__name__), attr)
        setattr(self, attr, value)  # read directly from now on (about 3 us a read through import_module)
        return value


torch = _LazyModule("torch")


def loaded() -> bool:
    """Whether this process has imported torch (by any route)."""
    return "torch" in sys.modules
