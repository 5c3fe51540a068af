"""Terrain-relative navigation near the ground: how far the navigation estimate drifted
since a reference rig image, measured on the images themselves.

Over a verified site the map holds the rig frames of the verification hover, in the frame
of the navigation estimate of that moment. The estimate keeps drifting (VIO/EKF random
walk) while the vehicle hovers, descends and lands, so later frames — and the touchdown
point the autopilot flies to — would be displaced from that map by the drift since then.
:func:`ground_shift` warps the reference image into the current view through the ground
plane with the *estimated* poses (``cv2.warpPerspective``) and measures what is left with
``cv2.phaseCorrelate``: that residual is the drift since the reference, as a horizontal
world displacement. Shapes: images (H, W) uint8 grey; poses 4×4 ``wTc`` (DESIGN §3).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray

from lorna_geo.core.camera import Camera
from lorna_geo.core.poses import inverse
from lorna_geo.sfm.config import FeatureConfig
from lorna_geo.sfm.features import match_pair

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class GroundShift:
    """delta_xy: world (ENU) displacement (m) to add to a position in the reference's
    estimated frame to express it in the current estimated frame; response: phase
    correlation peak (0–1, higher = sharper); ok: response above the acceptance level."""

    delta_xy: F64
    response: float
    ok: bool


@lru_cache(maxsize=4)
def _hanning(width: int, height: int) -> NDArray[np.float32]:
    """The correlation window of one image size (the rig's size does not change)."""
    return cv2.createHanningWindow((width, height), cv2.CV_32F)


def ground_homography(camera: Camera, wTc: F64, ground_z: float) -> F64:
    """3×3 homography from world plane points (x, y, 1) at height ``ground_z`` to pixels."""
    cTw = inverse(wTc)
    R, t = cTw[:3, :3], cTw[:3, 3]
    return camera.K @ np.column_stack([R[:, 0], R[:, 1], R[:, 2] * ground_z + t])


def ground_shift(camera: Camera, ref_image: NDArray[np.uint8], ref_wTc: F64,
                 image: NDArray[np.uint8], wTc: F64, ground_z: float,
                 min_response: float = 0.1) -> GroundShift:
    """Drift of the pose estimate between the reference frame and the current one.

    ref_wTc / wTc: the *estimated* poses of the two frames; ground_z: height of the ground
    plane (m, world). A point mapped at X in the reference's frame lies at X + delta_xy in
    the current frame. Relief off the plane only blurs the correlation peak (the shift is
    small against the altitude).
    """
    ref = np.asarray(ref_image, dtype=np.float32)
    cur = np.asarray(image, dtype=np.float32)
    if ref.shape != cur.shape or ref.ndim != 2:
        raise ValueError(f"ground_shift needs two grey images of one shape, got {ref.shape} "
                         f"and {cur.shape}")
    H_ref = ground_homography(camera, np.asarray(ref_wTc, float), ground_z)
    H_cur = ground_homography(camera, np.asarray(wTc, float), ground_z)
    cur_to_plane = np.linalg.inv(H_cur)
    # what the current camera would see were the estimate not to have drifted
    warped = cv2.warpPerspective(ref, H_ref @ cur_to_plane, (cur.shape[1], cur.shape[0]),
                                 flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                 borderMode=cv2.BORDER_REFLECT)
    (sx, sy), response = cv2.phaseCorrelate(warped, cur, _hanning(cur.shape[1], cur.shape[0]))
    # the ground the warp put at the image centre appears (sx, sy) pixels further on: in
    # the current frame's estimate it lies that much further on the ground plane
    c = np.array([0.5 * cur.shape[1], 0.5 * cur.shape[0], 1.0])
    p0 = cur_to_plane @ c
    p1 = cur_to_plane @ (c + np.array([sx, sy, 0.0]))
    moved = p1[:2] / p1[2] - p0[:2] / p0[2]
    return GroundShift(delta_xy=moved, response=float(response),
                       ok=bool(response >= min_response and np.all(np.isfinite(moved))))


def ground_shift_matched(camera: Camera, ref_image: NDArray[np.uint8], ref_wTc: F64,
                         image: NDArray[np.uint8], wTc: F64, ground_z: float,
                         features: FeatureConfig | None = None, min_inliers: int = 20,
                         inlier_m: float = 0.05, min_share: float = 0.2,
                         at_xy: tuple[float, float] | None = None) -> GroundShift:
    """:func:`ground_shift` for views far apart (an old reference re-acquired after metres
    of drift, the views half overlapping), where phase correlation loses its peak: SIFT
    correspondences (:func:`lorna_geo.sfm.features.match_pair`) put on the ground plane
    through each estimated pose, and a rotation + translation between the two frames fitted
    to them (``cv2.estimateAffinePartial2D``, RANSAC at ``inlier_m``): minutes apart the
    estimate's yaw has drifted by degrees too. ``delta_xy`` is that motion at ``at_xy``
    (reference frame, m; default the matched points' median), kept when at least
    ``min_inliers`` and a share ``min_share`` of the matches fit it (relief off the plane
    moves a point by height/altitude × the views' separation). ``response``: that share."""
    cfg = features or FeatureConfig()
    a, b = match_pair(np.asarray(ref_image), np.asarray(image), cfg)
    none = GroundShift(delta_xy=np.zeros(2), response=0.0, ok=False)
    if len(a) < min_inliers:
        return none
    H_ref = ground_homography(camera, np.asarray(ref_wTc, float), ground_z)
    H_cur = ground_homography(camera, np.asarray(wTc, float), ground_z)

    def on_ground(H: F64, px: NDArray[np.float32]) -> F64:
        q = cv2.perspectiveTransform(px.reshape(-1, 1, 2).astype(np.float64), np.linalg.inv(H))
        return q.reshape(-1, 2)

    g_ref, g_cur = on_ground(H_ref, a), on_ground(H_cur, b)
    M, inl = cv2.estimateAffinePartial2D(g_ref, g_cur, method=cv2.RANSAC,
                                         ransacReprojThreshold=inlier_m, maxIters=2000,
                                         confidence=0.999, refineIters=10)
    if M is None or inl is None or not inl.any():
        return none
    inl = inl.reshape(-1) > 0
    p = np.median(g_ref[inl], axis=0) if at_xy is None else np.asarray(at_xy, float)
    delta = M[:, :2] @ p + M[:, 2] - p
    share = float(inl.mean())
    ok = bool(inl.sum() >= min_inliers and share >= min_share and np.all(np.isfinite(delta)))
    return GroundShift(delta_xy=delta, response=share, ok=ok)
