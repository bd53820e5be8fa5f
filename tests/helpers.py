"""Helpers shared by test modules (pytest puts this folder on sys.path)."""

from __future__ import annotations

from pathlib import Path


def tiny_overrides(root: Path, cache: Path, *extra: str, steps: int = 6) -> list[str]:
    """`--set` overrides for a very small model and graph on the synthetic test scene (seconds per run)."""
    return [f"data.root={root}", f"cache.dir={cache}", "graph.window=4", "graph.max_keypoints=128",
            "backbone.short_side=128", "graph.long_side=200", "model.hidden_dim=16", "model.heads=2",
            "model.mpnn_layers=1", "model.graph_layers=1", "model.temporal_layers=1", "train.batch=2",
            f"train.steps={steps}", "train.eval_every=1000", "train.checkpoint_every=1000", "train.log_every=1",
            "train.device=cpu", "backbone.augment_copies=0", *extra]


def assert_localize_matches_eval(run_dir: Path, scene: Path, tmp_path: Path) -> None:
    """`transcamp localize` on the synthetic scene's test sequence gives `transcamp eval`'s poses
    (same windows, graphs and features)."""
    import numpy as np

    from transcamp.evaluate import evaluate_run
    from transcamp.localize import localize
    from transcamp.posefile import read_poses

    ev = evaluate_run(run_dir, out_dir=tmp_path / "eval", device="cpu", graph_plot=False, progress=False)
    out = tmp_path / "loc.txt"
    localize(run_dir, scene, out, sequential=True, pattern="seq-03/*.color.png", device="cpu",
             intrinsics=scene / "intrinsics.txt", progress=False)
    table = read_poses(out)
    assert table.names == ev.names
    np.testing.assert_allclose(table.t, ev.t, atol=1e-4)
    np.testing.assert_allclose(table.q, ev.q, atol=1e-4)
