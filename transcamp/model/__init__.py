"""The network: backbones, layers (MPNN, graph transformer, temporal), heads, variants.

The names below load their module (and torch) on first use, so that the torch-free modules of
this package (``runtime``, ``weights``: the backbone in ONNX Runtime) import without torch.
"""

import importlib

_HOMES = {"Backbone": "backbones", "build_backbone": "backbones", "VARIANTS": "network", "ModelConfig": "network",
          "TransCamP": "network", "build_model": "network", "RetrievalLocalizer": "retrieval"}
__all__ = list(_HOMES)


def __getattr__(name: str):
    if name not in _HOMES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_HOMES[name]}"), name)
