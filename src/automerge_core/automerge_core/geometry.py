"""SE(3) helpers on 4x4 numpy matrices, vectorized where it matters.

Conventions: ``T_a_b`` maps points from frame b into frame a
(p_a = T_a_b @ p_b); quaternions are (x, y, z, w) as in ROS and TUM.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

__all__ = [
    "make_T",
    "inv_T",
    "transform_points",
    "T_to_xyz_quat",
    "xyz_quat_to_T",
    "yaw_of",
    "rot_z",
    "principal_yaw",
]


def make_T(R: np.ndarray | None = None, t: ArrayLike | None = None) -> np.ndarray:
    """4x4 transform from a 3x3 rotation and a translation (any array-like of 3 numbers)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of one (4, 4) or a stack (..., 4, 4) of rigid transforms."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply T (4x4) to (N, 3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


def T_to_xyz_quat(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(xyz, quat_xyzw) of a 4x4 transform."""
    return T[:3, 3].copy(), Rotation.from_matrix(T[:3, :3]).as_quat()


def xyz_quat_to_T(xyz: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    """4x4 transform from a translation and a quaternion (x, y, z, w)."""
    return make_T(Rotation.from_quat(quat_xyzw).as_matrix(), xyz)


def yaw_of(T: np.ndarray) -> float:
    """Heading of the x axis of T in the xy-plane of its parent frame [rad]."""
    return float(np.arctan2(T[1, 0], T[0, 0]))


def rot_z(yaw_rad: float) -> np.ndarray:
    """3x3 rotation about z."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def principal_yaw(points: np.ndarray) -> float:
    """Direction [rad, in (-pi/2, pi/2]] of the largest horizontal spread of a cloud, or NaN.

    points: (N, >= 2) array; only x and y (the first two columns) count. The
    direction is that of the principal axis of their covariance, an axis, so
    defined up to 180 deg. NaN where it is undefined: fewer than 3 points, or a
    spread without a preferred direction (equal x and y variances and no
    covariance, e.g. all points in one place). A nearly isotropic spread still
    gets the direction its covariance has, however weak.
    """
    xy = np.asarray(points)[:, :2]
    if len(xy) < 3:
        return float("nan")
    d = xy - xy.mean(axis=0)
    cxx, cyy, cxy = (d[:, 0] ** 2).mean(), (d[:, 1] ** 2).mean(), (d[:, 0] * d[:, 1]).mean()
    if cxy == 0.0 and cxx == cyy:
        return float("nan")
    yaw = 0.5 * float(np.arctan2(2.0 * cxy, cxx - cyy))
    return yaw + np.pi if yaw <= -np.pi / 2 else yaw
