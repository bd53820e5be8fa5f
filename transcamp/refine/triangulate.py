"""Tracks and multi-view triangulation from known poses (numpy, vectorised over tracks).

Tracks are the connected components of the verified keypoint matches of the training pairs.
Each track is triangulated by DLT over all its observations and refined by Gauss-Newton on the
reprojection error; then, for a few rounds, its worst observation above the error threshold
(or behind a camera) is dropped and the point re-triangulated, keeping one keypoint per image.
A track becomes a map point when at least ``min_track`` observations survive and the largest
angle between their viewing rays (the parallax) is large enough.
"""

from __future__ import annotations

import numpy as np

ROUNDS = 4  # rounds of triangulation; each drops the worst outlier of a track, the last every one left
GN_STEPS = 3


def connected_tracks(num_nodes: int, edges: np.ndarray) -> np.ndarray:
    """Component label of every node of an undirected graph (-1 for nodes without an edge).

    Label propagation with pointer jumping: every label is the smallest node id of its component.
    """
    labels = np.arange(num_nodes, dtype=np.int64)
    if len(edges) == 0:
        return np.full(num_nodes, -1, np.int64)
    a, b = edges[:, 0].astype(np.int64), edges[:, 1].astype(np.int64)
    while True:
        m = np.minimum(labels[a], labels[b])
        new = labels.copy()
        np.minimum.at(new, a, m)
        np.minimum.at(new, b, m)
        while True:
            jumped = new[new]
            if np.array_equal(jumped, new):
                break
            new = jumped
        if np.array_equal(new, labels):
            break
        labels = new
    used = np.zeros(num_nodes, bool)
    used[a] = used[b] = True
    labels[~used] = -1
    return labels


def _dlt(xn: np.ndarray, P: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Batched linear triangulation: ``xn [T,L,2]`` normalised points, ``P [T,L,3,4]``, weights ``[T,L]``."""
    r1 = xn[..., 0:1] * P[..., 2, :] - P[..., 0, :]
    r2 = xn[..., 1:2] * P[..., 2, :] - P[..., 1, :]
    A = np.concatenate([r1, r2], axis=1) * np.concatenate([w, w], axis=1)[..., None]
    _, _, vt = np.linalg.svd(A)
    h = vt[:, -1, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        X = h[:, :3] / h[:, 3:4]
    return np.where(np.abs(h[:, 3:4]) > 1e-12, X, np.nan)


def _residuals(X, K, R, t, xy):
    """Pixel residuals ``[T,L,2]``, depths ``[T,L]`` and camera coordinates of ``X [T,3]``."""
    Xc = np.einsum("tlij,tj->tli", R, X) + t
    z = Xc[..., 2]
    zs = np.where(np.abs(z) < 1e-12, 1e-12, z)
    u = Xc[..., 0] / zs
    v = Xc[..., 1] / zs
    px = K[..., 0, 0] * u + K[..., 0, 1] * v + K[..., 0, 2]
    py = K[..., 1, 1] * v + K[..., 1, 2]
    return np.stack([px, py], -1) - xy, z, Xc, zs


def _gauss_newton(X, K, R, t, xy, w):
    """A few Gauss-Newton steps on the (weighted) reprojection error of each point."""
    for _ in range(GN_STEPS):
        r, _z, Xc, zs = _residuals(X, K, R, t, xy)
        fx, fy, s = K[..., 0, 0], K[..., 1, 1], K[..., 0, 1]
        J = np.zeros(Xc.shape[:2] + (2, 3))
        J[..., 0, 0] = fx / zs
        J[..., 0, 1] = s / zs
        J[..., 0, 2] = -(fx * Xc[..., 0] + s * Xc[..., 1]) / zs**2
        J[..., 1, 1] = fy / zs
        J[..., 1, 2] = -fy * Xc[..., 1] / zs**2
        J = J @ R  # d(pixel) / d(world point)
        H = np.einsum("tl,tlki,tlkj->tij", w, J, J)
        H += (1e-6 * np.trace(H, axis1=1, axis2=2) / 3 + 1e-12)[:, None, None] * np.eye(3)
        g = np.einsum("tl,tlki,tlk->ti", w, J, r)
        ok = np.isfinite(H).all((1, 2)) & np.isfinite(g).all(1) & (w.sum(1) > 0)
        step = np.zeros_like(X)
        try:
            step[ok] = np.linalg.solve(H[ok], -g[ok][..., None])[..., 0]
        except np.linalg.LinAlgError:
            step[ok] = np.einsum("tij,tj->ti", np.linalg.pinv(H[ok]), -g[ok])
        X = X + step
    return X


def triangulate_tracks(track: np.ndarray, view: np.ndarray, xy: np.ndarray, K: np.ndarray, R: np.ndarray,
                       t: np.ndarray, max_error: float, min_parallax_deg: float, min_track: int = 2) -> dict:
    """Triangulate observations grouped by ``track [O]`` (ids ``0..T-1``) of views ``view [O]``.

    ``xy [O,2]`` undistorted keypoints in the pinhole cameras ``K [V,3,3]`` with world-to-camera
    ``R [V,3,3]``, ``t [V,3]``. Returns ``points [T,3]``, ``keep [T]`` (became a map point),
    ``valid [O]`` (observation kept), ``error [O]`` (reprojection error in pixels),
    ``parallax [T]`` (degrees).
    """
    T = int(track.max()) + 1 if len(track) else 0
    points = np.full((T, 3), np.nan)
    keep = np.zeros(T, bool)
    parallax = np.zeros(T)
    valid = np.zeros(len(track), bool)
    error = np.full(len(track), np.inf)
    if T == 0:
        return {"points": points, "keep": keep, "valid": valid, "error": error, "parallax": parallax}
    order = np.argsort(track, kind="stable")
    sizes = np.bincount(track, minlength=T)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    Kinv = np.linalg.inv(K)
    centres = -np.einsum("vji,vj->vi", R, t)
    for L in np.unique(sizes[sizes >= min_track]):
        tids = np.flatnonzero(sizes == L)
        idx = order[starts[tids][:, None] + np.arange(L)[None, :]]  # [n, L] observation ids
        v = view[idx]
        Kl, Rl, tl, x = K[v], R[v], t[v], xy[idx].astype(np.float64)
        h = np.concatenate([x, np.ones(x.shape[:2] + (1,))], -1)
        xn = np.einsum("tlij,tlj->tli", Kinv[v], h)[..., :2]
        P = np.concatenate([Rl, tl[..., None]], -1)
        w = np.ones(idx.shape)
        for rnd in range(ROUNDS):
            X = _dlt(xn, P, w)
            good = np.isfinite(X).all(1)
            X = np.where(good[:, None], X, 0.0)
            X = _gauss_newton(X, Kl, Rl, tl, x, w)
            r, z, _, _ = _residuals(X, Kl, Rl, tl, x)
            err = np.linalg.norm(r, axis=-1)
            err = np.where(good[:, None] & np.isfinite(err) & (z > 0), err, np.inf)
            new = w > 0
            if last := (rnd == ROUNDS - 1):
                new &= err <= max_error
            else:  # drop the worst observation of each track above the threshold, then re-triangulate
                worst = np.argmax(np.where(new, err, -1.0), axis=1)
                rows = np.flatnonzero(err[np.arange(len(err)), worst] > max_error)
                new[rows, worst[rows]] = False
            # one observation per image and track: the one with the smallest error
            for a in range(L):
                for b in range(a + 1, L):
                    dup = new[:, a] & new[:, b] & (v[:, a] == v[:, b])
                    drop_b = dup & (err[:, b] >= err[:, a])
                    new[drop_b, b] = False
                    new[dup & ~drop_b, a] = False
            changed = not np.array_equal(new, w > 0)
            w = new.astype(np.float64)
            if not changed and (err[new] <= max_error).all():
                break
            if last:  # the point of the observations that are left
                X = _gauss_newton(X, Kl, Rl, tl, x, w)
                r, z, _, _ = _residuals(X, Kl, Rl, tl, x)
                err = np.where((z > 0) & (w > 0), np.linalg.norm(r, axis=-1), np.inf)
                w *= err <= max_error
        n_ok = (w > 0).sum(1)
        rays = X[:, None, :] - centres[v]
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True).clip(1e-12)
        cos = np.einsum("tai,tbi->tab", rays, rays)
        mask = (w[:, :, None] > 0) & (w[:, None, :] > 0)
        min_cos = np.where(mask, cos, 1.0).min((1, 2))
        par = np.degrees(np.arccos(np.clip(min_cos, -1, 1)))
        ok = (n_ok >= min_track) & (par >= min_parallax_deg) & np.isfinite(X).all(1)
        points[tids] = X
        keep[tids] = ok
        parallax[tids] = par
        valid[idx] = (w > 0) & ok[:, None]
        error[idx] = err
    return {"points": points, "keep": keep, "valid": valid, "error": error, "parallax": parallax}
