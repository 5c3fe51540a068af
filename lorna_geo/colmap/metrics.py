"""Metrics with GTSfM's names (gtsfm/utils/metrics.py), for an estimate against a
reference (ground truth or the other pipeline), after Sim(3) alignment.

Per camera: ``rotation_angle_error_deg``, ``translation_error_distance`` (m, the position
error / ATE after Sim(3)), ``translation_angle_error_deg``. Per pair (all pairs of the
reference's images): ``relative_rotation_angle_error_deg``,
``relative_translation_angle_error_deg``; ``pose_auc_@{t}_deg`` from their maximum, GTSfM's
``pose_auc`` (recall vs error, trapezoid, /t); a pair with an unregistered image counts as
an infinite error, so missing cameras lower the AUC. Reconstruction: ``number_cameras``,
``number_tracks``, ``3d_track_lengths``, ``reprojection_errors_px``. Clouds: Open3D
``compute_point_cloud_distance`` both ways. DEMs: median-per-cell gridding and the
difference where both are observed.
"""

from __future__ import annotations

import itertools

import numpy as np
from numpy.typing import NDArray

from lorna_geo.colmap.model import SfmRun
from lorna_geo.core.dem import Dem
from lorna_geo.core.poses import rotation_angle_deg

F64 = NDArray[np.float64]


def summary(x: NDArray | list[float]) -> dict[str, float]:
    """GTSfM-style summary of a distribution: min, max, median, mean, stddev, len + p90."""
    a = np.asarray(x, float)
    a = a[np.isfinite(a)]
    if not a.size:
        return {"len": 0}
    return {"min": float(a.min()), "max": float(a.max()), "median": float(np.median(a)),
            "mean": float(a.mean()), "stddev": float(a.std()), "p90": float(np.percentile(a, 90)),
            "len": int(a.size)}


def pose_auc(errors: NDArray, thresholds: tuple[float, ...]) -> list[float]:
    """Area under recall-vs-error up to each threshold, normalised (GTSfM ``pose_auc``);
    NaN/inf errors count as failures."""
    e = np.sort(np.where(np.isfinite(errors), errors, np.inf))
    n = len(e)
    if n == 0:
        return [0.0 for _ in thresholds]
    recall = np.arange(n + 1) / n
    e = np.concatenate([[0.0], e])
    out = []
    for t in thresholds:
        last = int(np.searchsorted(e, t))
        r = np.r_[recall[:last], recall[last - 1]]
        x = np.r_[e[:last], t]
        out.append(float(np.trapezoid(r, x) / t))
    return out


def _angle_deg(a: F64, b: F64) -> float:
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na < 1e-12 or nb < 1e-12:
        return float("nan")
    return float(np.degrees(np.arccos(np.clip(a @ b / (na * nb), -1.0, 1.0))))


def pose_metrics(est: dict[str, F64], ref: dict[str, F64], images: list[str],
                 thresholds: tuple[float, ...] = (1.0, 2.5, 5.0, 10.0, 20.0)) -> dict[str, object]:
    """Pose errors of aligned ``est`` vs ``ref`` (name → wTc) over ``images`` (those in
    ``ref``). Per-camera lists keep None for unregistered images."""
    names = [n for n in images if n in ref]
    rot, dist, tang = [], [], []
    for n in names:
        if n in est:
            rot.append(rotation_angle_deg(ref[n][:3, :3].T @ est[n][:3, :3]))
            dist.append(float(np.linalg.norm(est[n][:3, 3] - ref[n][:3, 3])))
            tang.append(_angle_deg(est[n][:3, 3], ref[n][:3, 3]))
        else:
            rot.append(None)
            dist.append(None)
            tang.append(None)
    rel_r, rel_t = [], []
    for a, b in itertools.combinations(names, 2):
        Ra, Rb = ref[a], ref[b]
        gt_rel = np.linalg.inv(Rb) @ Ra  # bTa
        if a in est and b in est:
            e_rel = np.linalg.inv(est[b]) @ est[a]
            rel_r.append(rotation_angle_deg(gt_rel[:3, :3].T @ e_rel[:3, :3]))
            rel_t.append(_angle_deg(e_rel[:3, 3], gt_rel[:3, 3]))
        else:
            rel_r.append(np.inf)
            rel_t.append(np.inf)
    rel_r_a, rel_t_a = np.array(rel_r, float), np.array(rel_t, float)
    pose_err = np.maximum(rel_r_a, np.nan_to_num(rel_t_a, nan=np.inf))
    aucs = pose_auc(pose_err, thresholds)
    f = [x for x in rot if x is not None]
    out: dict[str, object] = {
        "number_cameras": len(f),
        "number_reference_cameras": len(names),
        "rotation_angle_error_deg": summary(f),
        "translation_error_distance": summary([x for x in dist if x is not None]),
        "translation_angle_error_deg": summary([x for x in tang if x is not None]),
        "relative_rotation_angle_error_deg": summary(rel_r_a),
        "relative_translation_angle_error_deg": summary(rel_t_a),
        "per_camera": {"image": names, "rotation_angle_error_deg": rot,
                       "translation_error_distance": dist},
    }
    for t, a in zip(thresholds, aucs, strict=True):
        out[f"pose_auc_@{_fmt(t)}_deg"] = a
    return out


def _fmt(t: float) -> str:
    return f"{t:g}"


def reconstruction_metrics(run: SfmRun) -> dict[str, object]:
    """number_cameras, number_tracks, 3d_track_lengths, reprojection_errors_px."""
    tl = run.track_lengths()
    return {
        "number_cameras": len(run.registered),
        "number_tracks": int((tl >= 2).sum()),
        "3d_track_lengths": summary(tl[tl >= 2]),
        "reprojection_errors_px": summary(run.reprojection_errors_px()),
    }


def cloud_distances(a: F64, b: F64, max_points: int = 200_000,
                    rng: np.random.Generator | None = None) -> dict[str, object]:
    """Open3D ``compute_point_cloud_distance`` a→b and b→a (m), on at most ``max_points``
    random points of each."""
    import open3d as o3d

    rng = rng or np.random.default_rng(0)

    def pc(x: F64) -> o3d.geometry.PointCloud:
        x = x[np.isfinite(x).all(axis=1)]
        if len(x) > max_points:
            x = x[rng.choice(len(x), max_points, replace=False)]
        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(x))

    pa, pb = pc(np.asarray(a, float)), pc(np.asarray(b, float))
    if not len(pa.points) or not len(pb.points):
        return {"a_to_b_m": {"len": 0}, "b_to_a_m": {"len": 0}}
    ab = np.asarray(pa.compute_point_cloud_distance(pb))
    ba = np.asarray(pb.compute_point_cloud_distance(pa))
    return {"a_to_b_m": summary(ab), "b_to_a_m": summary(ba),
            "chamfer_m": float(0.5 * (np.mean(ab) + np.mean(ba)))}


def grid_dem(xyz: F64, resolution: float, x0: float | None = None, y0: float | None = None,
             shape: tuple[int, int] | None = None) -> Dem:
    """Median height per cell of points (N, 3) (the DESIGN §4 cell convention; rows along
    +y north). Cells without points are NaN / unobserved."""
    xyz = np.asarray(xyz, float)
    xyz = xyz[np.isfinite(xyz).all(axis=1)]
    if x0 is None or y0 is None or shape is None:
        x0 = float(np.floor(xyz[:, 0].min() / resolution) * resolution)
        y0 = float(np.floor(xyz[:, 1].min() / resolution) * resolution)
        w = int(np.ceil((xyz[:, 0].max() - x0) / resolution)) + 1
        h = int(np.ceil((xyz[:, 1].max() - y0) / resolution)) + 1
        shape = (h, w)
    h, w = shape
    j = np.floor((xyz[:, 0] - x0) / resolution).astype(np.int64)
    i = np.floor((xyz[:, 1] - y0) / resolution).astype(np.int64)
    ok = (i >= 0) & (i < h) & (j >= 0) & (j < w)
    i, j, z = i[ok], j[ok], xyz[ok, 2]
    height = np.full((h, w), np.nan, np.float32)
    if z.size:
        cell = i * w + j
        order = np.lexsort((z, cell))
        cell, z = cell[order], z[order]
        uc, start, cnt = np.unique(cell, return_index=True, return_counts=True)
        med = 0.5 * (z[start + (cnt - 1) // 2] + z[start + cnt // 2])
        height.ravel()[uc] = med
    return Dem(height=height, x0=x0, y0=y0, resolution=resolution,
               observed=np.isfinite(height))


def dem_difference(a: Dem, b: Dem) -> tuple[NDArray[np.float32], dict[str, object]]:
    """a − b on a's grid (b sampled at a's cell centres, nearest cell). Returns the
    difference (NaN where either is unknown) and its summary (bias, RMSE, |·| p95, the
    same after removing the median bias)."""
    h, w = a.height.shape
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    x = a.x0 + (jj + 0.5) * a.resolution
    y = a.y0 + (ii + 0.5) * a.resolution
    bj = np.floor((x - b.x0) / b.resolution).astype(int)
    bi = np.floor((y - b.y0) / b.resolution).astype(int)
    bh, bw = b.height.shape
    ok = (bi >= 0) & (bi < bh) & (bj >= 0) & (bj < bw)
    bz = np.full((h, w), np.nan, np.float32)
    bz[ok] = b.height[bi[ok], bj[ok]]
    d = (a.height - bz).astype(np.float32)
    v = d[np.isfinite(d)]
    if not v.size:
        return d, {"cells": 0}
    med = float(np.median(v))
    return d, {
        "cells": int(v.size), "bias_median_m": med, "rmse_m": float(np.sqrt(np.mean(v ** 2))),
        "abs_p95_m": float(np.percentile(np.abs(v), 95)),
        "rmse_debiased_m": float(np.sqrt(np.mean((v - med) ** 2))),
        "abs_p95_debiased_m": float(np.percentile(np.abs(v - med), 95)),
        "mae_debiased_m": float(np.mean(np.abs(v - med))),
    }


def depth_scale_check(diff: NDArray, a: Dem, camera_z: float, bias_m: float) -> dict[str, float]:
    """What a DEM bias a − reference means as a depth scale. For a nadir set flown at one
    altitude, focal length and depth are exactly degenerate (x = f·X/Z is unchanged by
    Z → sZ, f → sf about the camera plane): with the camera heights held by the priors, a
    focal length off by a factor s moves the ground by −(s − 1)·depth. Returns the median
    depth of a's common cells below ``camera_z`` (m) and ``reference_over_ours_depth``
    = (depth + bias)/depth, i.e. the focal-length factor that would remove the bias."""
    ok = np.isfinite(diff)
    if not ok.any():
        return {}
    depth = float(camera_z - np.median(np.asarray(a.height)[ok]))
    return {"camera_z_m": float(camera_z), "median_depth_m": depth,
            "reference_over_ours_depth": float((depth + bias_m) / depth) if depth > 0 else None}


def site_reference_stats(sites: list[dict[str, object]], ref_xyz: F64, radius_m: float,
                         min_points: int = 10) -> list[dict[str, object]]:
    """An independent look at landing sites: the points of a reference cloud (N, 3) (same
    frame) within ``radius_m`` of each site's (x, y) — their count, the slope (deg) of a
    least-squares plane through them, the largest |residual| from it (m, a roughness) and
    the p5–p95 height spread (m). Sites with fewer than ``min_points`` get only the count."""
    from scipy.spatial import cKDTree

    ref_xyz = np.asarray(ref_xyz, float)
    tree = cKDTree(ref_xyz[:, :2])
    out = []
    for k, st in enumerate(sites):
        x, y = (float(v) for v in st["position"][:2])  # type: ignore[index]
        idx = tree.query_ball_point([x, y], radius_m)
        d: dict[str, object] = {"rank": k + 1, "position": [x, y], "points": len(idx)}
        if len(idx) >= min_points:
            P = ref_xyz[idx]
            A = np.column_stack([P[:, 0] - x, P[:, 1] - y, np.ones(len(P))])
            c, *_ = np.linalg.lstsq(A, P[:, 2], rcond=None)
            r = P[:, 2] - A @ c
            d.update({"slope_deg": float(np.degrees(np.arctan(np.hypot(c[0], c[1])))),
                      "roughness_m": float(np.abs(r).max()),
                      "roughness_p95_m": float(np.percentile(np.abs(r), 95)),
                      "height_spread_p5_p95_m": float(np.subtract(*np.percentile(P[:, 2], [95, 5]))),
                      "reference_height_m": float(c[2])})
        out.append(d)
    return out
