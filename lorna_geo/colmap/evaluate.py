"""Aligning and measuring SfM runs that are already computed: the core of
``compare-colmap``, shared with ``reconstruct``'s photo-set path
(:mod:`lorna_geo.colmap.photoset`) and the report (:mod:`lorna_geo.colmap.report`).

Kept apart from :mod:`lorna_geo.colmap.compare` (which runs the pipelines) so that the
photo path and the report import it without importing each other.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lorna_geo.colmap.align import align_sim3, align_sim3_poses
from lorna_geo.colmap.config import CompareConfig
from lorna_geo.colmap.metrics import (
    cloud_distances,
    dem_difference,
    depth_scale_check,
    grid_dem,
    pose_metrics,
    reconstruction_metrics,
)
from lorna_geo.colmap.model import SfmRun
from lorna_geo.colmap.ours import looks_down
from lorna_geo.colmap.reference import load_utm_cloud
from lorna_geo.core.dem import Dem
from lorna_geo.core.errors import DatasetError
from lorna_geo.dataset.contract import Dataset
from lorna_geo.dataset.photos import read_import_origin

log = logging.getLogger(__name__)


@dataclass(eq=False)
class Comparison:
    """Everything the report is made of (runs in the dataset frame)."""

    dataset: Dataset
    ours: SfmRun | None
    colmap: SfmRun | None
    colmap_in_ours: SfmRun | None
    gt: dict[str, np.ndarray] | None
    ours_in_gt: SfmRun | None
    colmap_in_gt: SfmRun | None
    reference_cloud: np.ndarray | None
    dems: dict[str, Dem]
    dem_diffs: dict[str, np.ndarray]
    report: dict[str, Any]


def _auc_keys(m: dict[str, Any], thresholds: tuple[float, ...]) -> dict[str, float]:
    return {f"{t:g}": float(m[f"pose_auc_@{t:g}_deg"]) for t in thresholds}


def scene_depth(run: SfmRun) -> float:
    """Median depth (m) of the observed points along the optical axes."""
    d = []
    for k, name in enumerate(run.images):
        if name not in run.wTc:
            continue
        m = run.obs_image == k
        if not m.any():
            continue
        T = run.wTc[name]
        p = (run.points[run.obs_point[m]] - T[:3, 3]) @ T[:3, :3]
        d.append(p[:, 2])
    return float(np.median(np.concatenate(d))) if d else float("nan")


def is_nadir(ds: Dataset, min_cos: float = 0.8) -> bool:
    """All cameras look down (optical axis · −z ≥ min_cos)."""
    return looks_down([f.wTc for f in ds.frames], min_cos)


def load_reference_cloud(ds: Dataset, path: str | Path, rng: np.random.Generator,
                         max_points: int = 2_000_000) -> np.ndarray:
    """A LAS/LAZ cloud in UTM (e.g. ODM's model.laz) as points (N, 3) in the dataset's ENU
    frame (via the origin import-photos recorded)."""
    origin = read_import_origin(ds.root)
    if origin is None:
        raise DatasetError(ds.root / "import_report.json",
                           "a UTM reference cloud needs the dataset's ENU origin (made by "
                           "import-photos)")
    return load_utm_cloud(path, origin, max_points=max_points, rng=rng)[0]


def evaluate(ds: Dataset, ours: SfmRun | None, colmap: SfmRun | None, cfg: CompareConfig,
             reference_cloud: np.ndarray | None = None, dense_dem: Dem | None = None,
             notes: list[str] | None = None, rng: np.random.Generator | None = None
             ) -> Comparison:
    """Align and measure already computed runs (the core of ``compare-colmap``, shared with
    ``reconstruct``'s photo-set path): COLMAP Sim(3)-aligned onto ours (else onto the
    priors), each against the ground truth if the dataset has it, GTSfM metrics, cloud
    distances, and on nadir sets DEMs gridded from the sparse clouds and
    ``reference_cloud`` (ENU, N×3) at ``cfg.dem_resolution_m`` plus ``dense_dem`` (our
    dense map's DEM) and their differences."""
    names = [f.image for f in ds.frames]
    rng = rng or np.random.default_rng(cfg.seed)
    notes = [] if notes is None else notes
    priors = {f.image: f.wTc for f in ds.frames}
    gt = {f.image: f.wTc for f in ds.true_frames} if ds.true_frames else None
    rep: dict[str, Any] = {"dataset": str(Path(ds.root).resolve()), "images": len(names),
                           "config": {"matching_colmap": cfg.colmap.matching}}
    align_info: dict[str, Any] = {}

    def align(run: SfmRun | None, ref: dict[str, np.ndarray], key: str,
              planar_ratio: float = 0.0) -> SfmRun | None:
        if run is None or len(run.registered) < 2:
            if run is not None:
                notes.append(f"{run.name}: fewer than 2 registered images, no {key} alignment")
            return None
        s = align_sim3(run.wTc, ref, cfg.align_max_error_ratio, cfg.seed, planar_ratio)
        if s is None:
            notes.append(f"{run.name}: Sim(3) alignment for {key} failed")
            return None
        align_info[key] = s.to_dict()
        return s.apply(run)

    # COLMAP into our frame (the dataset's world frame): onto ours if we have it, else the priors.
    # Against the truth: GTSfM's protocol (a Sim(3) on the camera centres). Between two
    # estimates of a coplanar survey the centres leave the tilt free (they differ by
    # decimetres); there the camera orientations join the fit (align_planar_ratio).
    colmap_in_ours = align(colmap, ours.wTc if ours and len(ours.registered) >= 2 else priors,
                           "colmap_to_ours", cfg.align_planar_ratio)
    for name, run in (("ours", ours), ("colmap", colmap)):
        if run is None:
            continue
        d: dict[str, Any] = {"seconds": run.seconds, "registered_images": len(run.registered),
                             "unregistered_images": run.unregistered, "stages_seconds": run.stages,
                             "camera": run.camera.to_dict()}
        if run.unregistered_reasons:
            d["unregistered_reasons"] = dict(run.unregistered_reasons)
        if run.incremental:
            d["incremental"] = dict(run.incremental)
        if run.lens:
            d["lens"] = dict(run.lens)
        d.update(reconstruction_metrics(run))
        rep[name] = d
    if ours is not None and colmap is not None and ours.seconds > 0:
        rep["speedup_colmap_over_ours"] = colmap.seconds / ours.seconds

    ours_in_gt = colmap_in_gt = None
    if gt is not None:
        ours_in_gt = align(ours, gt, "ours_to_gt")
        colmap_in_gt = align(colmap, gt, "colmap_to_gt")
        for name, run in (("ours", ours_in_gt), ("colmap", colmap_in_gt)):
            if run is None:
                continue
            m = pose_metrics(run.wTc, gt, names, cfg.auc_thresholds_deg)
            depth = scene_depth(run)
            rep[name].update({
                "rotation_error_deg": m["rotation_angle_error_deg"].get("median"),
                "position_error_m": m["translation_error_distance"].get("median"),
                "pose_auc": _auc_keys(m, cfg.auc_thresholds_deg),
                "scene_depth_m": depth,
                "position_error_pct_of_depth": 100.0 * m["translation_error_distance"].get(
                    "median", float("nan")) / depth if depth > 0 else None,
                "vs_ground_truth": m,
            })
        if ours is not None:
            m = pose_metrics(priors, gt, names, cfg.auc_thresholds_deg)
            rep["priors_vs_ground_truth"] = {
                "rotation_error_deg": m["rotation_angle_error_deg"].get("median"),
                "position_error_m": m["translation_error_distance"].get("median"),
                "note": "the input priors, no alignment applied", "metrics": m}
    if ours is not None and colmap_in_ours is not None:
        rep["ours_vs_colmap"] = pose_metrics(ours.wTc, colmap_in_ours.wTc, names,
                                             cfg.auc_thresholds_deg)
        fit = align_sim3_poses(colmap.wTc, ours.wTc) if colmap is not None else None
        if fit is not None:
            # GTSfM's fit (rotation from the orientations): see align_sim3_poses
            m = pose_metrics(ours.wTc, fit.apply(colmap).wTc, names, cfg.auc_thresholds_deg)
            rep["ours_vs_colmap_pose_fit"] = {
                k: m[k] for k in ("rotation_angle_error_deg", "translation_error_distance")}
        if len(ours.points) and len(colmap_in_ours.points):
            rep["ours_vs_colmap"]["cloud_distance"] = cloud_distances(
                ours.points, colmap_in_ours.points, cfg.max_cloud_points, rng)
    for name, run in (("ours", ours), ("colmap", colmap_in_ours)):
        if run is not None and run.name in rep:
            m = pose_metrics(run.wTc, priors, names, cfg.auc_thresholds_deg)
            rep[name]["vs_priors"] = {
                "translation_error_distance": m["translation_error_distance"],
                "rotation_angle_error_deg": m["rotation_angle_error_deg"]}

    if reference_cloud is not None:
        rep["reference_cloud"] = {"points": int(len(reference_cloud))}
        for name, run in (("ours", ours), ("colmap", colmap_in_ours)):
            if run is not None and len(run.points):
                rep[name]["cloud_distance_to_reference"] = cloud_distances(
                    run.points, reference_cloud, cfg.max_cloud_points, rng)
    dems: dict[str, Dem] = {}
    diffs: dict[str, np.ndarray] = {}
    if is_nadir(ds):
        res = cfg.dem_resolution_m
        sources = {"ours_sparse": ours.points if ours is not None else None,
                   "colmap_sparse": colmap_in_ours.points if colmap_in_ours is not None else None,
                   "reference": reference_cloud}
        clouds = [c for c in sources.values() if c is not None and len(c)]
        if clouds:
            allp = np.concatenate(clouds)
            # the grid spans the bulk of the points (a stray far point must not blow it up)
            lo, hi = np.percentile(allp[:, :2], [0.5, 99.5], axis=0)
            base = grid_dem(allp[np.all((allp[:, :2] >= lo) & (allp[:, :2] <= hi), axis=1)], res)
            for k, c in sources.items():
                if c is not None and len(c):
                    dems[k] = grid_dem(c, res, base.x0, base.y0, base.shape)
            if dense_dem is not None:
                dems["ours_dense"] = dense_dem
            pairs = [("ours_sparse", "colmap_sparse"), ("ours_sparse", "reference"),
                     ("colmap_sparse", "reference"), ("ours_dense", "reference"),
                     ("ours_dense", "colmap_sparse")]
            rep["dem_difference"] = {"resolution_m": res}
            cam_z = float(np.median([T[2, 3] for T in priors.values()]))
            for a, b in pairs:
                if a in dems and b in dems:
                    d, s = dem_difference(dems[a], dems[b])
                    if b == "reference" and s.get("cells"):
                        s["depth_scale"] = depth_scale_check(d, dems[a], cam_z,
                                                             s["bias_median_m"])
                    diffs[f"{a}-{b}"] = d
                    rep["dem_difference"][f"{a}-{b}"] = s
    rep["alignment"] = align_info
    rep["notes"] = notes
    return Comparison(ds, ours, colmap, colmap_in_ours, gt, ours_in_gt, colmap_in_gt,
                      reference_cloud, dems, diffs, rep)


def best_layer(layers: list[Dem], min_area_share: float = 0.5) -> Dem | None:
    """The finest map layer (layers coarsest → finest) whose observed area is at least
    ``min_area_share`` of the best-covered layer's: a layer finer than the ground sample
    distance gets few points (the map files a point by its footprint)."""
    if not layers:
        return None
    area = [float(np.count_nonzero(np.isfinite(d.height) & (d.observed if d.observed is not None
                                                            else True))) * d.resolution ** 2
            for d in layers]
    ok = [k for k, a in enumerate(area) if a >= min_area_share * max(area)]
    return layers[max(ok)] if ok else layers[-1]


def load_run_dem(run_dir: str | Path) -> Dem | None:
    """The best-covered fine layer (:func:`best_layer`) of a reconstruct run folder's
    ``dem_layer{k}.npz``."""
    files = sorted(Path(run_dir).glob("dem_layer*.npz"),
                   key=lambda p: int(p.stem.replace("dem_layer", "") or 0))
    if not files:
        log.warning("no dem_layer*.npz in %s", run_dir)
        return None
    return best_layer([Dem.load_npz(f) for f in files])


__all__ = ["Comparison", "best_layer", "evaluate", "is_nadir", "load_reference_cloud",
           "load_run_dem", "scene_depth"]
