"""Cameras of refinement: intrinsics and distortion of ``Frame`` applied to cached keypoints.

Keypoints live at feature resolution (``Keypoints.xy``); ``Frame.K`` and the OpenCV distortion
``(k1, k2, p1, p2[, k3])`` describe the image as stored. Every geometric step of refinement works
with *undistorted* keypoints at feature resolution: the original pixels (``original_xy``) are
undistorted with ``K`` and the distortion, then expressed in the ideal pinhole camera
``Keypoints.scaled_intrinsics(K)``. Errors are thus in feature pixels, and a pinhole model is exact.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from transcamp.errors import TransCampError
from transcamp.graph.features import Keypoints
from transcamp.poses import quat_to_matrix


def distortion_of(frame) -> np.ndarray | None:
    """The frame's OpenCV distortion coefficients as float64, or None when absent or all zero."""
    d = getattr(frame, "distortion", None)
    if d is None:
        return None
    d = np.asarray(d, dtype=np.float64).ravel()
    if d.size not in (4, 5, 8, 12, 14) or not np.isfinite(d).all():
        raise TransCampError(f"frame {frame.name}: distortion must be OpenCV's k1, k2, p1, p2[, k3, ...], "
                             f"got {d.tolist()}")
    return d if np.any(d != 0) else None


def require_intrinsics(frames: Sequence, what: str, option: str = "--refine") -> None:
    """Refinement needs ``Frame.K``: raise naming the first frame of ``what`` without it."""
    missing = [f.name for f in frames if getattr(f, "K", None) is None]
    if missing:
        raise TransCampError(f"{option}: {len(missing)} of {len(frames)} {what} frames have no intrinsics "
                             f"(e.g. {missing[0]}); geometric refinement needs the camera matrix of every image "
                             "(a dataset with intrinsics, or --intrinsics for localize)")
    for f in frames:
        K = np.asarray(f.K, dtype=np.float64)
        if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise TransCampError(f"{option}: frame {f.name} has an invalid camera matrix {K.tolist()}")


def undistorted(kp: Keypoints, K: np.ndarray, dist: np.ndarray | None) -> Keypoints:
    """``kp`` with its coordinates undistorted, in the pinhole camera ``kp.scaled_intrinsics(K)``."""
    if dist is None or len(kp) == 0:
        return kp
    K = np.asarray(K, dtype=np.float64)
    n = cv2.undistortPoints(kp.original_xy().reshape(-1, 1, 2).astype(np.float64), K, dist).reshape(-1, 2)
    Kf = kp.scaled_intrinsics(K)
    xy = n * np.array([Kf[0, 0], Kf[1, 1]]) + Kf[:2, 2] + n[:, 1:2] * np.array([Kf[0, 1], 0.0])
    return dataclasses.replace(kp, xy=xy.astype(np.float32))


@dataclass
class View:
    """A posed pinhole camera at feature resolution: ``x ~ K (R X + t)`` (world-to-camera ``R``, ``t``)."""

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray

    @classmethod
    def from_pose(cls, K_feat: np.ndarray, q: np.ndarray, centre: np.ndarray) -> View:
        """From a camera-to-world pose (w-first quaternion, camera centre)."""
        R_wc = np.asarray(quat_to_matrix(np.asarray(q, dtype=np.float64)), dtype=np.float64)
        return cls(np.asarray(K_feat, np.float64), R_wc.T, -R_wc.T @ np.asarray(centre, np.float64))

    @property
    def centre(self) -> np.ndarray:
        return -self.R.T @ self.t

    def project(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(xy [n,2], depth [n])`` of world points ``X [n,3]``."""
        Xc = X @ self.R.T + self.t
        z = Xc[:, 2]
        zs = np.where(np.abs(z) < 1e-12, 1e-12, z)
        uv = Xc[:, :2] / zs[:, None]
        return uv @ self.K[:2, :2].T + self.K[:2, 2], z


def camera_dict(K_feat: np.ndarray, size: tuple[int, int]) -> dict:
    """poselib's description of a pinhole camera (fx, fy, cx, cy; skew ignored)."""
    return {"model": "PINHOLE", "width": int(size[0]), "height": int(size[1]),
            "params": [float(K_feat[0, 0]), float(K_feat[1, 1]), float(K_feat[0, 2]), float(K_feat[1, 2])]}


def rotation_angle_deg(R1: np.ndarray, R2: np.ndarray) -> float:
    """Angle of ``R1^T R2`` in degrees."""
    c = (np.trace(R1.T @ R2) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
