"""Helpers shared by test modules (pytest puts this folder on sys.path)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import torch

from transcamp.config import load_config
from transcamp.config_keys import ANCHORS_OFF
from transcamp.evaluate import evaluate_run
from transcamp.localize import localize
from transcamp.posefile import read_poses
from transcamp.training.loop import train

C = 24  # feature size of random_batch
D = 16  # node/edge feature size of layer_graph


def tiny_overrides(root: Path, cache: Path, *extra: str, steps: int = 6) -> list[str]:
    """`--set` overrides for a very small model and graph on the synthetic test scene (seconds per run)."""
    return [f"data.root={root}", f"cache.dir={cache}", "graph.window=4", "graph.max_keypoints=128",
            "backbone.short_side=128", "graph.long_side=200", "model.hidden_dim=16", "model.heads=2",
            "model.mpnn_layers=1", "model.graph_layers=1", "model.temporal_layers=1", "train.batch=2",
            f"train.steps={steps}", "train.eval_every=1000", "train.checkpoint_every=1000", "train.log_every=1",
            "train.device=cpu", "backbone.augment_copies=0", *ANCHORS_OFF, *extra]


def assert_localize_matches_eval(run_dir: Path, scene: Path, tmp_path: Path) -> None:
    """`transcamp localize` on the synthetic scene's test sequence gives `transcamp eval`'s poses
    (same windows, graphs and features)."""
    ev = evaluate_run(run_dir, out_dir=tmp_path / "eval", device="cpu", graph_plot=False, progress=False)
    out = tmp_path / "loc.txt"
    localize(run_dir, scene, out, sequential=True, pattern="seq-03/*.color.png", device="cpu",
             intrinsics=scene / "intrinsics.txt", progress=False)
    table = read_poses(out)
    assert table.names == ev.names
    np.testing.assert_allclose(table.t, ev.t, atol=1e-4)
    np.testing.assert_allclose(table.q, ev.q, atol=1e-4)


def copy_test_images(folder: Path, scene: Path, count: int) -> Path:
    """The first ``count`` images of the synthetic scene's test walk copied into ``folder`` (named
    without ``.color``): query images from outside the dataset, for `transcamp localize`."""
    for src in sorted((scene / "seq-03").glob("*.color.png"))[:count]:
        shutil.copy(src, folder / src.name.replace(".color", ""))
    return folder


def tiny_run(tmp_path_factory, scene: Path, variant: str = "transcamp", *extra: str, label: str | None = None) -> Path:
    """A few-step run on the synthetic test scene, trained once per session and variant (or ``label``,
    for a run with ``extra`` overrides)."""
    base = tmp_path_factory.getbasetemp() / "tiny-runs"
    run_dir = base / (label or variant)
    if not (run_dir / "checkpoint.pt").is_file():
        cfg = load_config("synth", tiny_overrides(scene, base / "cache", f"model.variant={variant}", *extra, steps=8))
        train(cfg, run_dir, progress=False)
    return run_dir



def random_batch(sizes=(5, 3), N=None, C=C, Kc=6, seed=0, components=None):
    """Padded batch of random windows; ``components`` (list of node groups) fixes the edges."""
    g = torch.Generator().manual_seed(seed)
    B = len(sizes)
    N = N or max(sizes)
    node_mask = torch.zeros(B, N, dtype=torch.bool)
    for b, n in enumerate(sizes):
        node_mask[b, :n] = True
    pair = node_mask[:, :, None] & node_mask[:, None, :]
    if components is None:
        s = torch.rand(B, N, N, generator=g)
        s = (s + s.transpose(1, 2)) / 2
        edge = s > 0.35
    else:
        edge = torch.zeros(B, N, N, dtype=torch.bool)
        for comp in components:
            for i in comp:
                for j in comp:
                    edge[:, i, j] = True
        s = torch.rand(B, N, N, generator=g)
        s = (s + s.transpose(1, 2)) / 2
    eye = torch.eye(N, dtype=torch.bool)
    edge = (edge | eye) & pair
    adj = torch.where(eye, torch.ones_like(s), 0.2 + 0.8 * s) * edge
    rel = torch.zeros(B, N, N, 7)
    rel[..., 0] = 1
    q = torch.nn.functional.normalize(torch.randn(B, N, 4, generator=g), dim=-1)
    q = q * torch.sign(q[..., :1])
    corr_mask = (torch.rand(B, N, N, Kc, generator=g) > 0.3) & edge[..., None] & ~eye[..., None]
    return {
        "features": torch.randn(B, N, C, generator=g) * node_mask[..., None],
        "node_mask": node_mask, "adj": adj, "edge_mask": edge, "rel_init": rel,
        "order": torch.arange(N).expand(B, N).clone(),
        "corr": (torch.rand(B, N, N, Kc, 4, generator=g) * 2 - 1) * corr_mask[..., None],
        "corr_mask": corr_mask,
        "q_gt": q, "t_gt": torch.randn(B, N, 3, generator=g),
    }



def layer_graph(N=5, B=1, edges=((0, 1), (1, 2), (3, 4)), real=None):
    """A window of ``N`` nodes (``real`` of them real) with the given edges: (h, e, adj, edge_mask, node_mask)."""
    torch.manual_seed(0)
    real = N if real is None else real
    node_mask = torch.zeros(B, N, dtype=torch.bool)
    node_mask[:, :real] = True
    em = torch.eye(N, dtype=torch.bool).expand(B, N, N).clone() & node_mask[:, None, :]
    for i, j in edges:
        em[:, i, j] = em[:, j, i] = True
    adj = torch.where(em, torch.full((B, N, N), 0.5), torch.zeros(B, N, N))
    adj = adj + torch.eye(N) * 0.5 * node_mask[:, None, :]
    return torch.randn(B, N, D), torch.randn(B, N, N, D), adj, em, node_mask


def view_page_data(page: Path) -> dict:
    """The data a `transcamp view` page's script reads (its JSON block)."""
    import json
    import re

    found = re.search(r'<script type="application/json" id="transcamp-data">(.*?)</script>',
                      page.read_text(encoding="utf-8"), re.S)
    return json.loads(found.group(1))
