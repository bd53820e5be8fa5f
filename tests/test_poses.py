"""Geometry properties: conversions, algebra, distances, gradients, the roma bridge."""

from __future__ import annotations

import math

import numpy as np
import pytest
import roma
import torch
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from transcamp import poses as P

SETTINGS = settings(derandomize=True, max_examples=60, deadline=None)

vec4 = hnp.arrays(np.float64, 4, elements=st.floats(-1, 1, allow_nan=False, width=64))
vec3 = hnp.arrays(np.float64, 3, elements=st.floats(-10, 10, allow_nan=False, width=64))


def unit_quat(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    assume(n > 0.1)
    return v / n


def same_rotation(q1, q2, atol=1e-9) -> bool:
    return min(np.abs(q1 - q2).max(), np.abs(q1 + q2).max()) < atol


def rot_about(axis, angle, dtype=torch.float64) -> torch.Tensor:
    return P.axis_angle_to_quat(torch.as_tensor(axis, dtype=dtype), torch.as_tensor(angle, dtype=dtype))


@SETTINGS
@given(vec4)
def test_quat_matrix_round_trip(v):
    q = P.quat_canonical(unit_quat(v))
    R = P.quat_to_matrix(q)
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    q2 = P.matrix_to_quat(R)
    assert q2[0] >= 0
    assert same_rotation(q, q2, 1e-12)
    assert np.allclose(P.quat_to_matrix(q2), R, atol=1e-12)


@SETTINGS
@given(vec3, st.floats(-1e-6, 1e-6))
def test_matrix_to_quat_near_180(axis, delta):
    assume(np.linalg.norm(axis) > 0.1)
    q = rot_about(axis, math.pi + delta).numpy()
    q2 = P.matrix_to_quat(P.quat_to_matrix(q))
    assert np.linalg.norm(q2) == pytest.approx(1.0, abs=1e-12)
    assert same_rotation(q, q2, 1e-9)
    assert P.quat_angle(q, q2) < 1e-9


def test_matrix_to_quat_exact_half_turns():
    for R in (np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])):
        q = P.matrix_to_quat(R)
        assert np.allclose(P.quat_to_matrix(q), R, atol=1e-15)
        assert P.quat_angle(q, np.array([1.0, 0, 0, 0])) == pytest.approx(math.pi, abs=1e-12)


@SETTINGS
@given(vec4, vec3)
def test_inverse_and_composition(v, t):
    T = P.Pose(P.quat_canonical(unit_quat(v)), t)
    ident = T @ T.inverse()
    assert np.allclose(ident.q.numpy(), [1, 0, 0, 0], atol=1e-12)
    assert np.allclose(ident.t.numpy(), 0, atol=1e-12)
    assert np.allclose((T @ T).matrix().numpy(), T.matrix().numpy() @ T.matrix().numpy(), atol=1e-12)
    assert np.allclose(T.inverse().matrix().numpy(), np.linalg.inv(T.matrix().numpy()), atol=1e-10)


@SETTINGS
@given(vec4, vec3, vec4, vec3)
def test_relative_pose(v1, t1, v2, t2):
    Ti, Tj = P.Pose(unit_quat(v1), t1), P.Pose(unit_quat(v2), t2)
    Tij = P.relative_pose(Ti, Tj)
    expected = np.linalg.inv(Ti.matrix().numpy()) @ Tj.matrix().numpy()
    assert np.allclose(Tij.matrix().numpy(), expected, atol=1e-10)
    assert np.allclose((Ti @ Tij).matrix().numpy(), Tj.matrix().numpy(), atol=1e-10)
    q, t = P.relative_qt(Ti.q, Ti.t, Tj.q, Tj.t)
    assert same_rotation(q.numpy(), Tij.q.numpy(), 1e-12)
    assert np.allclose(t.numpy(), Tij.t.numpy(), atol=1e-10)


@SETTINGS
@given(vec4)
def test_canonical_is_sign_invariant(v):
    q = unit_quat(v)
    a, b = P.quat_canonical(q), P.quat_canonical(-q)
    assert np.array_equal(a, b)
    assert a[0] >= 0
    for w0 in ([0.0, 0.0, -0.6, 0.8], [0.0, 0.0, 0.0, -1.0]):
        w0 = np.array(w0)
        assert np.array_equal(P.quat_canonical(w0), P.quat_canonical(-w0))


@SETTINGS
@given(vec4, vec4)
def test_numpy_torch_float32_float64_agree(v1, v2):
    q1, q2 = unit_quat(v1), unit_quat(v2)
    ref = P.quat_angle(q1, q2)
    assert isinstance(ref, np.ndarray) and ref.dtype == np.float64
    for dtype, tol in ((torch.float64, 1e-12), (torch.float32, 1e-3)):
        a, b = torch.tensor(q1, dtype=dtype), torch.tensor(q2, dtype=dtype)
        got = P.quat_angle(a, b)
        assert got.dtype == dtype
        assert float(got) == pytest.approx(float(ref), abs=tol)
        R = P.quat_to_matrix(a)
        assert R.dtype == dtype
        assert np.allclose(R.double().numpy(), P.quat_to_matrix(q1), atol=10 * torch.finfo(dtype).eps)
        assert same_rotation(P.matrix_to_quat(R).double().numpy(), q1, 20 * torch.finfo(dtype).eps)


@pytest.mark.parametrize("dtype,tol_deg", [(torch.float64, 1e-10), (torch.float32, 1e-3)])
@pytest.mark.parametrize("angle_deg", [0.0, 1e-6, 1e-3, 0.5, 90.0, 179.0, 179.999, 180.0 - 1e-6, 180.0])
def test_distances_accurate_at_the_ends(angle_deg, dtype, tol_deg):
    gen = torch.Generator().manual_seed(int(angle_deg * 1000) % 1000)
    q0 = P.random_rotation_quat(8, gen, dtype=torch.float64)
    axis = torch.randn((8, 3), generator=gen, dtype=torch.float64)
    q1 = P.quat_multiply(q0, rot_about(axis, torch.full((8,), math.radians(angle_deg))))
    q0, q1 = q0.to(dtype), q1.to(dtype)
    rel_tol = max(tol_deg, angle_deg * (1e-9 if dtype == torch.float64 else 1e-5))
    expected = torch.full((8,), angle_deg, dtype=torch.float64)
    assert torch.allclose(P.quat_angle(q0, q1).double() * P.DEG, expected, atol=rel_tol)
    if dtype == torch.float64:
        got = P.rotation_angle(P.quat_to_matrix(q0), P.quat_to_matrix(q1)) * P.DEG
        assert torch.allclose(got, torch.full((8,), angle_deg, dtype=torch.float64), atol=1e-6)
        assert torch.allclose(P.rotation_distance(q0, q1), P.quat_angle(q0, q1))
        assert torch.allclose(P.rotation_distance(q0, -q1, "quat"), P.rotation_distance(q0, q1, "quat"))
        chordal = 2 * math.sqrt(2) * math.sin(math.radians(angle_deg) / 2)
        assert torch.allclose(P.rotation_distance(q0, q1, "chordal"),
                              torch.full((8,), chordal, dtype=torch.float64), atol=1e-9)


def test_equal_rotations_give_exact_zero():
    q = P.random_rotation_quat(16, torch.Generator().manual_seed(3))
    assert float(P.quat_angle(q, q).max()) < 1e-15
    assert float(P.rotation_distance(q, q, "chordal").max()) == 0.0


@pytest.mark.parametrize("kind", ["geodesic", "chordal", "quat"])
@pytest.mark.parametrize("angle_deg", [0.0, 1e-8, 30.0, 180.0])
def test_gradients_finite(kind, angle_deg):
    gen = torch.Generator().manual_seed(1)
    q0 = P.random_rotation_quat(4, gen)
    q1 = P.quat_multiply(q0, rot_about(torch.randn((4, 3), generator=gen, dtype=torch.float64),
                                       torch.full((4,), math.radians(angle_deg))))
    for dtype in (torch.float64, torch.float32):
        a = q0.to(dtype).clone().requires_grad_()
        b = q1.to(dtype).clone().requires_grad_()
        P.rotation_distance(a, b, kind).sum().backward()
        assert torch.isfinite(a.grad).all() and torch.isfinite(b.grad).all()
        a.grad = None
        P.quat_angle(a, b * 3.0).sum().backward()
        assert torch.isfinite(a.grad).all()
    R0 = P.quat_to_matrix(q0).requires_grad_()
    P.rotation_angle(R0, P.quat_to_matrix(q1)).sum().backward()
    assert torch.isfinite(R0.grad).all()


def test_roma_conversion_point_matches_roma():
    q = P.random_rotation_quat(64, torch.Generator().manual_seed(0))
    xyzw = P.to_roma_quat(q)
    assert torch.equal(xyzw[:, 3], q[:, 0]) and torch.equal(xyzw[:, :3], q[:, 1:])
    assert torch.allclose(roma.unitquat_to_rotmat(xyzw), P.quat_to_matrix(q), atol=1e-12)
    assert torch.equal(P.from_roma_quat(xyzw), q)
    back = P.from_roma_quat(roma.rotmat_to_unitquat(P.quat_to_matrix(q)))
    assert torch.allclose(P.quat_canonical(back), q, atol=1e-12)
    ours = P.quat_multiply(q[:32], q[32:])
    theirs = P.from_roma_quat(roma.quat_product(xyzw[:32], xyzw[32:]))
    assert torch.allclose(ours, theirs, atol=1e-12)


def test_from_matrix_3x4_and_4x4():
    gen = torch.Generator().manual_seed(2)
    q = P.random_rotation_quat(5, gen)
    t = torch.randn((5, 3), generator=gen, dtype=torch.float64)
    T = P.Pose(q, t).matrix()
    assert torch.equal(T[:, 3], torch.tensor([0, 0, 0, 1.0], dtype=torch.float64).expand(5, 4))
    for M in (T, T[:, :3], T.numpy(), T[:, :3].numpy(), T[0].numpy()):
        pose = P.Pose.from_matrix(M)
        n = 1 if M.ndim == 2 else 5
        assert torch.allclose(pose.q.reshape(n, 4), q[:n], atol=1e-12)
        assert torch.allclose(pose.t.reshape(n, 3), t[:n], atol=1e-12)
    with pytest.raises(ValueError):
        P.Pose.from_matrix(np.eye(3))


def test_from_world_to_camera():
    gen = torch.Generator().manual_seed(4)
    q = P.random_rotation_quat(3, gen)
    centre = torch.randn((3, 3), generator=gen, dtype=torch.float64)
    R_w2c = P.quat_to_matrix(P.quat_inverse(q))
    t_w2c = -(R_w2c @ centre.unsqueeze(-1)).squeeze(-1)
    pose = P.Pose.from_world_to_camera(P.quat_inverse(q), t_w2c)
    assert torch.allclose(pose.t, centre, atol=1e-12)
    assert torch.allclose(pose.q, q, atol=1e-12)


def test_orthonormalize_and_is_rotation():
    R = P.quat_to_matrix(P.random_rotation_quat(4, torch.Generator().manual_seed(5)))
    noisy = R + 1e-4 * torch.randn(R.shape, generator=torch.Generator().manual_seed(6), dtype=R.dtype)
    assert not P.is_rotation(noisy, tol=1e-6).any()
    fixed = P.orthonormalize(noisy)
    assert P.is_rotation(fixed, tol=1e-12).all()
    assert (P.rotation_angle(fixed, R) < 1e-3).all()
    assert not P.is_rotation(-R).any()


def test_intersect_rays_is_the_least_squares_point_and_flags_ill_posed_rays():
    """Against the stacked linear system ``(I - u u^T) c = (I - u u^T) o`` solved by lstsq, and the
    spread against the normal matrix's smallest eigenvalue."""
    rng = np.random.default_rng(3)
    centre = rng.normal(size=3)
    origins = centre + rng.normal(size=(6, 3)) * 2.0
    u = centre - origins + 0.05 * rng.normal(size=(6, 3))   # noisy rays towards the centre
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    w = np.array([1.0, 1, 1, 1, 0.5, 0])                       # the last ray does not count
    proj = [np.sqrt(wi) * (np.eye(3) - np.outer(ui, ui)) for ui, wi in zip(u, w)]
    want = np.linalg.lstsq(np.vstack(proj), np.concatenate([p @ o for p, o in zip(proj, origins)]), rcond=None)[0]
    point, spread, ok = P.intersect_rays(origins, u, w)
    assert ok and np.allclose(point, want, atol=1e-9)
    A = sum(wi * (np.eye(3) - np.outer(ui, ui)) for ui, wi in zip(u, w))
    lam = np.linalg.eigvalsh(A)
    assert lam[0] / w.sum() / 3 <= spread <= lam[0] / w.sum()   # det/e2 = l1 l2 l3 / (l1 l2 + l1 l3 + l2 l3)
    # two nearly parallel rays: spread about the squared sine / 2 between them
    v = np.array([[0.0, 0, 1], [np.sin(0.1), 0, np.cos(0.1)]])
    _, s2, _ = P.intersect_rays(np.array([[0.0, 0, 0], [-1.0, 0, 0]]), v, np.ones(2))
    assert s2 == pytest.approx((1 - np.cos(0.1)) / 2, rel=0.1)
    # parallel rays, one ray, and a point behind a ray are not ok: the weighted mean of the origins
    for dirs, weights in ((np.tile(u[:1], (6, 1)), np.ones(6)), (u, np.eye(6)[0]), (-u, np.ones(6))):
        point, spread, ok = P.intersect_rays(origins, dirs, weights)
        assert not ok and spread == 0
        assert np.allclose(point, (weights[:, None] * origins).sum(0) / weights.sum())
    batched = P.intersect_rays(torch.as_tensor(np.stack([origins, origins]), dtype=torch.float32),
                             torch.as_tensor(np.stack([u, u]), dtype=torch.float32), torch.ones(2, 6))
    assert batched[0].shape == (2, 3) and batched[1].shape == (2,) and batched[2].tolist() == [True, True]



def test_robust_ray_intersection_ignores_a_wrong_ray_and_one_behind():
    """``sigma``: seven rays through a point (0.2 deg of noise) and one wrong ray. The least-squares
    point is pulled off; the reweighted one lands within the noise. A ray that points away from the
    point makes the plain solution give up (not ok); the robust one drops that ray. With clean rays
    both agree."""
    rng = np.random.default_rng(5)
    centre = np.array([0.3, -0.2, 4.0])
    origins = rng.normal(size=(8, 3))
    u = centre - origins
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    u = u + rng.normal(size=u.shape) * np.radians(0.2)
    w = np.ones(8)
    clean, _, _ = P.intersect_rays(origins, u, w, sigma=np.radians(1.0))
    assert np.allclose(clean, P.intersect_rays(origins, u, w)[0], atol=0.02)
    wrong = u.copy()
    wrong[0] = np.array([1.0, 0.5, 1.0]) / 1.5                     # 40+ deg off
    plain, _, ok_plain = P.intersect_rays(origins, wrong, w)
    robust, _, ok = P.intersect_rays(origins, wrong, w, sigma=np.radians(1.0))
    assert ok_plain and ok and np.linalg.norm(plain - centre) > 0.1 and np.linalg.norm(robust - centre) < 0.05
    behind = u.copy()
    behind[1] = -behind[1]
    _, _, ok_plain = P.intersect_rays(origins, behind, w)
    robust, _, ok = P.intersect_rays(origins, behind, w, sigma=np.radians(1.0))
    assert not ok_plain and ok and np.linalg.norm(robust - centre) < 0.05


def test_matrix_to_quat_numpy_and_torch_paths_agree():
    """Numpy input is computed in numpy (matching's per-pair path), torch in torch: the same quaternions."""
    rng = np.random.default_rng(3)
    q = rng.normal(size=(200, 4))
    q[:3] = [[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]  # half turns: w = 0 exactly
    R = P.quat_to_matrix(torch.from_numpy(q)).numpy()
    a = P.matrix_to_quat(R)
    b = P.matrix_to_quat(torch.from_numpy(R)).numpy()
    assert isinstance(a, np.ndarray) and a.dtype == np.float64 and a.shape == (200, 4)
    assert np.allclose(a, b, atol=1e-14)
    assert (a[:, 0] >= 0).all()
    single = P.matrix_to_quat(R[5])
    assert single.shape == (4,) and np.allclose(single, b[5], atol=1e-14)
