"""A human summary of a dataset: frames, camera, ground extent covered, ground truth."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lorna_geo.core.poses import transform_points
from lorna_geo.dataset.contract import Dataset


@dataclass(frozen=True)
class DatasetSummary:
    n_frames: int
    camera: str
    duration_s: float
    ground_z: float
    extent_xy: tuple[float, float, float, float]
    altitude_range_m: tuple[float, float]
    ground_truth: tuple[str, ...]
    stereo: bool
    depth: bool
    n_ranges: int = 0

    def lines(self) -> list[str]:
        x0, x1, y0, y1 = self.extent_xy
        return [
            f"frames: {self.n_frames} over {self.duration_s:.2f} s"
            + (" (stereo pairs)" if self.stereo else "") + (", with depth/" if self.depth else "")
            + (f", {self.n_ranges} range-finder returns" if self.n_ranges else ""),
            f"camera: {self.camera}",
            f"altitude above ground (z={self.ground_z:.2f} m): "
            f"{self.altitude_range_m[0]:.1f}–{self.altitude_range_m[1]:.1f} m",
            f"ground covered: x {x0:.1f}..{x1:.1f} m, y {y0:.1f}..{y1:.1f} m "
            f"({x1 - x0:.1f} × {y1 - y0:.1f} m)",
            "ground truth: " + (", ".join(self.ground_truth) if self.ground_truth else "none"),
        ]


def summarize(ds: Dataset) -> DatasetSummary:
    """Ground extent: image corners cast onto the horizontal plane at the ground height
    (the true DEM's median where there is one, else z = 0)."""
    cam = ds.camera
    ground_z = 0.0
    gt: list[str] = []
    if ds.has_true_dem:
        dem = ds.true_dem()
        ground_z = float(np.nanmedian(dem.height))
        gt.append(f"dem.npz {dem.shape[1]}x{dem.shape[0]} @ {dem.resolution:g} m"
                  + (" + safe mask" if dem.safe is not None else ""))
    if ds.true_frames is not None:
        gt.append("true poses")
    if ds.has_true_depth:
        gt.append("true depth")
    corners = np.array([[0, 0], [cam.width - 1, 0], [0, cam.height - 1],
                        [cam.width - 1, cam.height - 1]], dtype=float)
    rays_c = np.concatenate([cam.pixels_to_normalized(corners), np.ones((4, 1))], axis=1)
    pts, alts = [], []
    for f in ds.frames:
        R, t = f.wTc[:3, :3], f.wTc[:3, 3]
        alts.append(t[2] - ground_z)
        d = rays_c @ R.T
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (ground_z - t[2]) / d[:, 2]
        ok = np.isfinite(s) & (s > 0)
        pts.append(t + d[ok] * s[ok, None])
        pts.append(transform_points(f.wTc, np.zeros((1, 3)))[:, :3] * [1, 1, 0] + [0, 0, ground_z])
    P = np.concatenate(pts)
    ts = [f.timestamp for f in ds.frames]
    cam_txt = f"pinhole {cam.width}x{cam.height}, fx={cam.fx:.1f} fy={cam.fy:.1f} " \
              f"cx={cam.cx:.1f} cy={cam.cy:.1f}" + (" + distortion" if cam.has_distortion else "")
    if cam.stereo is not None:
        cam_txt += f", stereo baseline {cam.stereo.baseline_m:g} m"
    return DatasetSummary(
        n_frames=len(ds.frames), camera=cam_txt, duration_s=float(max(ts) - min(ts)),
        ground_z=ground_z,
        extent_xy=(float(P[:, 0].min()), float(P[:, 0].max()), float(P[:, 1].min()),
                   float(P[:, 1].max())),
        altitude_range_m=(float(min(alts)), float(max(alts))),
        ground_truth=tuple(gt), stereo=ds.is_stereo, depth=ds.has_depth,
        n_ranges=len(ds.ranges),
    )
