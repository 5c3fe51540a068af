"""Dense clouds, map and landing sites of a nadir photo set from refined poses.

:func:`dense_clouds` (SGBM on registered photos of one flight leg and their partners,
sfm.dense.dense_pair) is shared by ``reconstruct``'s photo-set path
(:mod:`lorna_geo.colmap.photoset`) and ``compare-colmap``'s dense fallback
:func:`nadir_map_and_sites` (→ map.MultiResMap → lsd.detect_sites → lsd.write_detection,
the same run-folder files as ``reconstruct``: dem_layer{k}.npz, sites.json, debug.png;
its map window spans the whole camera spread + 40 m at 0.2 m).

Pairs: each registered image and, of the next few on its leg (optical axes within
``max_axis_deg``), the one whose baseline/depth ratio in [min_ratio, max_ratio] is
nearest PARTNER_TARGET_RATIO.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lorna_geo.core.io import atomic_write_json
from lorna_geo.core.lander import load_lander
from lorna_geo.core.progress import ProgressFn, null_progress
from lorna_geo.dataset.contract import Dataset

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class NadirMapConfig:
    """min_ratio/max_ratio: baseline/depth band of a dense pair, max_axis_deg: the most its
    optical axes may differ (the photo path's band, :mod:`lorna_geo.colmap.photoset`); finest_resolution_m and
    n_layers: the map; size_m: its window (default: the camera spread + 40 m);
    lander: preset name; dense_downscale: SGBM on images scaled by this."""

    min_ratio: float = 0.1
    max_ratio: float = 0.8
    max_axis_deg: float = 20.0
    finest_resolution_m: float = 0.2
    n_layers: int = 4
    size_m: float | None = None
    lander: str = "default"
    dense_downscale: float = 1.0
    num_disparities: int = 256


def _depths_in_view(camera: Any, wTc: np.ndarray, points: np.ndarray | None,
                    min_points: int = 20) -> np.ndarray | None:
    """Depths (m, along the optical axis) of the ``points`` (N, 3) that project into the
    image of the camera at ``wTc``; None when fewer than ``min_points`` do."""
    if points is None:
        return None
    pc, inside = _in_view(camera, wTc, points)
    d = pc[inside, 2]
    return d if len(d) >= min_points else None


def _in_view(camera: Any, wTc: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ``points`` (N, 3) in the camera frame at ``wTc`` and which project into its
    image."""
    pc = (points - wTc[:3, 3]) @ wTc[:3, :3]  # camera frame: Rᵀ(p − t)
    uv = camera.project(pc)  # NaN behind the camera: the comparisons below are False
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
    return pc, inside


# A dense point this far below the sparse points' ground (a share of its depth, at least
# BELOW_GROUND_MIN_M) is a false match, not ground: see drop_below_sparse_ground
BELOW_GROUND_DEPTH_SHARE = 0.1
BELOW_GROUND_MIN_M = 3.0
# the sparse ground: the median height of the sparse points in squares of this side (m)
SPARSE_GROUND_CELL_M = 10.0


def drop_below_sparse_ground(res: Any, ground: Any) -> tuple[Any, int]:
    """``res`` (a :class:`~lorna_geo.sfm.dense.DenseResult`) without the points more than
    max(BELOW_GROUND_DEPTH_SHARE × depth, BELOW_GROUND_MIN_M) below ``ground`` (a
    :class:`~lorna_geo.sfm.sweep.BaseSurface` of the sparse points), and how many went.

    On real photos SGBM's smoothness carries a wrong disparity along rows of low texture:
    odm_data_seneca's pairs at 2200 px put 0.4–12 % of their points (2.0 % in all) in thin
    stripes 20–30 m below the fields, where no sparse point lies. Ground that deep below
    every sparse point round it would be a pit no feature was matched in; its cells stay
    unobserved (never safe). Points above the ground (trees, buildings) are all kept."""
    import dataclasses

    P = res.cloud.xyz
    if not len(P):
        return res, 0
    dz = P[:, 2] - ground.at(P[:, 0], P[:, 1])
    keep = dz >= -np.maximum(BELOW_GROUND_DEPTH_SHARE * res.depth, BELOW_GROUND_MIN_M)
    n = int((~keep).sum())
    if not n:
        return res, 0
    return dataclasses.replace(res, cloud=res.cloud.select(keep), points_cam=res.points_cam[keep],
                               depth=res.depth[keep], sigma_z=res.sigma_z[keep],
                               sigma_z_disparity=res.sigma_z_disparity[keep]), n


# A photo's dense partner: of the next PARTNER_LOOKAHEAD registered photos of its leg, the
# one whose baseline/depth ratio is nearest PARTNER_TARGET_RATIO (σ_z = z²/(f·b)·σ_d falls
# as 1/b). Consecutive photos of a survey flown at 80-90 % forward overlap are 0.08-0.23
# apart (odm_data_caliterra): there two pairs' cells disagreed by 0.16 m at high
# frequency (0.9 m mean removed) against 0.10 m of eq. 5.3, while brighton_beach's
# consecutive pairs at 0.36 agree to their σ (0.036 against 0.039 m).
PARTNER_TARGET_RATIO = 0.35
PARTNER_LOOKAHEAD = 4
# a partner must see this share of the sparse points the first photo sees
PARTNER_MIN_SHARED = 0.5


def _shared_share(camera: Any, A: np.ndarray, B: np.ndarray, points: np.ndarray | None
                  ) -> float:
    """Share of the ``points`` in A's image that also project into B's (1.0 without
    points: the band and axis checks decide alone)."""
    if points is None:
        return 1.0
    a, b = _in_view(camera, A, points)[1], _in_view(camera, B, points)[1]
    return float((a & b).sum() / max(int(a.sum()), 1))


def _partner(camera: Any, names: list[str], wTc: dict[str, np.ndarray], k: int,
             depth: float, points: np.ndarray | None, min_ratio: float, max_ratio: float,
             max_axis_deg: float) -> tuple[str, float, bool]:
    """(name, baseline/depth ratio, optical axes agree) of photo ``k``'s dense partner among
    the next PARTNER_LOOKAHEAD registered photos: the one in the band [min_ratio,
    max_ratio], on the same leg (axes within ``max_axis_deg``) and seeing
    PARTNER_MIN_SHARED of k's sparse points, whose ratio is nearest PARTNER_TARGET_RATIO
    (in log). Without such a photo, the next one (the caller skips it)."""
    A = wTc[names[k]]
    cos_max = np.cos(np.radians(max_axis_deg))
    first: tuple[str, float, bool] | None = None
    best: tuple[float, tuple[str, float, bool]] | None = None
    for j in range(k + 1, min(k + 1 + PARTNER_LOOKAHEAD, len(names))):
        B = wTc[names[j]]
        ratio = float(np.linalg.norm(A[:3, 3] - B[:3, 3])) / max(depth, 1e-6)
        axis_ok = bool(float(A[:3, 2] @ B[:3, 2]) > cos_max)
        cand = (names[j], ratio, axis_ok)
        first = first or cand
        if not axis_ok or ratio > max_ratio:
            break  # past a turn, or further along the leg only gets wider
        if ratio < min_ratio or _shared_share(camera, A, B, points) < PARTNER_MIN_SHARED:
            continue
        cost = abs(np.log(ratio / PARTNER_TARGET_RATIO))
        if best is None or cost < best[0]:
            best = (cost, cand)
    assert first is not None  # k < len(names) - 1
    return best[1] if best is not None else first


def dense_clouds(ds: Dataset, wTc: dict[str, np.ndarray], dense_cfg: Any = None,
                 ground_z: float = 0.0, points: np.ndarray | None = None,
                 min_ratio: float = 0.1, max_ratio: float = 0.6,
                 progress: ProgressFn = null_progress,
                 max_axis_deg: float = 10.0, sigma_cell_m: float = 0.1
                 ) -> tuple[list[Any], dict[str, Any]]:
    """Dense clouds (world frame) of each registered image of a nadir set and its partner
    (:func:`_partner`: of the next few on its leg, the baseline/depth ratio in [min_ratio,
    max_ratio] nearest PARTNER_TARGET_RATIO, optical axes within ``max_axis_deg``), by
    :func:`lorna_geo.sfm.dense.dense_pair` with ``dense_cfg``
    (an :class:`lorna_geo.sfm.config.DenseConfig`). A pair's depth (for the baseline/depth
    ratio) and SGBM depth band come from the sparse ``points`` (N, 3) the first photo sees:
    their median depth along its optical axis and their 5–95 % depth range ± 20 % of it;
    without such points, the height above ``ground_z`` and 0.5–1.5 × that. With the sparse
    points, a pair's points far below their ground go (:func:`drop_below_sparse_ground`).
    The pairs' σ is then checked where pairs that share no photo overlap, in cells of
    ``sigma_cell_m`` (the map's finest), and scaled up to their disagreement
    (:func:`lorna_geo.colmap.overlap.pair_sigma_scale`; ``summary["sigma_check"]``).
    Returns the per-pair :class:`~lorna_geo.sfm.dense.DenseResult` list and a summary
    (pairs used / skipped)."""
    from lorna_geo.colmap.overlap import pair_sigma_scale, scaled
    from lorna_geo.sfm.config import DenseConfig
    from lorna_geo.sfm.dense import DegeneratePairError, dense_pair
    from lorna_geo.sfm.sweep import BaseSurface

    dense_cfg = dense_cfg or DenseConfig()
    names = [f.image for f in ds.frames if f.image in wTc]
    idx = {f.image: k for k, f in enumerate(ds.frames)}
    P = None if points is None or len(points) < 20 else np.asarray(points, float)
    summary: dict[str, Any] = {"pairs": [], "skipped_pairs": []}
    results = []
    ground = BaseSurface.from_points(P, SPARSE_GROUND_CELL_M) if P is not None else None
    for k in range(len(names) - 1):
        a = names[k]
        A = wTc[a]
        seen = _depths_in_view(ds.camera, A, P)
        if seen is not None:
            # the depths along A's optical axis of the sparse points it sees: a tilted or
            # oblique camera looks at ground far beyond its height above it
            depth = float(np.median(seen))
            # (5-95 %: a few far outliers of the sparse cloud would widen SGBM's band into
            # false matches; brighton, 6 photos: debiased RMSE to ODM 4.4 m at 1-99 %, 0.76)
            lo, hi = np.percentile(seen, [5.0, 95.0])
            band = (max(0.2 * depth, lo - 0.2 * depth), hi + 0.2 * depth)
        else:
            depth = float(A[2, 3] - ground_z)
            band = (0.5 * depth, 1.5 * depth)
        b, ratio, axis_ok = _partner(ds.camera, names, wTc, k, depth, P, min_ratio, max_ratio,
                                     max_axis_deg)
        B = wTc[b]
        if not (min_ratio <= ratio <= max_ratio and axis_ok and depth > 0):
            summary["skipped_pairs"].append({"pair": [a, b], "baseline_ratio": ratio,
                                             "axes_agree": axis_ok})
            continue
        try:
            res = dense_pair(ds.load_image(idx[a]), ds.load_image(idx[b]), ds.camera,
                             ds.camera, A, B, dense_cfg, depth_range_m=band,
                             timestamp=float(ds.frames[idx[a]].timestamp))
        except DegeneratePairError as e:
            summary["skipped_pairs"].append({"pair": [a, b], "reason": str(e)})
            continue
        below = 0
        if ground is not None:
            res, below = drop_below_sparse_ground(res, ground)
        results.append(res)
        summary["pairs"].append({"pair": [a, b], "baseline_ratio": ratio,
                                 "depth_band_m": [float(band[0]), float(band[1])],
                                 "points": int(len(res.cloud.xyz)),
                                 "below_sparse_ground": below})
        progress(k + 1, len(names) - 1, f"dense {a}+{b}")
    check = pair_sigma_scale([r.cloud for r in results],
                             [tuple(p["pair"]) for p in summary["pairs"]], sigma_cell_m)
    summary["sigma_check"] = check
    if check["scale"] > 1.0:
        log.info("dense pairs: sigma x %.2f (pairs that share no photo differ by %.3f m in "
                 "%.2f m cells, eq. 5.3 predicted %.3f m)", check["scale"],
                 check["disagreement_m"], sigma_cell_m, check["predicted_m"])
    return scaled(results, check["scale"]), summary


def nadir_map_and_sites(ds: Dataset, wTc: dict[str, np.ndarray], out: str | Path,
                        ground_z: float = 0.0, cfg: NadirMapConfig | None = None,
                        progress: ProgressFn = null_progress,
                        points: np.ndarray | None = None) -> dict[str, Any]:
    """Dense pairs (:func:`dense_clouds`) → rolling map → landing sites, written to
    ``out``. ``ground_z``: rough ground height (world z, m; e.g. the median of the sparse
    ``points``, which also set the depth band). Returns a summary."""
    from lorna_geo.lsd import write_detection
    from lorna_geo.lsd.detect import detect_sites
    from lorna_geo.map.config import MapConfig
    from lorna_geo.map.multires import MultiResMap
    from lorna_geo.sfm.config import DenseConfig

    cfg = cfg or NadirMapConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    C = np.array([T[:3, 3] for T in wTc.values()])
    centre = C[:, :2].mean(axis=0)
    size = cfg.size_m or float(np.ptp(C[:, :2], axis=0).max() + 40.0)
    mcfg = MapConfig(n_layers=cfg.n_layers, finest_resolution_m=cfg.finest_resolution_m,
                     size_m=size)
    m = MultiResMap(mcfg, center_xy=centre)
    dcfg = DenseConfig(downscale=cfg.dense_downscale, num_disparities=cfg.num_disparities)
    results, summary = dense_clouds(ds, wTc, dcfg, ground_z, points, cfg.min_ratio,
                                    cfg.max_ratio, progress, cfg.max_axis_deg,
                                    cfg.finest_resolution_m)
    n_pts = 0
    for res, p in zip(results, summary["pairs"], strict=True):
        st = m.fuse(res.cloud, timestamp=res.cloud.timestamp or 0.0)
        n_pts += len(res.cloud.xyz)
        p["accepted"] = int(getattr(st, "accepted", 0))
    m.write_layers(out)
    layers = m.layer_dems()
    lander = load_lander(cfg.lander)
    det = detect_sites(layers, lander, altitude_m=float(np.median(C[:, 2]) - ground_z))
    write_detection(out, det, layers[det.layer] if det.layer >= 0 else layers[-1])
    summary.update({"points_fused": n_pts, "n_sites": len(det.sites), "layer": det.layer,
                    "reason": det.reason, "lander": cfg.lander})
    atomic_write_json(out / "nadir_map.json", summary)
    return summary
