"""Rigid-body pose helpers (DESIGN §3).

Poses are 4×4 homogeneous matrices named after what they map: ``wTc`` takes a point from
the camera frame to the world frame (``p_w = wTc @ p_c``), ``cTw`` the other way.
World frame: local ENU (x east, y north, z up), metres. Camera frame: OpenCV optical
(x right, y down, z forward); a nadir camera looks along world −z.
Quaternions are stored as (x, y, z, w), Hamilton convention, as in ``frames.csv``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]

# Nadir camera with yaw 0: image x along world east, image y along world south,
# optical axis straight down.
R_NADIR: F64 = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])


def make_pose(R: ArrayLike, t: ArrayLike) -> F64:
    """4×4 pose from a rotation (3, 3) and translation (3,)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=float)
    T[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return T


def compose(aTb: ArrayLike, bTc: ArrayLike) -> F64:
    """aTc = aTb · bTc (both 4×4)."""
    return np.asarray(aTb, dtype=float) @ np.asarray(bTc, dtype=float)


def inverse(aTb: ArrayLike) -> F64:
    """bTa for a rigid 4×4 pose (uses Rᵀ, not a general matrix inverse)."""
    T = np.asarray(aTb, dtype=float)
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def cTw_from_wTc(wTc: ArrayLike) -> F64:
    """World→camera pose from a camera→world pose."""
    return inverse(wTc)


def wTc_from_cTw(cTw: ArrayLike) -> F64:
    """Camera→world pose from a world→camera pose."""
    return inverse(cTw)


def transform_points(aTb: ArrayLike, p_b: ArrayLike) -> F64:
    """Points (N, 3) in frame b → frame a."""
    T = np.asarray(aTb, dtype=float)
    p = np.asarray(p_b, dtype=float).reshape(-1, 3)
    return p @ T[:3, :3].T + T[:3, 3]


def quat_to_matrix(q_xyzw: ArrayLike) -> F64:
    """Rotation matrix (3, 3) from a quaternion (x, y, z, w); the quaternion is normalised."""
    q = np.asarray(q_xyzw, dtype=float).reshape(4)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n == 0.0:
        raise ValueError(f"quaternion {q.tolist()} has no direction (norm {n})")
    x, y, z, w = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(R: ArrayLike) -> F64:
    """Quaternion (x, y, z, w) with w ≥ 0 from a rotation matrix (Shepperd's method)."""
    m = np.asarray(R, dtype=float).reshape(3, 3)
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array(
            [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
        )
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = np.array(
            [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
        )
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = np.array(
            [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
        )
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = np.array(
            [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
        )
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def pose_from_tq(t: ArrayLike, q_xyzw: ArrayLike) -> F64:
    """4×4 pose from translation (3,) and quaternion (x, y, z, w)."""
    return make_pose(quat_to_matrix(q_xyzw), t)


def pose_to_tq(T: ArrayLike) -> tuple[F64, F64]:
    """(translation (3,), quaternion (x, y, z, w)) of a 4×4 pose."""
    T = np.asarray(T, dtype=float)
    return T[:3, 3].copy(), matrix_to_quat(T[:3, :3])


def rot_z(yaw: float) -> F64:
    """Rotation (3, 3) by ``yaw`` radians about +z (counter-clockwise seen from above)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def nadir_wTc(position: ArrayLike, yaw: float = 0.0) -> F64:
    """Pose of a camera looking straight down from ``position`` (ENU, m), heading ``yaw``
    (rad, about world +z; 0 = image x axis towards east)."""
    return make_pose(rot_z(yaw) @ R_NADIR, position)


def rotation_angle_deg(R: ArrayLike) -> float:
    """Angle (deg) of a rotation matrix, robust near 0 and 180°."""
    m = np.asarray(R, dtype=float)
    c = np.clip((np.trace(m) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(c)))


def relative_rotation_error_deg(R_a: ArrayLike, R_b: ArrayLike) -> float:
    """Angle (deg) of R_aᵀ·R_b: the rotation between two orientations."""
    return rotation_angle_deg(np.asarray(R_a).T @ np.asarray(R_b))


def skew(v: ArrayLike) -> F64:
    """Cross-product matrix [v]× of a 3-vector."""
    x, y, z = np.asarray(v, dtype=float).reshape(3)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def so3_exp(w: ArrayLike) -> F64:
    """Rotation matrix of an axis-angle vector (rad), Rodrigues' formula."""
    w = np.asarray(w, dtype=float).reshape(3)
    th = np.linalg.norm(w)
    if th < 1e-12:
        return np.eye(3) + skew(w)
    K = skew(w / th)
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def is_rotation(R: ArrayLike, tol: float = 1e-6) -> bool:
    """True if R is orthonormal with determinant +1 to ``tol``."""
    m = np.asarray(R, dtype=float)
    return bool(
        m.shape == (3, 3)
        and np.allclose(m.T @ m, np.eye(3), atol=tol)
        and abs(np.linalg.det(m) - 1.0) < tol
    )
