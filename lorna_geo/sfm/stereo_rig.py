"""Stereo rig node: depth → cloud from a fixed, calibrated pair, no motion needed
(DESIGN §5). Its maximum useful altitude (thesis eq. 5.4) bounds the depths it reports."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from lorna_geo.core.camera import Camera
from lorna_geo.core.pointcloud import PointCloud
from lorna_geo.core.poses import make_pose
from lorna_geo.sfm.config import DenseConfig, StereoRigConfig
from lorna_geo.sfm.dense import DenseResult, dense_pair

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
                 rig: StereoRigConfig | None = None) -> None:
        if camera.stereo is None:
            raise ValueError("StereoRigNode needs a camera with a stereo rig (camera.stereo)")
        self.camera = camera
        self.dense = dense or DenseConfig()
        self.rig = rig or StereoRigConfig()
        sign = 1.0 if camera.stereo.right_dir == "+x" else -1.0
        self.lTr = make_pose(np.eye(3), [sign * camera.stereo.baseline_m, 0.0, 0.0])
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
        keep = res.depth <= zmax
        cloud = res.cloud.select(keep) if not keep.all() else res.cloud
        self.last_result = res
        self.last = RigStats(n_points=len(cloud), n_beyond_zmax=int((~keep).sum()),
                             seconds=res.seconds)
        if not len(cloud):
            self.last.reason = (f"no depth within the rig's useful range z_max = {zmax:.2f} m "
                                "(eq. 5.4)")
        return cloud
