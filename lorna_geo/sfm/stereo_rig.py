"""Stereo rig node: depth → cloud from a fixed, calibrated pair, no motion needed
(DESIGN §5). Its maximum useful altitude (thesis eq. 5.4) bounds the depths it reports."""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage

from lorna_geo.core.camera import Camera
from lorna_geo.core.pointcloud import PointCloud
from lorna_geo.core.poses import make_pose
from lorna_geo.sfm.config import DenseConfig, StereoRigConfig
from lorna_geo.sfm.dense import DenseResult, _grey, dense_pair

log = logging.getLogger(__name__)


def max_useful_altitude_m(baseline_m: float, focal_px: float, max_depth_error_m: float,
                          sigma_d_px: float) -> float:
    """Eq. 5.4: z_max = sqrt(Δz_max·b·f/Δd) — the depth at which the disparity error Δd
    (px) gives a depth error of Δz_max (m)."""
    return float(np.sqrt(max_depth_error_m * baseline_m * focal_px / sigma_d_px))


@dataclass
class RigStats:
    """What the last :meth:`StereoRigNode.process` did."""

    n_points: int = 0
    n_beyond_zmax: int = 0
    seconds: float = 0.0
    reason: str = ""


class StereoRigNode:
    """Depth from a fixed rectified rig described by ``camera.stereo`` (the right camera
    ``baseline_m`` along the left camera's ±x axis, same intrinsics)."""

    def __init__(self, camera: Camera, dense: DenseConfig | None = None,
                 rig: StereoRigConfig | None = None, refine: bool = False) -> None:
        if camera.stereo is None:
            raise ValueError("StereoRigNode needs a camera with a stereo rig (camera.stereo)")
        self.camera = camera
        self.dense = dense or DenseConfig()
        self.rig = rig or StereoRigConfig()
        sign = 1.0 if camera.stereo.right_dir == "+x" else -1.0
        self.lTr = make_pose(np.eye(3), [sign * camera.stereo.baseline_m, 0.0, 0.0])
        # sub-pixel refinement of SGBM's disparities (see _refine); the pair needs no
        # rectification then (no distortion: stereoRectify returns the identity)
        self.refine = bool(refine)
        if self.refine and np.any(np.asarray(camera.dist) != 0):
            raise ValueError("StereoRigNode(refine=True) needs an undistorted rig camera "
                             f"(dist = {tuple(camera.dist)})")
        if self.refine and self.dense.downscale != 1.0:
            raise ValueError("StereoRigNode(refine=True) works on full-size images "
                             f"(dense.downscale = {self.dense.downscale})")
        self.last = RigStats()
        self.last_result: DenseResult | None = None

    @property
    def baseline_m(self) -> float:
        return float(self.camera.stereo.baseline_m)  # type: ignore[union-attr]

    def max_useful_altitude_m(self) -> float:
        """Eq. 5.4 with this rig's b, f (at the processed resolution), the configured Δz_max
        and Δd = σ_d."""
        f = self.camera.focal_px * self.dense.downscale
        return max_useful_altitude_m(self.baseline_m, f, self.rig.max_depth_error_m,
                                     self.dense.sigma_d_px)

    def process(self, left: ArrayLike, right: ArrayLike, wTc_left: ArrayLike,
                timestamp: float | None = None) -> PointCloud:
        """World cloud of one rig frame. Points deeper than :meth:`max_useful_altitude_m`
        are dropped (their σ_z would exceed Δz_max); an empty cloud says why in ``last``."""
        wTl = np.asarray(wTc_left, dtype=float)
        zmax = self.max_useful_altitude_m()
        # the full band [0, num_disparities): a band cut at f·b/z_max would make SGBM
        # force wrong matches onto ground beyond z_max instead of finding it far away
        res = dense_pair(left, right, self.camera, self.camera, wTl, wTl @ self.lTr,
                         self.dense, timestamp=timestamp)
        if self.refine:
            res = self._refine(res, left, right, wTl)
        keep = res.depth <= zmax
        cloud = res.cloud.select(keep) if not keep.all() else res.cloud
        self.last_result = res
        self.last = RigStats(n_points=len(cloud), n_beyond_zmax=int((~keep).sum()),
                             seconds=res.seconds)
        if not len(cloud):
            self.last.reason = (f"no depth within the rig's useful range z_max = {zmax:.2f} m "
                                "(eq. 5.4)")
        return cloud

    def _refine(self, res: DenseResult, left: ArrayLike, right: ArrayLike,
                wTl: NDArray[np.float64]) -> DenseResult:
        """SGBM's disparities refined by OpenCV's variational refinement (the last step of
        DIS optical flow: brightness and gradient constancy with smoothness, Brox et al.),
        initialised with them. SGBM fits a parabola to an integer-sampled cost, which pulls
        disparities towards whole pixels ("pixel locking": ±0.1–0.2 px here, i.e. ±3–5 cm
        at 2.5 m, that no number of frames averages away since it depends on the depth
        itself); the refinement cuts the median absolute error about 3× (0.17 → 0.06 px on
        rendered rocky ground) and the locking about 4×. Pixels SGBM rejected stay
        rejected; one the refinement moves by more than a pixel is dropped."""
        t0 = time.perf_counter()
        cam = self.camera
        if res.ref != 0:
            return res  # the disparities are of the right view (a "-x" rig): left as SGBM's
        d0 = np.asarray(res.disparity, dtype=np.float32)
        valid = np.isfinite(d0)
        if not valid.any():
            return res
        # invalid pixels take their nearest valid disparity, so that the smoothness term
        # does not pull the valid ones towards zero at the edges of holes
        idx = ndimage.distance_transform_edt(~valid, return_distances=False, return_indices=True)
        filled = d0[idx[0], idx[1]]
        flow = np.zeros(d0.shape + (2,), np.float32)
        flow[..., 0] = -filled  # the right image's match is at x − d
        grey_l, grey_r = (_grey(im) for im in (left, right))
        vr = cv2.VariationalRefinement_create()
        vr.calc(grey_l, grey_r, flow)
        d = -flow[..., 0]
        ok = valid & np.isfinite(d) & (np.abs(d - d0) <= 1.0) & (d > 0)
        f, b = float(res.focal_px), float(res.baseline_m)
        depth = np.where(ok, f * b / np.where(ok, d, 1.0), np.nan)
        p_cam, mask = cam.depth_to_points(depth)
        z = p_cam[:, 2]
        p_w = p_cam @ wTl[:3, :3].T + wTl[:3, 3]
        sigma_z = z * z / (f * b) * self.dense.sigma_d_px
        grey = grey_l[mask]
        cloud = PointCloud(p_w, sigma_z, z / f, np.repeat(grey[:, None], 3, axis=1),
                           baseline_m=b, timestamp=res.cloud.timestamp)
        disp = np.where(ok, d, np.nan).astype(np.float32)
        return dataclasses.replace(res, cloud=cloud, points_cam=p_cam, depth=z, sigma_z=sigma_z,
                                   sigma_z_disparity=sigma_z, disparity=disp,
                                   seconds=res.seconds + time.perf_counter() - t0)
