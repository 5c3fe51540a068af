"""The height error a moving camera's dense pair shares over all its points (DESIGN §5).

A pair's points are triangulated from two bundle-adjusted poses. Their errors split in two:
the disparity noise of each pixel (eq. 5.3, independent from point to point: averaging
over a cell's points shrinks it) and the error of the two poses, which every point of the
pair shares: the relative pose scales and shifts the depths (σ_b, σ_θ of
:func:`lorna_geo.sfm.ba.relative_pose_sigmas`, already in ``DenseResult.sigma_z``), and the
reference camera's own position and tilt move the whole cloud (its marginal covariance).
The map must not average the shared part away (``PointCloud.sigma_common``,
``Dem.sigma_abs``); it moves a footprint's plane, not the relief above it.
"""

from __future__ import annotations

import logging

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lorna_geo.sfm.dense import DenseResult

F64 = NDArray[np.float64]
log = logging.getLogger(__name__)


def camera_height_sigma(pose_cov: ArrayLike, wTc: ArrayLike, xyz: ArrayLike) -> F64:
    """1-σ (m) of the height of world points ``xyz`` (N, 3) seen from a camera whose pose
    ``wTc`` (4, 4) has the marginal covariance ``pose_cov`` (6, 6; GTSAM order: rotation
    then translation, body frame), the points held fixed in the camera frame.

    A world rotation δθ = R·δω and a centre shift δc = R·δv move a point X by
    δθ × (X − c) + δc, so its height by (δθ × d)·e_z + δc_z with d = X − c: the row
    J = [Rᵀ(d_y, −d_x, 0), Rᵀe_z] per point, var = J·Σ·Jᵀ."""
    C = np.asarray(pose_cov, dtype=float)
    T = np.asarray(wTc, dtype=float)
    X = np.asarray(xyz, dtype=float).reshape(-1, 3)
    if C.shape != (6, 6) or T.shape != (4, 4):
        raise ValueError(f"camera_height_sigma: pose_cov must be (6, 6) and wTc (4, 4), got "
                         f"{C.shape} and {T.shape}")
    R = T[:3, :3]
    # J is linear in the lever's two components: J = A·(d_x, d_y, 1) with A (6, 3), so
    # var = (d_x, d_y, 1)·(Aᵀ·Σ·A)·(d_x, d_y, 1)ᵀ, a 3 × 3 form once and five products per
    # point (an (N, 6) J and einsum took ~0.4 s on a ×2 pair's 1 M points)
    A = np.zeros((6, 3))
    A[:3, 0] = -R[1, :]
    A[:3, 1] = R[0, :]
    A[3:, 2] = R[2, :]
    M = A.T @ C @ A
    dx = X[:, 0] - T[0, 3]
    dy = X[:, 1] - T[1, 3]
    # var = (M00·dx + 2M01·dy + 2M02)·dx + (M11·dy + 2M12)·dy + M22: the same products and
    # sums in the same order, in two arrays (each fresh one of a ×2 pair's ~1 M points is
    # 8 MB more to fault in and write)
    var = np.multiply(dx, M[0, 0])
    t = np.multiply(dy, 2.0 * M[0, 1])
    np.add(var, t, out=var)
    np.add(var, 2.0 * M[0, 2], out=var)
    np.multiply(var, dx, out=var)
    np.multiply(dy, M[1, 1], out=t)
    np.add(t, 2.0 * M[1, 2], out=t)
    np.multiply(t, dy, out=t)
    np.add(var, t, out=var)
    np.add(var, M[2, 2], out=var)
    np.maximum(var, 0.0, out=var)
    return np.sqrt(var, out=var)


def pair_shared_sigma(res: DenseResult, joint_cov: ArrayLike, wTc_a: ArrayLike,
                      wTc_b: ArrayLike, relative: bool = True) -> F64 | None:
    """The shared height error (N,) m of each point of ``res`` (a :func:`dense_pair` of
    poses ``wTc_a``, ``wTc_b``), from the pair's (12, 12) joint marginal (order X(a), X(b)):
    the relative-pose part of ``res.sigma_z`` along the ray's vertical, and the reference
    camera's own (:func:`camera_height_sigma`), as independent terms (their cross terms
    are left out); ``relative`` False leaves the relative-pose part out (a cloud whose
    per-point sigma already holds it: ``sfm.dense.sigma_model`` "disparity+pose"). None when
    the marginal is not finite (then the BA knew nothing)."""
    C = np.asarray(joint_cov, dtype=float)
    if C.shape != (12, 12) or not np.isfinite(C).all():
        return None
    k = 6 * int(res.ref)
    wTc_ref = np.asarray(wTc_b if res.ref else wTc_a, dtype=float)
    z = np.asarray(res.depth, dtype=float)
    if relative:  # max(σ_z² − σ_zd², 0), in place
        rel2 = np.square(res.sigma_z)
        np.subtract(rel2, np.square(res.sigma_z_disparity), out=rel2)
        np.maximum(rel2, 0.0, out=rel2)
    else:
        rel2 = np.zeros_like(z)
    # a depth error δz moves the point along its ray by δz / z of the ray, so its height
    # by (R·p_cam)_z · δz / z
    up = res.points_cam @ wTc_ref[2, :3]
    np.abs(up, out=up)
    np.divide(up, z, out=up)
    cam = camera_height_sigma(C[k:k + 6, k:k + 6], wTc_ref, res.cloud.xyz)
    if z.size and log.isEnabledFor(logging.DEBUG):  # two medians of ~1 M points: not for free
        log.debug("pair shared height error: relative poses %.3f m, reference camera %.3f m "
                  "(medians over %d points)", float(np.median(np.sqrt(rel2) * up)),
                  float(np.median(cam)), z.size)
    # sqrt(rel2·up·up + cam·cam), the same operations in place
    np.multiply(rel2, up, out=rel2)
    np.multiply(rel2, up, out=rel2)
    np.multiply(cam, cam, out=cam)
    np.add(rel2, cam, out=rel2)
    return np.sqrt(rel2, out=rel2)
