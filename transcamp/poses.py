"""Pose geometry: the one place for rotations, quaternions and rigid transforms.

Conventions (docs/design.md):

* A pose is **camera-to-world**: ``x_world = R @ x_cam + t``; ``t`` is the camera centre.
* Quaternions are **w-first** ``(w, x, y, z)`` everywhere in this package and in files.
  ``roma`` uses ``(x, y, z, w)``: convert only with :func:`to_roma_quat` / :func:`from_roma_quat`.
* The relative pose of frame ``j`` seen from frame ``i`` is ``T_ij = T_i^{-1} T_j``
  (rotation ``R_i^T R_j``, translation ``R_i^T (t_j - t_i)``). In world-to-camera rotations
  ``W = R^T`` this is the transpose of the paper's ``W_j W_i^{-1}``; the angle is the same.

Every function takes torch tensors (batched over leading dimensions, differentiable) or numpy
arrays (returned as numpy, computed in float64).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from transcamp.lazy_torch import torch

_EPS = 1e-12


def _numpy_compatible(fn):
    """Let a torch function accept numpy arrays: compute in float64 torch, return numpy."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if not any(isinstance(a, np.ndarray) for a in args):
            return fn(*args, **kwargs)
        targs = [torch.from_numpy(np.asarray(a, dtype=np.float64)) if isinstance(a, np.ndarray) else a
                 for a in args]
        out = fn(*targs, **kwargs)
        if isinstance(out, tuple):
            return tuple(o.numpy() if isinstance(o, torch.Tensor) else o for o in out)
        return out.numpy() if isinstance(out, torch.Tensor) else out

    return wrapper


# --------------------------------------------------------------------------- quaternions


def _array_module(x):
    """``(numpy, x as float64)`` for a numpy array, else ``(torch, x)``: the few small functions that
    matching calls once per image pair compute numpy in numpy, where torch's per-operation overhead
    cost more than the arithmetic (:func:`_numpy_compatible` converts everything else)."""
    if isinstance(x, np.ndarray):
        return np, np.asarray(x, dtype=np.float64)
    return torch, x


def quat_normalize(q):
    """Unit quaternion of the same direction (raises nothing; zero stays near zero); torch or numpy."""
    xp, q = _array_module(q)
    if xp is np:
        return q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), _EPS)
    return q / q.norm(dim=-1, keepdim=True).clamp_min(_EPS)


def quat_canonical(q):
    """Hemisphere canonicalisation: flip sign so that ``w >= 0``; torch or numpy.

    For ``w == 0`` exactly, the first non-zero of ``(x, y, z)`` is made positive, so that
    ``q`` and ``-q`` always map to the same quaternion.
    """
    xp, q = _array_module(q)
    sign = xp.sign(q[..., 0])
    for k in (1, 2, 3):
        sign = xp.where(sign == 0, xp.sign(q[..., k]), sign)
    sign = xp.where(sign == 0, xp.ones_like(sign), sign)
    return q * sign[..., None]


def _hamilton(a, b):
    """The four components of the Hamilton product ``a * b``, of tensors or arrays (TorchScript-able)."""
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def quat_multiply_tensor(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``a * b`` (rotation ``b`` first, then ``a``) of tensors; TorchScript-able,
    so the network uses it directly (:func:`quat_multiply` also takes numpy arrays)."""
    return torch.stack(_hamilton(a, b), dim=-1)


def quat_multiply(a, b):
    """Hamilton product ``a * b``; torch, or numpy (float64, computed in numpy: the readers call it)."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.stack(_hamilton(np.asarray(a, np.float64), np.asarray(b, np.float64)), -1)
    return quat_multiply_tensor(a, b)


def quat_inverse(q):
    """Inverse quaternion (conjugate divided by the squared norm); torch or numpy."""
    xp, q = _array_module(q)
    if xp is np:
        return q * np.array([1.0, -1.0, -1.0, -1.0]) / np.maximum((q * q).sum(-1, keepdims=True), _EPS)
    conj = q * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=q.dtype, device=q.device)
    return conj / (q * q).sum(-1, keepdim=True).clamp_min(_EPS)


def quat_to_matrix(q):
    """Rotation matrix ``[..., 3, 3]`` of a (not necessarily unit) quaternion ``[..., 4]``; torch or numpy."""
    xp, q = _array_module(q)
    u = quat_normalize(q)
    w, x, y, z = u[..., 0], u[..., 1], u[..., 2], u[..., 3]
    return xp.stack(
        (
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ),
        -1,
    ).reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(R):
    """Unit quaternion (w >= 0) of a rotation matrix, by Shepperd's method; torch or numpy.

    Of the four algebraically equivalent formulas the one with the largest pivot is used, which
    keeps the result accurate near 180 degrees where ``w`` vanishes. Numpy is computed in numpy
    (float64): matching converts one matrix per image pair, where going through torch cost 1.8 ms
    a call.
    """
    xp, m = _array_module(R)
    stack = xp.stack
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    # candidates, each proportional to q with the largest component of that row squared
    cand = stack(
        (
            stack((1 + trace, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                   m[..., 1, 0] - m[..., 0, 1]), -1),
            stack((m[..., 2, 1] - m[..., 1, 2], 1 + m00 - m11 - m22, m[..., 0, 1] + m[..., 1, 0],
                   m[..., 0, 2] + m[..., 2, 0]), -1),
            stack((m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 - m00 + m11 - m22,
                   m[..., 1, 2] + m[..., 2, 1]), -1),
            stack((m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1],
                   1 - m00 - m11 + m22), -1),
        ),
        -2,
    )
    pivots = stack((1 + trace, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22), -1)
    best = pivots.argmax(-1)[..., None, None]
    if xp is np:
        q = np.take_along_axis(cand, np.broadcast_to(best, best.shape[:-1] + (4,)), -2)[..., 0, :]
    else:
        q = torch.gather(cand, -2, best.expand(best.shape[:-2] + (1, 4))).squeeze(-2)
    return quat_canonical(quat_normalize(q))


def to_roma_quat(q_wxyz: torch.Tensor) -> torch.Tensor:
    """w-first -> roma's x, y, z, w order. The only conversion point in the package."""
    return torch.cat((q_wxyz[..., 1:], q_wxyz[..., :1]), dim=-1)


def from_roma_quat(q_xyzw: torch.Tensor) -> torch.Tensor:
    """roma's x, y, z, w -> w-first."""
    return torch.cat((q_xyzw[..., 3:], q_xyzw[..., :3]), dim=-1)


# --------------------------------------------------------------------------- distances


def _safe_norm(x: torch.Tensor, dims) -> torch.Tensor:
    """Euclidean norm over ``dims``: exact value (0 at 0) and a finite (zero) gradient at 0."""
    sq = (x * x).sum(dims)
    nonzero = sq > 0
    root = torch.sqrt(torch.where(nonzero, sq, torch.ones_like(sq)))
    return torch.where(nonzero, root, torch.zeros_like(sq))


@_numpy_compatible
def quat_angle(q1: torch.Tensor, q2: torch.Tensor) -> torch.Tensor:
    """Geodesic angle (radians, in [0, pi]) between the rotations of two quaternions.

    Computed as ``2 atan2(|vec(q1^-1 q2)|, |w(q1^-1 q2)|)``, accurate near 0 and near 180 degrees
    (unlike ``2 acos|<q1,q2>|`` or the trace formula), sign-invariant, exactly 0 for equal
    rotations, and with finite gradients everywhere (a zero subgradient at exactly zero angle).
    """
    rel = quat_multiply(quat_inverse(quat_normalize(q1)), quat_normalize(q2))
    vec = _safe_norm(rel[..., 1:], -1)
    return 2.0 * torch.atan2(vec, rel[..., 0].abs())


@_numpy_compatible
def rotation_angle(R1: torch.Tensor, R2: torch.Tensor) -> torch.Tensor:
    """Geodesic angle (radians) between rotation matrices: the angle of ``R1^T R2``.

    Uses ``atan2(|axis part|, cos part)`` of the relative rotation, stable at 0 and 180 degrees.
    """
    rel = R1.transpose(-1, -2) @ R2
    cos = (rel[..., 0, 0] + rel[..., 1, 1] + rel[..., 2, 2] - 1.0) / 2.0
    skew = torch.stack(
        (rel[..., 2, 1] - rel[..., 1, 2], rel[..., 0, 2] - rel[..., 2, 0], rel[..., 1, 0] - rel[..., 0, 1]), -1
    )
    sin = _safe_norm(skew, -1) / 2.0
    angle = torch.atan2(sin, cos)
    # near 180 degrees the skew part vanishes; fall back to the quaternion form there
    near_pi = cos < -0.99
    if bool(near_pi.any()):
        angle = torch.where(near_pi, quat_angle(matrix_to_quat(R1), matrix_to_quat(R2)), angle)
    return angle


@_numpy_compatible
def rotation_distance(q1: torch.Tensor, q2: torch.Tensor, kind: str = "geodesic") -> torch.Tensor:
    """Rotation distance used by the loss.

    ``geodesic``: angle in radians; ``chordal``: Frobenius norm ``|R1 - R2|``;
    ``quat``: ``min(|q1 - q2|, |q1 + q2|)`` of unit quaternions (PoseNet-style, sign-invariant).
    """
    if kind == "geodesic":
        return quat_angle(q1, q2)
    if kind == "chordal":
        diff = quat_to_matrix(q1) - quat_to_matrix(q2)
        return _safe_norm(diff, (-1, -2))
    if kind == "quat":
        a, b = quat_normalize(q1), quat_normalize(q2)
        return torch.minimum((a - b).norm(dim=-1), (a + b).norm(dim=-1))
    raise ValueError(f"unknown rotation distance {kind!r}: use geodesic, chordal or quat")


@_numpy_compatible
def center_distance(t1: torch.Tensor, t2: torch.Tensor) -> torch.Tensor:
    """Distance between camera centres of camera-to-world translations."""
    return (t1 - t2).norm(dim=-1)


def intersect_rays_tensor(origins: torch.Tensor, directions: torch.Tensor, weights: torch.Tensor,
                          sigma: float = 0.0, iterations: int = 3) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Least-squares point nearest to weighted rays ``origins [...,k,3] + s directions``.

    Returns ``(point [...,3], spread [...], ok [...])``. The point minimises
    ``sum_j w_j |(I - u_j u_j^T)(c - o_j)|^2`` (``u_j`` the unit directions), solved in closed
    form with the adjugate of the 3x3 normal matrix ``A`` (so that TorchScript and ONNX export
    take it). ``spread`` is ``det(A) / (e2(A) sum_j w_j)``, ``e2`` the sum of ``A``'s principal 2x2
    minors: about its smallest eigenvalue per unit weight, the mean squared sine between the rays
    and their common axis (0 for parallel rays). ``ok``: total weight >= 2, ``spread > 1e-6``,
    and the point in front of every weighted ray (positive depth). Where not ok the point is the
    weighted mean of the origins. TorchScript-able; :func:`intersect_rays` takes numpy too.

    ``sigma > 0`` (radians) makes it robust to wrong rays: ``iterations`` rounds of reweighting,
    each ray's weight times the Cauchy factor ``1 / (1 + (a_j / sigma)^2)`` of its angular residual
    ``a_j`` (the sine of the angle between the ray and the direction from its origin to the
    point), and zero for a ray that points away from the point. The reweighted rays then decide
    ``ok``, so one ray behind no longer throws the point away.
    """
    eps = 1e-12  # (a local: TorchScript does not read module constants)
    u = directions / (directions * directions).sum(-1, keepdim=True).sqrt().clamp_min(eps)
    w0 = weights.to(origins.dtype)
    eye = torch.eye(3, dtype=origins.dtype, device=origins.device)
    perp = eye - u.unsqueeze(-1) * u.unsqueeze(-2)
    w = w0
    point, det, e2, total = _ray_solve(origins, perp, w, eps)
    for _ in range(iterations if sigma > 0.0 else 0):
        offset = point.unsqueeze(-2) - origins
        depth = (offset * u).sum(-1)
        residual = (perp @ offset.unsqueeze(-1)).squeeze(-1)
        sine = (residual * residual).sum(-1).sqrt() / (offset * offset).sum(-1).sqrt().clamp_min(eps)
        w = torch.where(depth > 0, w0 / (1.0 + (sine / sigma) ** 2), torch.zeros_like(w0))
        # rescaled to the rays' own total: the point and the spread do not change, the 3x3 solve
        # stays well scaled in float32 when every ray disagrees with the point
        w = w * (w0.sum(-1, keepdim=True) / w.sum(-1, keepdim=True).clamp_min(eps))
        point, det, e2, total = _ray_solve(origins, perp, w, eps)
    spread = det / (e2 * total).clamp_min(eps)
    depth = ((point.unsqueeze(-2) - origins) * u).sum(-1)
    ok = (total >= 2.0) & (spread > 1e-6) & ((depth > 0) | (w <= 0)).all(-1)
    mean = (w0.unsqueeze(-1) * origins).sum(-2) / w0.sum(-1).clamp_min(eps).unsqueeze(-1)
    return torch.where(ok.unsqueeze(-1), point, mean), torch.where(ok, spread, torch.zeros_like(spread)), ok


def _ray_solve(origins: torch.Tensor, perp: torch.Tensor, w: torch.Tensor,
               eps: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The weighted least-squares point of :func:`intersect_rays_tensor`, ``det A``, ``e2(A)`` and the total weight."""
    proj = w[..., None, None] * perp
    A = proj.sum(-3)
    b = (proj @ origins.unsqueeze(-1)).squeeze(-1).sum(-2)
    r0, r1, r2 = A[..., 0, :], A[..., 1, :], A[..., 2, :]
    adj = torch.stack((torch.cross(r1, r2, dim=-1), torch.cross(r2, r0, dim=-1), torch.cross(r0, r1, dim=-1)), -2)
    det = (r0 * adj[..., 0, :]).sum(-1)
    e2 = adj[..., 0, 0] + adj[..., 1, 1] + adj[..., 2, 2]
    safe = torch.where(det.abs() > eps, det, torch.ones_like(det))
    point = (adj.transpose(-1, -2) @ b.unsqueeze(-1)).squeeze(-1) / safe.unsqueeze(-1)
    return point, det, e2, w.sum(-1)


intersect_rays = _numpy_compatible(intersect_rays_tensor)


# --------------------------------------------------------------------------- matrices


def orthonormalize(R):
    """Nearest rotation matrix (SVD projection onto SO(3)); for slightly drifted file matrices; torch
    or numpy (the readers call it once per pose file, in numpy)."""
    xp, R = _array_module(R)
    U, _, Vh = xp.linalg.svd(R)
    d = xp.sign(xp.linalg.det(U @ Vh))
    one = xp.ones_like(d)
    return (U * xp.stack((one, one, d), -1)[..., None, :]) @ Vh  # U @ diag(1, 1, d) @ Vh


@_numpy_compatible
def qt_to_matrix(q: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """4x4 homogeneous matrix ``[..., 4, 4]`` from a quaternion and a translation."""
    T = torch.zeros(q.shape[:-1] + (4, 4), dtype=q.dtype, device=q.device)
    T[..., :3, :3] = quat_to_matrix(q)
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


@_numpy_compatible
def matrix_to_qt(T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(quaternion w >= 0, translation) from a 4x4 or 3x4 matrix ``[..., 3|4, 4]``."""
    if T.shape[-1] != 4 or T.shape[-2] not in (3, 4):
        raise ValueError(f"expected a [..., 3, 4] or [..., 4, 4] matrix, got shape {tuple(T.shape)}")
    return matrix_to_quat(T[..., :3, :3]), T[..., :3, 3].clone()


def is_rotation(R, tol: float = 1e-3):
    """Whether each ``[..., 3, 3]`` matrix is a rotation to ``tol`` (orthonormal, det +1); torch or numpy."""
    xp, R = _array_module(R)
    if xp is np:
        ortho = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max((-1, -2)) < tol
        return ortho & (np.abs(np.linalg.det(R) - 1) < tol)
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    ortho = (R.transpose(-1, -2) @ R - eye).abs().amax((-1, -2)) < tol
    return ortho & ((torch.linalg.det(R) - 1).abs() < tol)


# --------------------------------------------------------------------------- the pose type


@dataclass
class Pose:
    """Batched camera-to-world poses: ``q [..., 4]`` (w-first, unit, w >= 0) and ``t [..., 3]``."""

    q: torch.Tensor
    t: torch.Tensor

    def __post_init__(self) -> None:
        if isinstance(self.q, np.ndarray):
            self.q = torch.from_numpy(np.asarray(self.q, dtype=np.float64))
        if isinstance(self.t, np.ndarray):
            self.t = torch.from_numpy(np.asarray(self.t, dtype=np.float64))
        if self.q.shape[-1] != 4 or self.t.shape[-1] != 3 or self.q.shape[:-1] != self.t.shape[:-1]:
            raise ValueError(f"Pose needs q [...,4] and t [...,3], got {tuple(self.q.shape)}, "
                             f"{tuple(self.t.shape)}")

    # construction ---------------------------------------------------------
    @classmethod
    def from_matrix(cls, T) -> "Pose":
        """From 4x4 or 3x4 camera-to-world matrices (torch or numpy)."""
        T = torch.from_numpy(np.asarray(T, dtype=np.float64)) if isinstance(T, np.ndarray) else T
        q, t = matrix_to_qt(T)
        return cls(q, t)

    @classmethod
    def from_world_to_camera(cls, q_w2c, t_w2c) -> "Pose":
        """From a world-to-camera quaternion and translation (``x_cam = R x_world + t``)."""
        return cls(q_w2c, t_w2c).inverse()

    @classmethod
    def identity(cls, shape: tuple[int, ...] = (), dtype=None) -> "Pose":
        dtype = torch.float64 if dtype is None else dtype
        q = torch.zeros(shape + (4,), dtype=dtype)
        q[..., 0] = 1.0
        return cls(q, torch.zeros(shape + (3,), dtype=dtype))

    # conversion -----------------------------------------------------------
    @property
    def R(self) -> torch.Tensor:
        return quat_to_matrix(self.q)

    @property
    def center(self) -> torch.Tensor:
        """Camera centre in world coordinates (equals ``t`` for camera-to-world poses)."""
        return self.t

    def matrix(self) -> torch.Tensor:
        """4x4 camera-to-world matrices."""
        return qt_to_matrix(self.q, self.t)

    def matrix3x4(self) -> torch.Tensor:
        return self.matrix()[..., :3, :]

    def vector(self) -> torch.Tensor:
        """The 7-d pose vector ``(qw, qx, qy, qz, tx, ty, tz)`` used as the node pose part."""
        return torch.cat((self.q, self.t), dim=-1)

    @classmethod
    def from_vector(cls, v: torch.Tensor) -> "Pose":
        return cls(quat_canonical(quat_normalize(v[..., :4])), v[..., 4:7])

    # algebra --------------------------------------------------------------
    def inverse(self) -> "Pose":
        qi = quat_inverse(quat_normalize(self.q))
        ti = -(quat_to_matrix(qi) @ self.t.unsqueeze(-1)).squeeze(-1)
        return Pose(quat_canonical(qi), ti)

    def __matmul__(self, other: "Pose") -> "Pose":
        """Composition ``self * other`` (apply ``other`` first)."""
        q = quat_canonical(quat_normalize(quat_multiply(self.q, other.q)))
        t = (self.R @ other.t.unsqueeze(-1)).squeeze(-1) + self.t
        return Pose(q, t)

    def transform_points(self, x: torch.Tensor) -> torch.Tensor:
        """Apply the pose to points ``[..., 3]`` (camera -> world for camera-to-world poses)."""
        return (self.R @ x.unsqueeze(-1)).squeeze(-1) + self.t

    def __getitem__(self, idx) -> "Pose":
        return Pose(self.q[idx], self.t[idx])

    def __len__(self) -> int:
        return self.q.shape[0]

    def to(self, *args, **kwargs) -> "Pose":
        return Pose(self.q.to(*args, **kwargs), self.t.to(*args, **kwargs))

    def numpy(self) -> tuple[np.ndarray, np.ndarray]:
        return self.q.detach().cpu().numpy(), self.t.detach().cpu().numpy()


def relative_pose(Ti: Pose, Tj: Pose) -> Pose:
    """``T_ij = T_i^{-1} T_j``: pose of frame j in the camera frame of i."""
    return Ti.inverse() @ Tj


def relative_qt(qi: torch.Tensor, ti: torch.Tensor, qj: torch.Tensor, tj: torch.Tensor):
    """Differentiable relative rotation ``q_i^-1 q_j`` and translation ``R_i^T (t_j - t_i)``.

    Works on unnormalised network outputs (normalises internally) and broadcasts, e.g. with
    ``qi[:, :, None]`` and ``qj[:, None, :]`` for all pairs of a window.
    """
    qi_inv = quat_inverse(quat_normalize(qi))
    q = quat_multiply(qi_inv, quat_normalize(qj))
    t = (quat_to_matrix(qi_inv) @ (tj - ti).unsqueeze(-1)).squeeze(-1)
    return q, t


def random_rotation_quat(n: int, generator: torch.Generator | None = None, dtype=None) -> torch.Tensor:
    """Uniformly random unit quaternions (w >= 0), by normalising 4-d Gaussian samples (float64 by default)."""
    q = torch.randn((n, 4), generator=generator, dtype=torch.float64 if dtype is None else dtype)
    return quat_canonical(quat_normalize(q))


def axis_angle_to_quat(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Quaternion of a rotation by ``angle`` (radians) around ``axis`` (normalised here)."""
    axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    half = angle.unsqueeze(-1) / 2
    return torch.cat((torch.cos(half), torch.sin(half) * axis), dim=-1)


def perturb_poses(q: np.ndarray, t: np.ndarray, t_sigma: float, deg: float,
                  seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Poses ``q [M,4]``, ``t [M,3]`` moved by Gaussian noise of ``t_sigma`` per axis and rotated by
    exactly ``deg`` degrees about random axes (a stand-in for a regressor's prior; numpy float64)."""
    g = torch.Generator().manual_seed(int(seed))
    q = torch.as_tensor(np.asarray(q, np.float64))
    t = torch.as_tensor(np.asarray(t, np.float64))
    noise = torch.randn(t.shape, generator=g, dtype=torch.float64) * float(t_sigma)
    axis = torch.randn(t.shape, generator=g, dtype=torch.float64)
    dq = axis_angle_to_quat(axis, torch.full(t.shape[:1], math.radians(deg), dtype=torch.float64))
    return quat_canonical(quat_multiply_tensor(q, dq)).numpy(), (t + noise).numpy()


def quat_slerp(q0: np.ndarray, q1: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Spherical interpolation of unit quaternions ``[N, 4]`` (shortest arc) at ``alpha [N]``:
    0 gives ``q0``, 1 gives ``q1``; outside [0, 1] it extrapolates along the same arc."""
    dot = np.sum(q0 * q1, -1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.abs(dot).clip(max=1.0)
    theta = np.arccos(dot)
    small = theta < 1e-8
    sin = np.where(small, 1.0, np.sin(theta))
    w0 = np.where(small, 1.0 - alpha, np.sin((1.0 - alpha) * theta) / sin)
    w1 = np.where(small, alpha, np.sin(alpha * theta) / sin)
    return quat_normalize(w0[:, None] * q0 + w1[:, None] * q1)


DEG = 180.0 / math.pi
