"""Pairwise matching and geometric verification -> :class:`PairMatch` and the score ``m_ij``.

Tentative matches are mutual nearest neighbours that pass Lowe's ratio test (L2 for SIFT by one
matrix product — 3-7x faster than ``cv2.BFMatcher`` (``scripts/matching_speed.py``), the same
matches up to rounding at the ratio's edge — Hamming for ORB with ``cv2.BFMatcher``). They are
verified by RANSAC on the essential matrix when both intrinsics are known (points normalised by
``K^-1``, so the two cameras may differ), else on the fundamental matrix, with one of
:data:`RANSAC_METHODS` (LO-RANSAC, ``USAC_DEFAULT``, at 2 px by default).

Score: ``m_ij = min(1, inliers / n_ref)`` with ``n_ref = min(|kp_i|, |kp_j|)`` by default (or a fixed
count): the fraction of the smaller image's keypoints that found a verified partner. It is monotone
in the inliers, ``m_ii = 1`` (an image matched with itself verifies every keypoint), and comparable
across pairs extracted with the same keypoint budget. Pairs with fewer than ``min_inliers`` inliers
are not edges: ``m_ij = 0`` and no correspondences are kept.

Two-view initialisation (``two_view=True``, needs intrinsics): the essential matrix's
decomposition (``cv2.decomposeEssentialMat``) whose points lie in front of both cameras, as
``cv2.recoverPose`` chooses it (:func:`pose_from_essential`), gives ``R, t`` with
``X_j = R X_i + t`` (camera i coordinates to camera j). The relative pose in the package's
convention ``T_ij = T_i^{-1} T_j`` maps camera j to camera i, so ``R_ij = R^T`` and the direction of
camera j's centre in camera i is ``-R^T t`` (unit; the scale is unobservable).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from transcamp.errors import TransCampError
from transcamp.graph.features import Keypoints
from transcamp.poses import matrix_to_quat

IDENTITY7 = np.array([1, 0, 0, 0, 0, 0, 0], dtype=np.float32)


@dataclass
class PairMatch:
    """Verified correspondences of images i and j.

    ``idx [M,2] int32`` (keypoint in i, keypoint in j), sorted by keypoint in i; ``xy_i``, ``xy_j``
    ``[M,2] float32`` their pixel coordinates (feature resolution); ``num_inliers`` geometric
    inliers (also reported below ``min_inliers`` when there were enough tentative matches to run
    RANSAC, else 0); ``num_matches`` tentative matches; ``score``
    ``m_ij``; ``rel_init (7,)`` = (qw, qx, qy, qz, tx, ty, tz) of ``T_ij`` with unit ``t``, or None.
    """

    idx: np.ndarray
    xy_i: np.ndarray
    xy_j: np.ndarray
    num_inliers: int
    num_matches: int
    score: float
    rel_init: np.ndarray | None = None
    _rel_inverse: np.ndarray | None = field(default=None, repr=False, compare=False)

    @property
    def is_edge(self) -> bool:
        return self.score > 0

    @property
    def rel_inverse(self) -> np.ndarray | None:
        """``T_ji``, the inverse of ``rel_init`` (computed once: every window of the pair needs it)."""
        if self._rel_inverse is None and self.rel_init is not None:
            self._rel_inverse = invert_rel(self.rel_init)
        return self._rel_inverse

    def swapped(self) -> PairMatch:
        """The same match seen from j (indices swapped, relative pose inverted)."""
        return PairMatch(self.idx[:, ::-1].copy(), self.xy_j, self.xy_i, self.num_inliers, self.num_matches,
                         self.score, self.rel_inverse, self.rel_init)


def invert_rel(rel: np.ndarray) -> np.ndarray:
    """Inverse of a 7-d relative pose (q conjugated, t -> -R^T t)."""

    rel = np.asarray(rel, dtype=np.float64)
    q = rel[:4] / max(float(np.linalg.norm(rel[:4])), 1e-12)
    w, u = q[0], -q[1:]
    v = rel[4:7]
    # rotate t by the conjugate quaternion (w, -u): v + 2w (u x v) + 2 u x (u x v); numpy only,
    # since this runs for every edge of every training window
    uv = np.cross(u, v)
    t = -(v + 2.0 * w * uv + 2.0 * np.cross(u, uv))
    q = np.concatenate([[w], u])
    if q[0] < 0:
        q = -q
    return np.concatenate([q, t]).astype(np.float32)


RANSAC_METHODS = {"lo-ransac": cv2.USAC_DEFAULT, "magsac": cv2.USAC_MAGSAC, "ransac": cv2.RANSAC}
"""``graph.ransac``: OpenCV's robust estimators of the two-view geometry. ``lo-ransac`` (USAC_DEFAULT:
RANSAC with local optimisation) at 2 px is the default: on pairs of the real captures' training
frames it gave smaller median rotation errors than ``magsac`` (USAC_MAGSAC) at 1 px, in about a
third of the time (``scripts/two_view_estimators.py``, docs/viewgraph.md, "Estimator")."""


def empty_match(num_inliers: int = 0, num_matches: int = 0) -> PairMatch:
    z = np.zeros((0, 2), np.float32)
    return PairMatch(np.zeros((0, 2), np.int32), z, z.copy(), num_inliers, num_matches, 0.0, None)


def _nn2_float(desc_i: np.ndarray, desc_j: np.ndarray):
    """Two nearest neighbours i -> j and the nearest i of every j, by squared L2 (one matmul).

    Written in place and with ``argmin`` rather than a partition: 3x faster on 512 SIFT each,
    the same distances and picks.
    """
    a, b = desc_i.astype(np.float32, copy=False), desc_j.astype(np.float32, copy=False)
    d = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :]
    prod = a @ b.T
    prod *= 2
    d -= prod
    np.maximum(d, 0, out=d)
    rows = np.arange(len(d))
    best = np.argmin(d, axis=1)
    d1 = d[rows, best]
    back = np.argmin(d, axis=0)
    d[rows, best] = np.inf
    second = np.argmin(d, axis=1)
    return best, d1, d[rows, second], back, True


def _nn2_hamming(desc_i: np.ndarray, desc_j: np.ndarray):
    """The same for binary descriptors, with ``cv2.BFMatcher(NORM_HAMMING)``."""
    bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=False)
    fwd = bf.knnMatch(desc_i, desc_j, k=2)
    best = np.array([p[0].trainIdx for p in fwd], dtype=np.int64)
    d1 = np.array([p[0].distance for p in fwd], dtype=np.float32)
    d2 = np.array([p[1].distance for p in fwd], dtype=np.float32)
    back = np.full(len(desc_j), -1, dtype=np.int64)
    for m in bf.match(desc_j, desc_i):
        back[m.queryIdx] = m.trainIdx
    return best, d1, d2, back, False


def mutual_ratio_matches(desc_i: np.ndarray, desc_j: np.ndarray, ratio: float = 0.8) -> np.ndarray:
    """Mutual nearest neighbours passing the ratio test, ``[M,2] int32`` sorted by index in i.

    Float descriptors (SIFT) use L2 distances from one matrix product; uint8 ones (ORB) Hamming
    distances from ``cv2.BFMatcher``.
    """
    if len(desc_i) < 2 or len(desc_j) < 2:
        return np.zeros((0, 2), np.int32)
    nn = _nn2_hamming if desc_i.dtype == np.uint8 else _nn2_float
    best, d1, d2, back, squared = nn(desc_i, desc_j)
    r = ratio * ratio if squared else ratio
    rows = np.arange(len(best))
    ok = (d1 < r * d2) & (back[best] == rows)
    return np.stack([rows[ok], best[ok]], 1).astype(np.int32)


def pose_from_essential(E: np.ndarray, n_i: np.ndarray, n_j: np.ndarray,
                        far: float = 50.0) -> tuple[np.ndarray, np.ndarray]:
    """``(R, t)`` of the four decompositions of ``E`` that puts the most of the normalised inlier
    points ``n_i``, ``n_j`` in front of both cameras and nearer than ``far`` baselines.

    The choice ``cv2.recoverPose`` makes (the same decompositions, ties to the first), with each
    point's two depths from the 2x2 least-squares system ``z_j x_j = z_i R x_i + t`` instead of
    a 4x4 SVD per point and hypothesis: 0.3 against 2.6 ms on a few hundred inliers
    (``scripts/matching_speed.py``).
    """
    R1, R2, t = cv2.decomposeEssentialMat(E)
    t = t.ravel()
    x_i = np.concatenate([n_i, np.ones((len(n_i), 1))], 1)
    x_j = np.concatenate([n_j, np.ones((len(n_j), 1))], 1)
    bb, bt = (x_j * x_j).sum(1), x_j @ t
    good = []
    for R in (R1, R2):
        a = x_i @ R.T                      # R x_i
        aa, ab, at = (a * a).sum(1), (a * x_j).sum(1), a @ t
        with np.errstate(divide="ignore", invalid="ignore"):
            z_i = (ab * bt - bb * at) / (aa * bb - ab * ab)   # [a, -x_j] [z_i, z_j] = -t, least squares
        for sign in (1, -1):               # -t flips both depths' sign in z_i
            zi = sign * z_i
            zj = zi * a[:, 2] + sign * t[2]     # depth of R (z_i x_i) + t in camera j
            good.append(int(((zi > 0) & (zi < far) & (zj > 0) & (zj < far)).sum()))
    k = int(np.argmax([good[0], good[2], good[1], good[3]]))   # recoverPose's order: (R1,t) (R2,t) (R1,-t) (R2,-t)
    return (R1, R2, R1, R2)[k], t if k < 2 else -t


def _to_normalized(xy: np.ndarray, K: np.ndarray) -> np.ndarray:
    h = np.concatenate([xy.astype(np.float64), np.ones((len(xy), 1))], 1)
    return (np.linalg.inv(K) @ h.T).T[:, :2].copy()


def match_pair(
    kp_i: Keypoints,
    kp_j: Keypoints,
    ratio: float = 0.8,
    K_i: np.ndarray | None = None,
    K_j: np.ndarray | None = None,
    min_inliers: int = 15,
    two_view: bool = False,
    ransac: str = "lo-ransac",
    threshold: float = 2.0,
    n_ref: int | None = None,
) -> PairMatch:
    """Match, verify and score two images.

    ``K_i``, ``K_j`` are intrinsics of the original images (``Frame.K``); they are rescaled with the
    keypoints' ``scale``. ``threshold`` is the RANSAC threshold in feature-resolution pixels.
    """
    if ransac not in RANSAC_METHODS:
        raise TransCampError(f"ransac: unknown method {ransac!r} (choose from {', '.join(RANSAC_METHODS)})")
    if kp_i.desc.dtype != kp_j.desc.dtype or kp_i.desc.shape[1:] != kp_j.desc.shape[1:]:
        raise TransCampError("match_pair: keypoints of the two images come from different feature methods")
    pairs = mutual_ratio_matches(kp_i.desc, kp_j.desc, ratio)
    ref = n_ref if n_ref else min(len(kp_i), len(kp_j))
    if len(pairs) < max(8, min_inliers):
        return empty_match(0, len(pairs))
    p_i, p_j = kp_i.xy[pairs[:, 0]], kp_j.xy[pairs[:, 1]]
    method = RANSAC_METHODS[ransac]
    use_e = K_i is not None and K_j is not None
    rel = None
    E = None
    try:
        if use_e:
            Ki, Kj = kp_i.scaled_intrinsics(K_i), kp_j.scaled_intrinsics(K_j)
            n_i, n_j = _to_normalized(p_i, Ki), _to_normalized(p_j, Kj)
            focal = float(np.mean([Ki[0, 0], Ki[1, 1], Kj[0, 0], Kj[1, 1]]))
            E, mask = cv2.findEssentialMat(
                n_i, n_j, np.eye(3), method=method, prob=0.999, threshold=threshold / focal, maxIters=10000
            )
            if E is not None and E.shape != (3, 3):
                E = E[:3]
        else:
            _F, mask = cv2.findFundamentalMat(
                p_i.astype(np.float64), p_j.astype(np.float64), method, threshold, 0.999, 10000
            )
    except cv2.error:
        # USAC raises (instead of returning nothing) when no model fits, e.g. degenerate matches
        return empty_match(0, len(pairs))
    if mask is None:
        return empty_match(0, len(pairs))
    inl = mask.ravel().astype(bool)
    n = int(inl.sum())
    if n < min_inliers:
        return empty_match(n, len(pairs))
    if use_e and two_view and E is not None:
        R, t = pose_from_essential(E, n_i[inl], n_j[inl])

        R_ij = R.T
        t_ij = -R.T @ t
        t_ij = t_ij / max(np.linalg.norm(t_ij), 1e-12)
        rel = np.concatenate([matrix_to_quat(R_ij), t_ij]).astype(np.float32)
    idx = pairs[inl]
    return PairMatch(
        idx,
        kp_i.xy[idx[:, 0]].copy(),
        kp_j.xy[idx[:, 1]].copy(),
        n,
        len(pairs),
        float(min(1.0, n / max(ref, 1))),
        rel,
    )
