"""The parts of a run's data: for each dataset of the config, its frames, translation normaliser,
cached backbone embeddings and view-graph cache (:class:`Part`, :func:`load_parts`).

Training, validation, evaluation and the benchmarks read a dataset through here, so they share
one cache folder per dataset (``io.dataset_cache_dir``) and the same embeddings and graphs.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from transcamp.config import data_sections, fine_tunes
from transcamp.datasets import load_section
from transcamp.embeddings import augment_crop, embed
from transcamp.errors import TransCampError
from transcamp.graph.prepare import prepare_graph_cache
from transcamp.preprocess import FrameImages, PoseNormalizer


def image_source(cfg: dict) -> FrameImages | None:
    """The image loader of a fine-tuned backbone (``preprocess.FrameImages``), None when frozen."""
    if not fine_tunes(cfg):
        return None
    bb = cfg["backbone"]
    return FrameImages(bb["name"], int(bb["short_side"]), seed=int(cfg["train"]["seed"]), crop=augment_crop(bb))


def dataset_label(section: dict) -> str:
    """``format:root-name[/scene]``: how logs and checkpoints name one dataset of a run."""
    scene = f"/{section['scene']}" if section["scene"] else ""
    return f"{section['format']}:{Path(str(section['root'])).name}{scene}"


@dataclass
class Part:
    """One dataset (scene) of a run: frames, normaliser, cached features and view graphs.

    With a fine-tuned backbone ``images`` loads the frames' images (shared by all parts, so
    that a batch has one image size) and ``train_feats`` holds only the plain features (for
    unordered windows and retrieval); ``copies`` is the number of versions of each frame
    (1 + augmented copies) either way.
    """

    label: str
    units: str
    train: list
    test: list
    normalizer: Any
    train_feats: Any            # [1+copies, M, C]
    test_feats: Any = None      # [M_test, C]
    graph: Any = None           # GraphCache of train and test frames (None: no graph needed)
    neighbours: Any = None      # neighbour windows of the training frames (unordered sets)
    copies: int = 1             # versions of each training frame: plain + augmented copies
    images: Any = None          # FrameImages when the backbone trains (fine-tuning)
    validation: bool = False    # ``test`` holds out training frames (data.holdout_every), not the test split
    anchors: Any = None         # [M, K] anchor candidates of each training frame (model.anchor; anchors.py)
    anchor_geometry: Any = None  # [M, K, 8] their two-view geometry (model.anchor_geometry)
    anchor_draws: int = 1       # candidates drawn per node and step (model.anchor_triangulate: that many)



def load_parts(cfg: dict, cache_root: Path, device, progress: bool = True, need_graph: bool = True) -> list[Part]:
    """Every dataset of ``cfg['data']``: frames, normaliser, embeddings and graph caches."""
    parts = []
    bb = cfg["backbone"]
    images = image_source(cfg)
    copies = int(bb["augment_copies"])
    for d in data_sections(cfg):
        ds = load_section(d)
        train = ds.split("train")
        try:
            test = ds.split("test")
        except TransCampError:
            test = []
        normalizer = PoseNormalizer.fit(train)
        train_feats = embed(train, cache_root, bb, device, 0 if images else copies, int(cfg["train"]["seed"]),
                            progress)
        test_feats = embed(test, cache_root, bb, device, progress=progress)[0] if test else None
        graph = None
        if need_graph:
            graph = prepare_graph_cache(train, cache_root, cfg["graph"], progress)
            if test:  # (in the same folder: the training cache answers for the test frames too, in validation)
                prepare_graph_cache(test, cache_root, cfg["graph"], progress)
                graph.add_frames(test)
        parts.append(Part(dataset_label(d), ds.units, train, test, normalizer, train_feats, test_feats, graph,
                          copies=1 + copies, images=images, validation=ds.validation))
    return parts
