"""Per-frame confidence of a pose: whether to trust it, and how ``transcamp map`` chooses the rule.

A pose is ``ok`` (:func:`passes`) by the rule of the config's ``confidence`` section:

* refined (any refinement path but ``prior``): at least ``min_inliers`` PnP inliers at an inlier ratio
  (inliers / 2D-3D matches) of at least ``min_inlier_ratio``: wrong poses are accepted on few inliers at
  a low ratio, right ones have many at a high one;
* rejected by the refinement (path ``prior``, the network's pose kept): never;
* not refined (path ``network``): at least ``min_window_matches`` verified matches with its window.

:func:`calibrate` chooses the thresholds on validation frames, whose errors are known, so that at least
``precision`` of the frames passed lie within the level (``translation``, ``rotation_deg``); ``transcamp
map`` calls it on its validation split (never the test frames) and stores the result in the run's config.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from transcamp.config_keys import DEFAULTS
from transcamp.posefile import Confidence

NETWORK = "network"
"""The path of a pose no refinement looked at."""
REJECTED = "prior"
THRESHOLDS = ("min_inliers", "min_inlier_ratio", "min_window_matches")
INLIER_GRID = (0, 10, 15, 20, 30, 40, 50, 60, 80, 100, 150, 200, 300, 500)
RATIO_GRID = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
WINDOW_GRID = (0, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000)


def rule_of(cfg: dict) -> dict:
    """A config's confidence rule, the defaults under it (a run trained before the section existed)."""
    return {**DEFAULTS["confidence"], **(cfg.get("confidence") or {})}


def passes(rule: dict, inliers, ratio, paths: Sequence[str]) -> np.ndarray:
    """``[M]`` bool: the poses the rule trusts (module doc); ``ratio`` nan where not refined."""
    inliers = np.asarray(inliers, np.float64)
    ratio = np.nan_to_num(np.asarray(ratio, np.float64), nan=0.0)
    paths = np.asarray(list(paths), dtype=object)
    refined = (inliers >= rule["min_inliers"]) & (ratio >= rule["min_inlier_ratio"])
    network = inliers >= rule["min_window_matches"]
    return np.where(paths == NETWORK, network, np.where(paths == REJECTED, False, refined)).astype(bool)


def assess(window_matches, results, rule: dict) -> Confidence:
    """The confidence of predicted poses: ``window_matches [M]`` each frame's verified matches with its
    window, ``results`` the refinement's ``FrameResult`` of each (None: not refined)."""
    inliers = np.asarray(window_matches, np.int64).copy()
    matches = np.full(len(inliers), -1, np.int64)
    ratio = np.full(len(inliers), np.nan)
    paths = [NETWORK] * len(inliers)
    for k, r in enumerate(results or ()):
        paths[k] = r.path
        if r.path != REJECTED:
            inliers[k], matches[k] = int(r.inliers), int(r.matches)
            ratio[k] = r.inliers / r.matches if r.matches else 0.0
    return Confidence(inliers, matches, ratio, paths, passes(rule, inliers, ratio, paths))


def nearest_distance(centres) -> float:
    """The median distance of a camera centre to its nearest other one: the default translation level."""
    C = np.asarray(centres, np.float64).reshape(-1, 3)
    if len(C) < 2:
        return math.inf
    d = np.linalg.norm(C[:, None] - C[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    return float(np.median(d.min(1)))


def _grid(values: Sequence[float], current: float) -> list[float]:
    return sorted({*values, current})


def _choose(candidates: list[tuple], within: np.ndarray, passed_of, precision: float) -> tuple[tuple, dict]:
    """The candidate (grid indices) passing the most frames with at least ``precision`` of them within the
    level; on a tie the nearest to the first (the current rule), then the strictest."""
    best, best_key, best_stats = None, None, None
    for idx, values in candidates:
        ok = passed_of(values)
        n, good = int(ok.sum()), int((ok & within).sum())
        share = good / n if n else 1.0
        dist = sum(abs(a - b) for a, b in zip(idx, candidates[0][0]))
        key = (share >= precision, n if share >= precision else share, -dist, tuple(idx))
        if best_key is None or key > best_key:
            best, best_key, best_stats = values, key, {"passed": n, "within": good}
    return best, best_stats


def calibrate(rows: Sequence[dict], rule: dict, translation: float, rotation_deg: float) -> dict:
    """Thresholds of ``rule`` chosen on validation ``rows`` (``inliers``, ``ratio`` (nan: none), ``path``,
    ``translation_error``, ``rotation_error_deg``): refined and unrefined frames each get the thresholds
    passing the most of them with ``rule['precision']`` within ``translation`` / ``rotation_deg`` (module
    doc); a group without frames keeps the rule's. Returns the thresholds and what they did."""
    inliers = np.array([float(r["inliers"]) for r in rows])
    ratio = np.array([float(r["ratio"]) for r in rows])
    paths = np.array([r["path"] for r in rows], dtype=object)
    within = np.array([float(r["translation_error"]) <= translation and float(r["rotation_error_deg"]) <= rotation_deg
                       for r in rows], bool)
    out = {k: rule[k] for k in THRESHOLDS}
    refined, network = (paths != NETWORK) & (paths != REJECTED), paths == NETWORK
    if refined.any():
        gi, gr = _grid(INLIER_GRID, rule["min_inliers"]), _grid(RATIO_GRID, rule["min_inlier_ratio"])
        start = (gi.index(rule["min_inliers"]), gr.index(rule["min_inlier_ratio"]))
        cands = [(start, (gi[start[0]], gr[start[1]]))] + [((a, b), (gi[a], gr[b])) for a in range(len(gi))
                                                           for b in range(len(gr))]
        (out["min_inliers"], out["min_inlier_ratio"]), _ = _choose(
            cands, within[refined], lambda v: (inliers[refined] >= v[0]) & (ratio[refined] >= v[1]), rule["precision"])
    if network.any():
        gw = _grid(WINDOW_GRID, rule["min_window_matches"])
        start = gw.index(rule["min_window_matches"])
        cands = [((start,), (gw[start],))] + [((a,), (gw[a],)) for a in range(len(gw))]
        (out["min_window_matches"],), _ = _choose(cands, within[network], lambda v: inliers[network] >= v[0],
                                                  rule["precision"])
    out = {"min_inliers": int(out["min_inliers"]), "min_inlier_ratio": float(out["min_inlier_ratio"]),
           "min_window_matches": int(out["min_window_matches"])}
    ok = passes({**rule, **out}, inliers, ratio, paths)
    return {**out, "frames": len(rows), "passed": int(ok.sum()), "within": int((ok & within).sum()),
            "frames_within": int(within.sum()), "translation": translation, "rotation_deg": rotation_deg}
