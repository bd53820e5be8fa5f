"""Per-frame refinement: a prior pose -> training views that overlap it -> 2D-3D matches -> PnP.

Absolute poses come from poselib's LO-RANSAC (P3P minimal solver, local optimisation) with a
Cauchy-robust Levenberg-Marquardt refinement of the reprojection error on the inliers
(``poselib.estimate_absolute_pose``); the prior is passed as an initial hypothesis. An estimate
is accepted only when it passes every criterion of :func:`acceptance` (inlier count, inlier
ratio, distance from the prior); otherwise the frame keeps its prior exactly. An accepted
estimate then chooses the views again (``reselect`` rounds): a prior that is degrees off picks
views that only partly overlap the image, the verified pose picks the ones that do.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

from transcamp.errors import TransCampError
from transcamp.graph.features import Keypoints
from transcamp.graph.matching import match_pair, mutual_ratio_matches
from transcamp.poses import matrix_to_quat, quat_canonical
from transcamp.refine.cameras import View, camera_dict, rotation_angle_deg
from transcamp.refine.map import SceneMap
from transcamp.refine.settings import RefineSettings


@dataclass
class Query:
    """One query frame ready for refinement: undistorted keypoints, ``K_image`` of the image as
    stored (``K`` at feature resolution), and its prior pose (camera-to-world ``q``, centre ``t``).

    ``matches`` memoises the frame's 2D-3D candidates per training view, shared by the copies
    :meth:`with_prior` makes, so retries from other priors match each view once.
    """

    name: str
    kp: Keypoints
    K_image: np.ndarray
    q: np.ndarray
    t: np.ndarray
    matches: dict = field(default_factory=dict, repr=False)

    @property
    def K(self) -> np.ndarray:
        return self.kp.scaled_intrinsics(self.K_image)

    @property
    def prior(self) -> View:
        return View.from_pose(self.K, self.q, self.t)

    def with_prior(self, q: np.ndarray, t: np.ndarray) -> Query:
        """The same frame (and match memo) with another prior pose."""
        return dataclasses.replace(self, q=np.asarray(q, np.float64), t=np.asarray(t, np.float64))


@dataclass
class FrameResult:
    """What refinement did with one frame; ``path`` is ``absolute`` (its own PnP), ``window`` (that
    pose adjusted with its window), ``rescued`` (posed through its window) or ``prior``.

    ``q``, ``t`` the final pose (camera-to-world; the prior's exact values on the ``prior``
    path); ``reason`` why an estimate was rejected; ``matches`` 2D-3D correspondences, ``inliers``
    and ``inlier_ratio`` of the estimate; ``shift`` (world units) and ``rotation_deg`` of the final
    pose from the prior; ``views`` the training views matched; ``ms`` time spent.
    """

    name: str
    path: str
    q: np.ndarray
    t: np.ndarray
    reason: str = ""
    matches: int = 0
    inliers: int = 0
    inlier_ratio: float = 0.0
    shift: float = 0.0
    rotation_deg: float = 0.0
    views: list[str] = field(default_factory=list)
    ms: float = 0.0
    cpu_ms: float = 0.0
    window_inliers: int = 0
    # internals for the window stage: 2D-3D candidates (keypoint, point) and the estimate's inlier mask
    corr: np.ndarray = field(default=None, repr=False)
    inlier_mask: np.ndarray = field(default=None, repr=False)
    estimate: View | None = field(default=None, repr=False)

    def row(self) -> dict:
        """The plain fields of the per-frame refine report."""
        return {"name": self.name, "path": self.path, "reason": self.reason, "matches": self.matches,
                "inliers": self.inliers, "inlier_ratio": round(self.inlier_ratio, 4),
                "window_inliers": self.window_inliers, "shift": self.shift,
                "rotation_deg": self.rotation_deg, "views": len(self.views), "ms": round(self.ms, 2),
                "cpu_ms": round(self.cpu_ms, 2)}


def max_shift(smap: SceneMap, settings: RefineSettings) -> float:
    """The bound on the distance of a refined centre from its prior (world units)."""
    if settings.max_shift is not None:
        return float(settings.max_shift)
    C = smap.centres
    extent = float(np.linalg.norm(C.max(0) - C.min(0))) if len(C) > 1 else 0.0
    return settings.max_shift_extent * extent if extent > 0 else np.inf


def select_views(smap: SceneMap, prior: View, settings: RefineSettings) -> np.ndarray:
    """Training views the prior says overlap the query: the ``views`` nearest camera centres among
    the views whose optical axis is within ``view_angle`` of the prior's (views with map points only)."""
    if len(smap.names) == 0:
        return np.zeros(0, np.int64)
    d = np.linalg.norm(smap.centres - prior.centre, axis=1)
    cos = smap.axes @ prior.R[2]
    has_points = np.bincount(smap.obs_view, minlength=len(smap.names)) > 0
    ok = (cos >= np.cos(np.radians(settings.view_angle))) & has_points
    d = np.where(ok, d, np.inf)
    order = np.argsort(d, kind="stable")[:settings.views]
    return order[np.isfinite(d[order])]


def correspondences(query: Query, smap: SceneMap, views: np.ndarray, match_kwargs: dict,
                    verify: bool = False) -> np.ndarray:
    """Unique ``(query keypoint, map point)`` pairs ``[n,2]``: the query's keypoints matched (mutual
    nearest neighbours + ratio test) with the keypoints of ``views`` that observe a map point.

    ``verify`` adds the epipolar verification of ``match_pair`` (essential matrix) per view; without
    it the LO-RANSAC of the absolute pose is the geometric verification (as in hloc's localizer).
    Each view's candidates are memoised in ``query.matches``.
    """
    out = []
    for v in views:
        key = (int(v), bool(verify))
        if key not in query.matches:
            kp_v, ids = smap.map_keypoints(int(v))
            if verify:
                idx = match_pair(query.kp, kp_v, K_i=query.K_image, K_j=smap.K_image[v], **match_kwargs).idx
            else:
                idx = mutual_ratio_matches(query.kp.desc, kp_v.desc, match_kwargs["ratio"])
            query.matches[key] = np.stack([idx[:, 0].astype(np.int64), ids[idx[:, 1]]], 1) if len(idx) else None
        if query.matches[key] is not None:
            out.append(query.matches[key])
    if not out:
        return np.zeros((0, 2), np.int64)
    return np.unique(np.concatenate(out), axis=0)


def poselib_module():
    """poselib, imported on first use (a clear error when it is missing)."""
    try:
        import poselib
    except ImportError as exc:
        raise TransCampError("--refine needs poselib: pip install 'poselib>=2.0'") from exc
    return poselib


def pose_to_poselib(view: View):
    p = poselib_module().CameraPose()
    p.R = view.R
    p.t = view.t
    return p


def estimate(query: Query, x: np.ndarray, X: np.ndarray, settings: RefineSettings,
             initial: View | None = None) -> tuple[View | None, np.ndarray]:
    """LO-RANSAC + non-linear refinement of the absolute pose from ``x [n,2]`` <-> ``X [n,3]``.

    Returns ``(pose or None, inlier mask [n])``; None below 4 correspondences.
    """
    poselib = poselib_module()
    n = len(x)
    if n < 4:
        return None, np.zeros(n, bool)
    ransac = {"max_reproj_error": settings.threshold, "max_iterations": settings.ransac_iterations,
              "min_iterations": min(100, settings.ransac_iterations), "seed": settings.seed}
    bundle = {"loss_type": "CAUCHY", "loss_scale": 0.5 * settings.threshold, "max_iterations": 100}
    init = pose_to_poselib(initial) if initial is not None else None
    pose, info = poselib.estimate_absolute_pose(x.astype(np.float64), X.astype(np.float64),
                                                camera_dict(query.K, query.kp.size), ransac, bundle, init)
    mask = np.asarray(info.get("inliers", np.zeros(n, bool)), bool)
    R, t = np.asarray(pose.R), np.asarray(pose.t).ravel()
    if mask.sum() < 4 or not (np.isfinite(R).all() and np.isfinite(t).all()):
        return None, mask
    return View(query.K, R, t), mask


def acceptance(est: View | None, prior: View, inliers: int, matches: int, bound: float,
               settings: RefineSettings, min_inliers: int | None = None) -> str:
    """Why an estimate is rejected ("" when accepted): too few inliers, too low an inlier ratio,
    too far from the prior in position or rotation."""
    need = settings.min_inliers if min_inliers is None else min_inliers
    if est is None:
        return "no pose"
    if inliers < need:
        return f"inliers {inliers} < {need}"
    if matches and inliers / matches < settings.min_inlier_ratio:
        return f"inlier ratio {inliers / matches:.2f} < {settings.min_inlier_ratio}"
    shift = float(np.linalg.norm(est.centre - prior.centre))
    if shift > bound:
        return f"shift {shift:.3g} > {bound:.3g}"
    rot = rotation_angle_deg(est.R, prior.R)
    if rot > settings.max_rotation_deg:
        return f"rotation {rot:.1f} deg > {settings.max_rotation_deg}"
    return ""


def pose_of(view: View) -> tuple[np.ndarray, np.ndarray]:
    """Camera-to-world ``(q, centre)`` of a world-to-camera view."""
    q = np.asarray(quat_canonical(matrix_to_quat(view.R.T.copy())), np.float64)
    return q / np.linalg.norm(q), view.centre


def _attempt(query: Query, smap: SceneMap, views: np.ndarray, settings: RefineSettings, match_kwargs: dict,
             initial: View) -> tuple[np.ndarray, View | None, np.ndarray]:
    """2D-3D candidates against ``views`` and the LO-RANSAC estimate: ``(corr, pose or None, inlier mask)``."""
    corr = correspondences(query, smap, views, match_kwargs, settings.verify)
    est, mask = estimate(query, query.kp.xy[corr[:, 0]], smap.points[corr[:, 1]], settings, initial=initial)
    return corr, est, mask


def _record(res: FrameResult, smap: SceneMap, views: np.ndarray, corr: np.ndarray, est: View | None,
            mask: np.ndarray) -> None:
    """Store an attempt (its views, 2D-3D candidates, estimate and inliers) in ``res``."""
    res.views = [smap.names[int(v)] for v in views]
    res.corr, res.estimate, res.inlier_mask = corr, est, mask
    res.matches, res.inliers = len(corr), int(mask.sum())
    res.inlier_ratio = res.inliers / max(res.matches, 1)


def refine_frame(query: Query, smap: SceneMap, settings: RefineSettings, match_kwargs: dict,
                 bound: float) -> FrameResult:
    """Refine one frame against the map; falls back to the prior (exactly) on any failure.

    An accepted estimate selects the views again; when they differ, the frame is estimated anew
    from them (up to ``settings.reselect`` rounds) and the new estimate replaces the old one
    when it passes the same acceptance criteria against the prior.
    """
    t0 = time.perf_counter()
    prior = query.prior
    res = FrameResult(query.name, "prior", np.array(query.q, np.float64), np.array(query.t, np.float64))
    res.corr = np.zeros((0, 2), np.int64)
    if len(smap) == 0:
        res.reason = "empty map"
    else:
        views = select_views(smap, prior, settings)
        res.views = [smap.names[int(v)] for v in views]
        if len(views) == 0:
            res.reason = "no overlapping training view"
        elif len(query.kp) == 0:
            res.reason = "no keypoints"
        else:
            corr, est, mask = _attempt(query, smap, views, settings, match_kwargs, prior)
            _record(res, smap, views, corr, est, mask)
            res.reason = acceptance(est, prior, res.inliers, res.matches, bound, settings)
            if res.matches < 4:
                res.reason = f"{res.matches} 2D-3D matches"
            for _ in range(settings.reselect if not res.reason else 0):
                again = select_views(smap, res.estimate, settings)
                if set(again.tolist()) == set(views.tolist()):
                    break
                corr, est, mask = _attempt(query, smap, again, settings, match_kwargs, res.estimate)
                if acceptance(est, prior, int(mask.sum()), len(corr), bound, settings):
                    break
                views = again
                _record(res, smap, views, corr, est, mask)
            if not res.reason:
                res.path = "absolute"
                res.q, res.t = pose_of(res.estimate)
                res.shift = float(np.linalg.norm(res.t - query.t))
                res.rotation_deg = rotation_angle_deg(res.estimate.R, prior.R)
    res.ms = 1000 * (time.perf_counter() - t0)
    return res


def refine_from(query: Query, q: np.ndarray, t: np.ndarray, smap: SceneMap, settings: RefineSettings,
                match_kwargs: dict, bound: float) -> FrameResult | None:
    """:func:`refine_frame` of ``query`` from a stand-in prior ``(q, t)`` (a localized neighbour's
    or a retrieved training image's pose), accepted by the same criteria against it; None when
    rejected. ``shift`` and ``rotation_deg`` are measured from the query's own prior."""
    r = refine_frame(query.with_prior(q, t), smap, settings, match_kwargs, bound)
    if r.path != "absolute":
        return None
    r.shift = float(np.linalg.norm(r.t - query.t))
    r.rotation_deg = rotation_angle_deg(r.estimate.R, query.prior.R)
    return r
