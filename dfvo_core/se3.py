"""Rigid transforms in SE(3) as 4x4 float64 arrays.

Convention (used everywhere in dfvo): ``T_a_b`` maps points expressed in frame *b* into frame *a*,
``X_a = T_a_b @ X_b``. So ``T_w_cur`` is the camera-to-world pose of the current frame and
``T_ref_cur`` maps current-camera points into the reference camera (what OpenCV's
``recoverPose(E, pts_cur, pts_ref)`` returns). Poses chain as ``T_w_cur = T_w_ref @ T_ref_cur``.
Cameras are x right, y down, z forward.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from dfvo_core.errors import InvalidInputError

__all__ = [
    "is_se3",
    "relative_se3",
    "se3_from_rt",
    "se3_inverse",
    "skew",
    "so3_angle_deg",
    "so3_angle_rad",
]

F64 = NDArray[np.float64]


def skew(v: NDArray[np.floating]) -> F64:
    """(3,3) ``[v]×``: ``skew(v) @ u == np.cross(v, u)``."""
    x, y, z = (float(c) for c in np.ravel(v))
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def se3_from_rt(R: NDArray[np.floating], t: NDArray[np.floating]) -> F64:
    """Build a 4x4 transform from a 3x3 rotation and a translation of 3 elements."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def se3_inverse(T: NDArray[np.floating]) -> F64:
    """Inverse of a rigid transform: ``T_b_a`` from ``T_a_b`` ((4,4), or a stack (...,4,4))."""
    R_t = np.swapaxes(T[..., :3, :3], -1, -2)
    inv = np.broadcast_to(np.eye(4), T.shape).copy()
    inv[..., :3, :3] = R_t
    inv[..., :3, 3] = -np.einsum("...ij,...j->...i", R_t, T[..., :3, 3])
    return inv


def relative_se3(T_w_a: NDArray[np.floating], T_w_b: NDArray[np.floating]) -> F64:
    """``T_a_b`` from two poses in a common world frame: ``T_w_a @ relative_se3(T_w_a, T_w_b) == T_w_b``."""
    return se3_inverse(T_w_a) @ np.asarray(T_w_b, dtype=np.float64)


def so3_angle_rad(R: NDArray[np.floating]) -> float:
    """Rotation angle of a rotation matrix (or of the rotation block of a 4x4), in radians."""
    c = (float(np.trace(R[:3, :3])) - 1.0) / 2.0
    return float(np.arccos(min(1.0, max(-1.0, c))))


def so3_angle_deg(R: NDArray[np.floating]) -> float:
    """Rotation angle in degrees; see :func:`so3_angle_rad`."""
    return float(np.degrees(so3_angle_rad(R)))


def is_se3(T: NDArray[np.floating], atol: float = 1e-6) -> bool:
    """True when ``T`` is a finite 4x4 rigid transform (orthonormal rotation, det +1, last row 0 0 0 1)."""
    T = np.asarray(T)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return bool(
        np.allclose(R.T @ R, np.eye(3), atol=atol)
        and abs(np.linalg.det(R) - 1.0) < atol
        and np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=atol)
    )


def check_se3(T: NDArray[np.floating], name: str) -> F64:
    """Return ``T`` as float64 or raise :class:`InvalidInputError` naming the argument."""
    if not is_se3(T, atol=1e-4):
        raise InvalidInputError(f"{name} must be a finite 4x4 rigid transform")
    return np.asarray(T, dtype=np.float64)
