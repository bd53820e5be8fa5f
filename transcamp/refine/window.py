"""Window-level consistency: the frames of one prediction window refined together.

Three steps over the frames of a window, after the per-frame stage (``absolute``):

0. *Neighbour views* (``neighbour_views``): a frame rejected from its own prior (too few inliers
   because the prior pointed at training views that do not overlap it, or an estimate beyond the
   shift bound of a prior that far off) is tried again with the training views chosen around its
   localized window neighbours' poses instead: at its place on the line through the two nearest
   (in window order), then around each of them; a frame localized this way lends its pose to the
   rest. The same per-frame criteria apply, with that stand-in as the prior
   (poses verified by tens to hundreds of PnP inliers, closer than the regressed one). Path
   ``neighbour``.
1. *Rescue*: a frame whose own estimate was rejected borrows from its localized neighbours
   (the *anchors*). Its keypoints matched (view graph, 2D-2D) to an anchor's inlier keypoints
   inherit the anchor's map points, and the 2D-2D matches themselves constrain it through the
   anchors' poses; ``poselib.estimate_hybrid_pose`` (LO-RANSAC over 2D-3D and 2D-2D matches to
   posed images) estimates its pose, accepted by the per-frame criteria with
   ``window_min_inliers`` 2D-3D inliers.
2. *Adjustment*: the poses of the localized frames of the window are optimised jointly
   (Levenberg-Marquardt, Cauchy-robust) over the reprojection error of their 2D-3D inliers (map
   points fixed) and the Sampson error of their mutual 2D-2D matches. ``window_adjust`` says
   which frames move: ``rescued`` (default; frames localized alone stay fixed and anchor the
   window), ``all``, or ``none``. A frame keeps its adjusted pose only when its own median
   reprojection error grows by less than ``window_max_change`` pixels.

Measured on fox and kitti_seq1 (docs/refine.md), moving the frames that PnP localized alone with
hundreds of inliers makes them slightly worse against the ground truth (the map already fixes
them; the 2D-2D terms pull them towards the matches of the query frames), hence ``rescued``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from transcamp.poses import quat_canonical, quat_slerp
from transcamp.refine.absolute import (
    FrameResult,
    Query,
    acceptance,
    pose_of,
    pose_to_poselib,
    poselib_module,
    refine_from,
)
from transcamp.refine.cameras import View, camera_dict, rotation_angle_deg
from transcamp.refine.map import SceneMap
from transcamp.refine.settings import RefineSettings

EPS = 1e-6
POSED = ("absolute", "window", "retrieved", "neighbour", "rescued")
NEIGHBOUR_TRIES = 2
MAX_OBS, MAX_PAIR = 200, 150  # residuals per frame and per pair in the adjustment (evenly subsampled)


def _spread(n: int, most: int) -> np.ndarray:
    """At most ``most`` indices spread evenly over ``range(n)``."""
    return np.arange(n) if n <= most else np.linspace(0, n - 1, most).round().astype(np.int64)


def _exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of the axis-angle vector ``w`` (Rodrigues)."""
    th = float(np.linalg.norm(w))
    W = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if th < 1e-12:
        return np.eye(3) + W
    return np.eye(3) + np.sin(th) / th * W + (1 - np.cos(th)) / th**2 * W @ W


def _skew(a: np.ndarray) -> np.ndarray:
    """``[...,3,3]`` cross-product matrices of ``a [...,3]``."""
    z = np.zeros(a.shape[:-1])
    return np.stack([np.stack([z, -a[..., 2], a[..., 1]], -1), np.stack([a[..., 2], z, -a[..., 0]], -1),
                     np.stack([-a[..., 1], a[..., 0], z], -1)], -2)


def _reproj(view: View, x: np.ndarray, X: np.ndarray, jacobian: bool = False):
    """Reprojection residuals ``[n,2]`` (pixels; points behind the camera count as far off), and
    with ``jacobian`` their derivatives ``[n,2,6]`` for the update ``R <- exp(w) R, t <- t + dt``."""
    RX = X @ view.R.T
    Xc = RX + view.t
    z = np.where(np.abs(Xc[:, 2]) < 1e-12, 1e-12, Xc[:, 2])
    K = view.K
    u, v = Xc[:, 0] / z, Xc[:, 1] / z
    r = np.stack([K[0, 0] * u + K[0, 1] * v + K[0, 2], K[1, 1] * v + K[1, 2]], -1) - x
    behind = Xc[:, 2] <= 0
    r[behind] = 1e3
    if not jacobian:
        return r
    P = np.zeros((len(X), 2, 3))
    P[:, 0, 0] = K[0, 0] / z
    P[:, 0, 1] = K[0, 1] / z
    P[:, 0, 2] = -(K[0, 0] * u + K[0, 1] * v) / z
    P[:, 1, 1] = K[1, 1] / z
    P[:, 1, 2] = -K[1, 1] * v / z
    J = np.concatenate([P @ -_skew(RX), P], -1)
    J[behind] = 0
    return r, J


def _sampson_batch(Ri, ti, Rj, tj, Ki, Kj, hi, hj) -> np.ndarray:
    """Sampson distances ``[B,m]`` (pixels) of matches ``hi <-> hj`` (homogeneous) under B pose pairs."""
    R = Rj @ np.transpose(Ri, (0, 2, 1))
    t = tj - (R @ ti[..., None])[..., 0]
    F = np.linalg.inv(Kj).T @ (_skew(t) @ R) @ np.linalg.inv(Ki)
    Fi = hi @ np.transpose(F, (0, 2, 1))  # [B,m,3]: F x_i
    Fj = hj @ F                           # [B,m,3]: F^T x_j
    e = (hj[None] * Fi).sum(-1)
    return e / np.sqrt(Fi[..., 0] ** 2 + Fi[..., 1] ** 2 + Fj[..., 0] ** 2 + Fj[..., 1] ** 2).clip(1e-12)


def _sampson(vi: View, vj: View, xi: np.ndarray, xj: np.ndarray) -> np.ndarray:
    """Sampson distances ``[m]`` of matches ``xi <-> xj`` under the poses of two views."""
    hi = np.concatenate([xi, np.ones((len(xi), 1))], 1)
    hj = np.concatenate([xj, np.ones((len(xj), 1))], 1)
    return _sampson_batch(vi.R[None], vi.t[None], vj.R[None], vj.t[None], vi.K, vj.K, hi, hj)[0]


def _variants(v: View) -> tuple[np.ndarray, np.ndarray]:
    """The view's pose and its 12 perturbations ``+-EPS`` along each update coordinate: ``R [13,3,3], t [13,3]``."""
    Rs, ts = [v.R], [v.t]
    for sign in (1, -1):
        for d in range(6):
            delta = np.zeros(6)
            delta[d] = sign * EPS
            Rs.append(_exp(delta[:3]) @ v.R)
            ts.append(v.t + delta[3:])
    return np.stack(Rs), np.stack(ts)


class WindowProblem:
    """Joint pose adjustment of ``views`` (world-to-camera) with fixed 3D points.

    ``obs[k] = (x [n,2], X [n,3])`` are frame k's 2D-3D inliers; ``pairs = [(i, j, xi, xj)]`` the
    2D-2D matches between frames. Updates: ``R <- exp(w) R``, ``t <- t + dt`` per frame. The
    reprojection Jacobian is analytic, the Sampson one by central differences (batched).
    """

    def __init__(self, views: list[View], obs: list[tuple[np.ndarray, np.ndarray]],
                 pairs: list[tuple[int, int, np.ndarray, np.ndarray]], scale: float):
        self.views0, self.obs, self.scale = views, obs, scale
        self.pairs = [(i, j, np.concatenate([xi, np.ones((len(xi), 1))], 1),
                       np.concatenate([xj, np.ones((len(xj), 1))], 1)) for i, j, xi, xj in pairs]

    def views(self, p: np.ndarray) -> list[View]:
        return [View(v.K, _exp(p[6 * k:6 * k + 3]) @ v.R, v.t + p[6 * k + 3:6 * k + 6])
                for k, v in enumerate(self.views0)]

    def linearize(self, views: list[View], jacobian: bool = True):
        """Residuals ``[r]``, Cauchy IRLS weights ``[r]`` and (optionally) the Jacobian ``[r, 6N]``."""
        n = 6 * len(views)
        rs, ws, Js = [], [], []
        for k, (x, X) in enumerate(self.obs):
            out = _reproj(views[k], x, X, jacobian)
            r = out[0] if jacobian else out
            rs.append(r.ravel())
            ws.append(np.repeat(1 / (1 + (r**2).sum(1) / self.scale**2), 2))
            if jacobian:
                J = np.zeros((2 * len(x), n))
                J[:, 6 * k:6 * k + 6] = out[1].reshape(-1, 6)
                Js.append(J)
        variants = [_variants(v) for v in views] if jacobian and self.pairs else None
        for i, j, hi, hj in self.pairs:
            vi, vj = views[i], views[j]
            if jacobian:
                (Ri, ti), (Rj, tj) = variants[i], variants[j]
                base_i, base_j = np.repeat(Ri[:1], 12, 0), np.repeat(Rj[:1], 12, 0)
                tbi, tbj = np.repeat(ti[:1], 12, 0), np.repeat(tj[:1], 12, 0)
                # variant 0: both at their pose; 1-12: frame i perturbed; 13-24: frame j perturbed
                s = _sampson_batch(np.concatenate([Ri, base_i]), np.concatenate([ti, tbi]),
                                   np.concatenate([Rj[:1], base_j, Rj[1:]]), np.concatenate([tj[:1], tbj, tj[1:]]),
                                   vi.K, vj.K, hi, hj)
                r = s[0]
                J = np.zeros((len(r), n))
                J[:, 6 * i:6 * i + 6] = ((s[1:7] - s[7:13]) / (2 * EPS)).T
                J[:, 6 * j:6 * j + 6] = ((s[13:19] - s[19:25]) / (2 * EPS)).T
                Js.append(J)
            else:
                r = _sampson_batch(vi.R[None], vi.t[None], vj.R[None], vj.t[None], vi.K, vj.K, hi, hj)[0]
            rs.append(r)
            ws.append(1 / (1 + r**2 / self.scale**2))
        r, w = np.concatenate(rs), np.concatenate(ws)
        return r, w, (np.concatenate(Js) if jacobian else None)

    def cost(self, p: np.ndarray) -> float:
        r, _, _ = self.linearize(self.views(p), jacobian=False)
        return float(np.sum(np.log1p(r**2 / self.scale**2)))

    def solve(self, iterations: int, free: Sequence[bool] | None = None) -> list[View]:
        """Levenberg-Marquardt with IRLS weights; returns the adjusted views (only ``free`` ones move).

        The Jacobian is taken at the current poses (``p = 0``), so every accepted step re-bases them.
        """
        views = list(self.views0)
        cols = np.flatnonzero(np.repeat(np.ones(len(views), bool) if free is None else np.asarray(free, bool), 6))
        lam = 1e-3
        for _ in range(iterations if len(cols) else 0):
            self.views0 = views
            cost = self.cost(np.zeros(6 * len(views)))
            r, w, J = self.linearize(views)
            J = J[:, cols]
            H = J.T @ (J * w[:, None])
            g = J.T @ (w * r)
            new_cost = cost
            for _ in range(5):
                step = np.zeros(6 * len(views))
                step[cols] = np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-9), -g)
                new_cost = self.cost(step)
                if new_cost < cost:
                    views, lam = self.views(step), max(lam / 10, 1e-7)
                    break
                lam *= 10
            if not new_cost < cost * (1 - 1e-6):
                break  # no improvement, or converged
        self.views0 = views
        return views


def _kp_to_point(res: FrameResult) -> dict[int, int]:
    """Keypoint -> map point of a localized frame's inliers."""
    corr = res.corr[res.inlier_mask] if res.inlier_mask is not None and len(res.corr) else np.zeros((0, 2), int)
    return {int(k): int(p) for k, p in corr}


def _rescue(j: int, queries: Sequence[Query], results: list[FrameResult], anchors: list[int],
            matches: dict, smap: SceneMap, settings: RefineSettings, bound: float) -> None:
    """Hybrid (2D-3D + 2D-2D to the anchors) pose of rejected frame ``j``; updates ``results[j]``."""
    poselib = poselib_module()
    q, res = queries[j], results[j]
    corr = [res.corr] if len(res.corr) else []
    mm, ext, cams = [], [], []
    for i in anchors:
        idx = matches.get((j, i))
        if idx is None or len(idx) == 0:
            continue
        k2p = _kp_to_point(results[i])
        via = [(int(a), k2p[int(b)]) for a, b in idx if int(b) in k2p]
        if via:
            corr.append(np.array(via, np.int64))
        m = poselib.PairwiseMatches()
        m.cam_id1, m.cam_id2 = len(ext), 0
        m.x1 = queries[i].kp.xy[idx[:, 1]].astype(np.float64)
        m.x2 = q.kp.xy[idx[:, 0]].astype(np.float64)
        mm.append(m)
        ext.append(pose_to_poselib(results[i].estimate))
        cams.append(camera_dict(queries[i].K, queries[i].kp.size))
    if not mm:
        return
    corr = np.unique(np.concatenate(corr), axis=0) if corr else np.zeros((0, 2), np.int64)
    if len(corr) < 4:
        return
    x, X = q.kp.xy[corr[:, 0]].astype(np.float64), smap.points[corr[:, 1]]
    ransac = {"max_reproj_error": settings.threshold, "max_epipolar_error": settings.threshold,
              "max_iterations": settings.ransac_iterations, "min_iterations": min(100, settings.ransac_iterations),
              "seed": settings.seed}
    bundle = {"loss_type": "CAUCHY", "loss_scale": 0.5 * settings.threshold, "max_iterations": 100}
    pose, info = poselib.estimate_hybrid_pose(x, X, mm, camera_dict(q.K, q.kp.size), ext, cams, ransac, bundle,
                                              pose_to_poselib(q.prior))
    mask = np.asarray(info.get("inliers", np.zeros(len(corr), bool)), bool)
    est = View(q.K, np.asarray(pose.R), np.asarray(pose.t).ravel())
    if not (np.isfinite(est.R).all() and np.isfinite(est.t).all()):
        return
    n = int(mask.sum())
    why = acceptance(est, q.prior, n, len(corr), bound, settings, settings.window_min_inliers)
    res.window_inliers = n
    if why:
        res.reason = f"{res.reason}; window: {why}"
        return
    res.path, res.corr, res.inlier_mask, res.estimate = "rescued", corr, mask, est
    res.matches, res.inliers, res.inlier_ratio = len(corr), n, n / len(corr)
    res.q, res.t = pose_of(est)
    res.shift = float(np.linalg.norm(res.t - q.t))
    res.rotation_deg = rotation_angle_deg(est.R, q.prior.R)


def _neighbour_priors(j: int, results: list[FrameResult], anchors: list[int]) -> list[tuple[str, np.ndarray,
                                                                                          np.ndarray]]:
    """Stand-in priors of frame ``j`` from its localized window neighbours: with two, the pose at
    ``j``'s place on the line through the two nearest (window positions: between them, or beyond
    at a window's end; centres linear, rotations along the arc), then each of them."""
    near = sorted(anchors, key=lambda i: (abs(i - j), i))[:NEIGHBOUR_TRIES]
    out = []
    if len(near) == 2:
        (ia, a), (ib, b) = sorted((i, results[i]) for i in near)
        w = (j - ia) / (ib - ia)
        q = np.asarray(quat_canonical(quat_slerp(a.q[None], b.q[None], np.array([w]))[0]), np.float64)
        out.append((f"on the line through {a.name} and {b.name}", q, (1 - w) * a.t + w * b.t))
    return out + [(f"around {results[i].name}", results[i].q, results[i].t) for i in near]


def _from_neighbour(j: int, queries: Sequence[Query], results: list[FrameResult], anchors: list[int],
                    smap: SceneMap, settings: RefineSettings, match_kwargs: dict, bound: float) -> bool:
    """Per-frame PnP of rejected frame ``j`` from the views its neighbours' poses point at; updates
    ``results[j]`` and says whether it succeeded."""
    q, res = queries[j], results[j]
    for label, q_n, t_n in _neighbour_priors(j, results, anchors):
        r = refine_from(q, q_n, t_n, smap, settings, match_kwargs, bound)
        if r is None:
            continue
        res.path, res.reason = "neighbour", f"{res.reason}; views {label}"
        res.q, res.t, res.corr, res.inlier_mask, res.estimate = r.q, r.t, r.corr, r.inlier_mask, r.estimate
        res.matches, res.inliers, res.inlier_ratio, res.views = r.matches, r.inliers, r.inlier_ratio, r.views
        res.shift, res.rotation_deg = r.shift, r.rotation_deg
        return True
    return False


def refine_window(queries: Sequence[Query], results: list[FrameResult], smap: SceneMap,
                  match: Callable[[str, str], np.ndarray | None], settings: RefineSettings, bound: float,
                  own: Sequence[bool] | None = None, match_kwargs: dict | None = None) -> None:
    """Retry, rescue and jointly adjust the frames of one window in place (see the module doc).

    ``match(a, b)`` gives the verified keypoint matches ``[M,2]`` of query frames ``a``, ``b``
    (from the view graph), None when the pair was never matched. Only frames with ``own[k]``
    (default all) are changed; the others (frames of overlapping windows) only lend their poses.
    ``match_kwargs``: the query-to-view matching settings of the per-frame stage (needed for the
    neighbour-views retry, skipped without them).
    """
    n = len(queries)
    own = [True] * n if own is None else list(own)
    matches: dict[tuple[int, int], np.ndarray] = {}
    for a in range(n):
        for b in range(a + 1, n):
            idx = match(queries[a].name, queries[b].name)
            if idx is not None and len(idx):
                matches[(a, b)] = idx
                matches[(b, a)] = idx[:, ::-1]
    anchors = [k for k in range(n) if results[k].path in POSED]
    if not anchors:
        return
    retry = [j for j in range(n) if own[j] and results[j].path == "prior"
             and results[j].reason not in ("empty map", "no keypoints")]
    if settings.neighbour_views and match_kwargs is not None:
        pending, changed = list(retry), True
        while pending and changed:  # a frame localized this way lends its pose to the next
            changed = False
            for j in list(pending):
                if _from_neighbour(j, queries, results, anchors, smap, settings, match_kwargs, bound):
                    pending.remove(j)
                    anchors, changed = [k for k in range(n) if results[k].path in POSED], True
    for j in retry:
        if results[j].path == "prior":
            _rescue(j, queries, results, anchors, matches, smap, settings, bound)
    posed = [k for k in range(n) if results[k].path in POSED]
    obs = []
    for k in posed:
        corr = results[k].corr[results[k].inlier_mask]
        corr = corr[_spread(len(corr), MAX_OBS)]
        obs.append((queries[k].kp.xy[corr[:, 0]].astype(np.float64), smap.points[corr[:, 1]]))
    views = [results[k].estimate for k in posed]
    pairs = []
    for a_pos, a in enumerate(posed):
        for b_pos, b in enumerate(posed):
            if a < b and (a, b) in matches:
                idx = matches[(a, b)]
                xi = queries[a].kp.xy[idx[:, 0]].astype(np.float64)
                xj = queries[b].kp.xy[idx[:, 1]].astype(np.float64)
                keep = np.abs(_sampson(views[a_pos], views[b_pos], xi, xj)) < settings.threshold
                if keep.sum() >= 8:
                    sel = np.flatnonzero(keep)[_spread(int(keep.sum()), MAX_PAIR)]
                    pairs.append((a_pos, b_pos, xi[sel], xj[sel]))
    free = [own[k] and (settings.window_adjust == "all" or (settings.window_adjust == "rescued"
                                                           and results[k].path == "rescued")) for k in posed]
    if not pairs or not any(free):
        return
    adjusted = WindowProblem(views, obs, pairs, 0.5 * settings.threshold).solve(settings.window_iterations, free)
    for pos, k in enumerate(posed):
        if not free[pos]:
            continue
        x, X = obs[pos]
        before = np.median(np.linalg.norm(_reproj(views[pos], x, X), axis=1))
        after = np.median(np.linalg.norm(_reproj(adjusted[pos], x, X), axis=1))
        prior = queries[k].prior
        if after > before + settings.window_max_change:
            continue
        if acceptance(adjusted[pos], prior, len(x), len(x), bound, settings, 1):
            continue
        res = results[k]
        res.estimate = adjusted[pos]
        res.q, res.t = pose_of(adjusted[pos])
        res.shift = float(np.linalg.norm(res.t - queries[k].t))
        res.rotation_deg = rotation_angle_deg(adjusted[pos].R, prior.R)
        if res.path == "absolute":
            res.path = "window"
