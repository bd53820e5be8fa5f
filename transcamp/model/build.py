"""Building a model from a run's config or from a checkpoint (no training code needed).

:func:`build_network` turns the ``model`` and ``backbone`` sections into a TransCamP variant;
:func:`model_from_checkpoint` rebuilds and loads whatever a checkpoint holds, the retrieval
baseline included, so that prediction, export and evaluation never import the trainer.
"""

from __future__ import annotations

import torch

from transcamp.config import trains_backbone
from transcamp.config_keys import check_model_value
from transcamp.errors import TransCampError
from transcamp.model.network import ModelConfig, build_model
from transcamp.model.retrieval import RetrievalLocalizer


def model_config(cfg: dict) -> dict:
    """The ``model`` section minus ``variant`` (the kwargs of ``model.build_model``); its keys are
    checked one by one (``config.check_model_value``: a backbone key there names the backbone section)."""
    mc = {k: v for k, v in cfg["model"].items() if k != "variant"}
    for key, value in mc.items():
        check_model_value(key, value)
    return mc


def check_model_section(cfg: dict) -> None:
    """Types and values of the ``model`` section, before any data is loaded (errors name the key)."""
    if cfg["model"]["variant"] == "retrieval":
        return
    try:
        ModelConfig.from_dict({**model_config(cfg), "variant": cfg["model"]["variant"], "backbone": "none",
                               "feature_dim": 1})
    except (TransCampError, TypeError) as exc:
        raise TransCampError(f"config: model section: {exc}") from exc


def build_network(variant: str, mc: dict, feature_dim: int, backbone: dict | None = None,
                  load_weights: bool = True):
    """A TransCamP variant: on precomputed features of size ``feature_dim`` when the backbone is
    frozen, with its own backbone (``backbone.freeze`` partial or none) when it is fine-tuned.

    ``load_weights=False`` does not read the backbone's pretrained weights (a checkpoint has them).
    """
    if backbone is not None and trains_backbone(backbone):
        kwargs = dict(backbone=backbone["name"], backbone_weights=str(backbone["weights"]),
                      freeze=backbone["freeze"], train_bn=bool(backbone.get("train_bn", False)),
                      load_backbone_weights=load_weights)
    else:
        kwargs = dict(backbone="none", feature_dim=int(feature_dim))
    try:
        return build_model(variant, **mc, **kwargs)
    except TransCampError as exc:
        raise TransCampError(f"config: model section: {exc}") from exc
    except TypeError as exc:
        raise TransCampError(f"config: model section: {exc}") from exc



def model_from_checkpoint(ckpt: dict, device: str | torch.device = "cpu"):
    """Rebuild the model stored in a checkpoint dict (weights loaded, eval mode)."""
    if ckpt["variant"] == "retrieval":
        return RetrievalLocalizer.from_state(ckpt["retrieval"]).to(device)
    backbone = (ckpt.get("config") or {}).get("backbone")
    model = build_network(ckpt["variant"], ckpt["model_config"], ckpt["feature_dim"], backbone, load_weights=False)
    model.load_state_dict(ckpt["model"])
    return model.to(device).eval()
