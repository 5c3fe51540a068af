"""The photo-set path of ``lorna-geo reconstruct``: sparse, large-motion photos.

A drone photo survey (``lorna-geo import-photos``) moves a large part of the image
between shots (brighton_beach: ~200 px of a 562 px tall image), where the keyframe SfM's
Lucas–Kanade tracking of a video-rate flight loses its features. Such a dataset is
recognised by :func:`photo_set_reason` — the ``import_report.json`` marker that
import-photos writes, or (other nadir datasets that are not simulated flights) a median
image shift between consecutive frames of at least :data:`MIN_SHIFT_SHARE` of the
image — and reconstructed with the same pieces ``compare-colmap`` uses for "ours":

1. :func:`lorna_geo.colmap.ours.run_ours`: SIFT, ratio-test matching of the pairs the
   priors suggest (sequential window + spatial neighbours), essential-matrix RANSAC,
   union-find tracks, prior yaws checked against the image geometry, GTSAM BA with the
   priors and their sigmas (``priors_sigma.csv``);
2. :func:`lorna_geo.colmap.nadir.dense_clouds`: SGBM on each registered image and its
   partner further along the flight leg (baseline/depth band of ``sfm.keyframes``,
   ``sfm.dense`` settings, depth band from the sparse points), σ checked on the overlaps;
3. back in ``reconstruct``: the same map, landing sites and run folder as any dataset;
4. :meth:`PhotoSetPath.finish`: :func:`lorna_geo.colmap.evaluate.evaluate` against the
   references the dataset carries — a reference cloud (e.g. ODM's ``model.laz``, DEM
   gridded from it vs our DEM) and a COLMAP model (``colmap_model/`` in the dataset, or
   pycolmap run here when import-photos recorded ``--colmap-reference``; our cameras vs
   COLMAP's after Sim(3)) — with compare-colmap's plots and tables in report.md, our
   model in COLMAP format (``ours_model/``), and ``debug.png`` = the detection panels above
   the landing sites on an orthophoto-like mosaic of the photos.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from lorna_geo.colmap.config import CompareConfig
from lorna_geo.colmap.model import SfmRun
from lorna_geo.core.progress import ProgressFn, null_progress
from lorna_geo.dataset.contract import IMPORT_REPORT, Dataset, read_import_report

if TYPE_CHECKING:
    from lorna_geo.config import LornaConfig
    from lorna_geo.core.dem import Dem
    from lorna_geo.core.pointcloud import PointCloud
    from lorna_geo.core.run import StageTimer
    from lorna_geo.lsd.detect import Detection
    from lorna_geo.sfm.config import DenseConfig

log = logging.getLogger(__name__)
F64 = NDArray[np.float64]

IMPORT_MARKER = IMPORT_REPORT
COLMAP_MODEL_DIR = "colmap_model"
# A consecutive pair whose ground footprints are shifted by this share of the image (or
# more) is beyond what pyramidal LK tracking follows (video-rate flights move ~1-5 %).
MIN_SHIFT_SHARE = 0.2
# Dense pairs of a photo survey: consecutive photos ~60 % apart (overlap ~40 % at a 60°
# field of view) and optical axes up to 20° apart (a fixed wing's tilt changes from shot
# to shot; odm_data_garfield_msp: ratio 0.6-0.7, axes 10-20° apart, no pair at 0.5 / 10°)
PHOTO_MAX_BASELINE_RATIO = 0.8
PHOTO_MAX_AXIS_DEG = 20.0
# The plane sweep (photos no pair rectifies) maps the ground a registered photo sees at a
# ground pixel of at most this many map cells: farther ground (an oblique camera's
# horizon) is too coarse for the map's finest layer
SWEEP_GSD_CELLS = 2.0


def recorded_reference(ds: Dataset | str | Path) -> dict[str, Any]:
    """The references import-photos recorded for the dataset (``import_report.json`` →
    ``reference``): ``cloud`` (path of a LAS/LAZ in UTM) and ``colmap`` (bool: run pycolmap
    for a reference model). Empty when none."""
    ref = (read_import_report(ds.root if isinstance(ds, Dataset) else ds) or {}).get("reference")
    return ref if isinstance(ref, dict) else {}


def median_image_shift(ds: Dataset, ground_z: float = 0.0) -> float:
    """Median shift of the ground between consecutive frames as a share of the image's
    smaller side, predicted from the poses (f·baseline/height above ``ground_z``)."""
    if len(ds.frames) < 2:
        return 0.0
    C = np.array([f.wTc[:3, 3] for f in ds.frames])
    h = np.maximum(C[:-1, 2] - ground_z, 1e-3)
    shift_px = ds.camera.fx * np.linalg.norm(np.diff(C[:, :2], axis=0), axis=1) / h
    return float(np.median(shift_px) / min(ds.camera.width, ds.camera.height))


def photo_set_reason(ds: Dataset) -> str | None:
    """Why ``ds`` is a sparse photo set for the photo path, or None (a video-rate or
    simulated flight, or a stereo dataset: the keyframe / stereo paths)."""
    from lorna_geo.colmap.evaluate import is_nadir  # at use: it brings in gtsam and OpenCV

    if ds.is_stereo or len(ds.frames) < 2:
        return None
    if (ds.root / IMPORT_MARKER).is_file():
        return f"photo set made by import-photos ({IMPORT_MARKER})"
    if (ds.root / "scenario.json").is_file() or not is_nadir(ds):
        return None
    share = median_image_shift(ds)
    if share >= MIN_SHIFT_SHARE:
        return (f"consecutive frames move {100 * share:.0f} % of the image (>= "
                f"{100 * MIN_SHIFT_SHARE:.0f} %): sparse photos")
    return None


def photo_set_path(ds: Dataset, compare: CompareConfig | None = None) -> PhotoSetPath | None:
    """The photo path for ``ds`` with the settings ``compare`` (``LornaConfig.photos``;
    default :class:`CompareConfig`), or None when ``ds`` is not a photo set."""
    reason = photo_set_reason(ds)
    if reason is None:
        return None
    log.info("reconstruct: %s", reason)
    return PhotoSetPath(reason, compare or CompareConfig())


@dataclass(eq=False)
class PhotoSetPath:
    """State of one photo-set reconstruction between :meth:`clouds` and :meth:`finish`.
    ``compare``: the settings of our SfM (``compare.ours``), COLMAP (``compare.colmap``)
    and the reference comparison."""

    reason: str
    compare: CompareConfig = field(default_factory=CompareConfig)
    ours: SfmRun | None = None
    level: dict[str, Any] = field(default_factory=dict)  # lorna_geo.colmap.level's figures

    def sfm(self, ds: Dataset, timer: StageTimer, progress: ProgressFn = null_progress) -> SfmRun:
        """Our SfM of the photos (kept for :meth:`clouds` and :meth:`finish`)."""
        from lorna_geo.colmap.ours import run_ours

        if self.ours is None:
            with timer("photo_sfm"):
                self.ours = run_ours(ds, self.compare.ours, progress=progress)
                self.level = _level(ds, self.ours)
        return self.ours

    def calibrated(self, ds: Dataset) -> Dataset:
        """``ds`` with the camera our SfM calibrated (:attr:`SfmRun.camera`, the lens the
        BA fitted: ``OursConfig.lens``), ``ds`` itself before :meth:`sfm` or when the SfM
        held the camera as given."""
        cam = self.ours.camera if self.ours is not None else ds.camera
        return ds if cam == ds.camera else ds.with_camera(cam)

    def sfm_width(self, ds: Dataset) -> int:
        """The width (px) our SfM sees the photos at (:func:`lorna_geo.colmap.ours.sfm_view`)."""
        from lorna_geo.colmap.ours import sfm_view

        return int(sfm_view(ds, self.compare.ours).camera.width)

    @staticmethod
    def dense_view(ds: Dataset, cfg: LornaConfig, width: int) -> tuple[Dataset, DenseConfig]:
        """The photos as the dense step and the plane sweep read them, and their dense
        settings: at ``width`` px, the image width of the resolution-aware choice
        (:func:`lorna_geo.sfm.resolution.resolve_config`: the limit rock's width, or the
        SfM's under profile fast) by a reduced decode, the SGBM then on them as they come
        (downscale 1); as stored, with the config's downscale, when that is not narrower."""
        import dataclasses

        if width >= ds.camera.width:
            return ds, cfg.sfm.dense
        return ds.at_width(width), dataclasses.replace(cfg.sfm.dense, downscale=1.0)

    def altitude_agl(self) -> tuple[float, str] | None:
        """The survey's height above the ground its SfM mapped: the median over registered
        photos of (camera height − the median height of the sparse points), with the source
        named; None before :meth:`sfm` or with fewer than 20 points. (Pose priors alone
        need not know the ground: a GPS altitude without a relative one puts the origin at
        the first photo, e.g. odm_data_lewis, 1 m "above ground" from 60 m up.)"""
        ours = self.ours
        if ours is None or len(ours.points) < 20 or not ours.wTc:
            return None
        ground = float(np.median(np.asarray(ours.points)[:, 2]))
        agl = float(np.median([T[2, 3] for T in ours.wTc.values()])) - ground
        if not (np.isfinite(agl) and agl > 0):
            return None
        return agl, (f"SfM: median camera height over the median of {len(ours.points)} "
                     "sparse points")

    def clouds(self, ds: Dataset, cfg: LornaConfig, timer: StageTimer, progress: ProgressFn,
               report: dict[str, Any]) -> tuple[list[PointCloud], dict[int, F64], dict[int, F64]]:
        """Our SfM (:meth:`sfm`, once) + dense pairs. Returns the world clouds, the refined
        poses and the priors of the registered frames (frame index → wTc), as
        ``_mono_clouds`` does."""
        from lorna_geo.colmap.nadir import dense_clouds

        report["mode"] = "photos"
        ours = self.sfm(ds, timer, progress)
        info: dict[str, Any] = {
            "reason": self.reason, "registered": len(ours.registered),
            "unregistered": ours.unregistered,
            "unregistered_reasons": dict(ours.unregistered_reasons), "points": int(len(ours.points)),
            "reprojection_error_median_px": float(np.nanmedian(ours.reprojection_errors_px()))
            if len(ours.obs_uv) else None,
            "seconds": ours.seconds, "stages_seconds": ours.stages, "notes": ours.notes,
            "incremental": dict(ours.incremental), "level": dict(self.level),
            "lens": dict(ours.lens)}
        report["photos"] = info
        clouds: list[PointCloud] = []
        res_px = (report.get("resolution") or {}).get("image_px") or (ds.camera.width,)
        view, dcfg = self.dense_view(ds, cfg, int(res_px[0]))
        info["dense_width_px"] = int(view.camera.width)
        if len(ours.registered) >= 2:
            kf = cfg.sfm.keyframes
            with timer("photo_dense"):
                results, dense = dense_clouds(
                    view, ours.wTc, dcfg, points=ours.points,
                    min_ratio=kf.min_baseline_ratio,
                    max_ratio=max(kf.max_baseline_ratio, PHOTO_MAX_BASELINE_RATIO),
                    progress=progress, max_axis_deg=PHOTO_MAX_AXIS_DEG,
                    sigma_cell_m=cfg.map.finest_resolution_m)
            clouds = [r.cloud for r in results if len(r.cloud)]
            info["dense"] = dense
        if not clouds and len(ours.registered) >= 2:
            # no pair rectifies (an oblique camera moving along its view: the epipoles lie
            # inside the images) or none gave points: the multi-view plane sweep
            with timer("photo_sweep"):
                clouds, info["sweep"] = _sweep(view, ours, cfg, progress)
        info["clouds"] = len(clouds)
        info["dense_points"] = int(sum(len(c) for c in clouds))
        if not clouds:
            why = [p["reason"] for p in (info.get("dense") or {}).get("skipped_pairs", [])
                   if "reason" in p]
            info["no_cloud_reason"] = (
                f"only {len(ours.registered)} photos registered" if len(ours.registered) < 2
                else "no registered pair of one leg within the baseline/depth band "
                     f"[{cfg.sfm.keyframes.min_baseline_ratio}, "
                     f"{max(cfg.sfm.keyframes.max_baseline_ratio, PHOTO_MAX_BASELINE_RATIO)}]"
                     f" with optical axes within {PHOTO_MAX_AXIS_DEG:g} deg"
                     + (f" gave points ({len(why)} in it were degenerate, e.g. {why[0]})"
                        if why else "")
                     + ("; nor did the multi-view plane sweep" if "sweep" in info else ""))
        idx = {f.image: k for k, f in enumerate(ds.frames)}
        refined = {idx[n]: T for n, T in ours.wTc.items()}
        priors = {k: ds.frames[k].wTc for k in refined}
        return clouds, refined, priors

    def finish(self, ds: Dataset, run: Path, layers: list[Dem], det: Detection,
               report: dict[str, Any], progress: ProgressFn = null_progress) -> str:
        """References, plots, ``debug.png`` over the mosaic; returns report.md's extra part."""
        from lorna_geo.colmap.evaluate import best_layer, evaluate, load_reference_cloud
        from lorna_geo.colmap.model import read_colmap_model, write_colmap_model
        from lorna_geo.colmap.pipeline import run_pycolmap
        from lorna_geo.colmap.report import make_plots, markdown

        cfg = self.compare
        rng = np.random.default_rng(cfg.seed)
        notes = list(self.ours.notes) if self.ours is not None else []
        ref = recorded_reference(ds)
        names = [f.image for f in ds.frames]
        colmap = None
        if (ds.root / COLMAP_MODEL_DIR).is_dir():
            colmap = read_colmap_model(ds.root / COLMAP_MODEL_DIR, "colmap", names, ds.camera)
            colmap.seconds = float("nan")
            notes.append(f"COLMAP reference: the dataset's {COLMAP_MODEL_DIR}/")
        elif ref.get("colmap"):
            colmap = run_pycolmap(ds, run / "colmap_work", cfg.colmap, cfg.seed, progress)
            notes.extend(colmap.notes)
        ref_cloud = None
        if ref.get("cloud"):
            if Path(ref["cloud"]).is_file():
                ref_cloud = load_reference_cloud(ds, ref["cloud"], rng)
            else:
                notes.append(f"reference cloud {ref['cloud']} (recorded by import-photos) is "
                             "absent; no DEM comparison")
        dense_dem = best_layer(layers)
        comp = evaluate(ds, self.ours, colmap, cfg, ref_cloud, dense_dem, notes, rng)
        sub = comp.report
        if ref.get("cloud"):
            sub.setdefault("reference_cloud", {})["path"] = str(ref["cloud"])
        if self.ours is not None and self.ours.wTc:
            write_colmap_model(self.ours, run / "ours_model")
        if colmap is not None and colmap.registered:
            write_colmap_model(colmap, run / "colmap_model")
        if comp.colmap_in_ours is not None:
            write_colmap_model(comp.colmap_in_ours, run / "colmap_model_aligned")
        radius = 1.0
        if isinstance(report.get("lander"), dict):
            from lorna_geo.core.lander import Lander

            radius = Lander(**report["lander"]).envelope_radius_m
        plots = make_plots(comp, run, run, footprint_radius_m=radius)
        # debug.png: lsd's detection panels above the sites on the image mosaic
        if "ours_debug" in plots:
            (run / plots.pop("ours_debug")).unlink(missing_ok=True)
        if "sites_on_mosaic" in plots:
            _stack_debug(run / "debug.png", run / plots["sites_on_mosaic"])
        sub["plots"] = plots
        report["reference_comparison"] = {k: v for k, v in sub.items()
                                          if k not in ("dataset", "images", "config")}
        md = markdown(comp, plots)
        # one level below reconstruct's own headings
        md = "\n".join(("#" + ln) if ln.startswith("#") else ln for ln in md.splitlines())
        md = md.replace("## COLMAP comparison", "## Photo set: references", 1)
        return "\n" + self._sfm_markdown(ds, report) + "\n" + md + "\n"

    def _sfm_markdown(self, ds: Dataset, report: dict[str, Any]) -> str:
        p = report.get("photos", {})
        L = ["## Photo-set path", "", f"- {self.reason}",
             f"- our SfM (SIFT, prior pairs, GTSAM BA with the priors): {p.get('registered')}"
             f"/{len(ds.frames)} registered, {p.get('points')} points, median reprojection "
             f"error {p.get('reprojection_error_median_px') or float('nan'):.3f} px, "
             f"{p.get('seconds', float('nan')):.1f} s",
             f"- dense pairs (photos read at {p.get('dense_width_px')} px): "
             f"{len((p.get('dense') or {}).get('pairs', []))} used, "
             f"{len((p.get('dense') or {}).get('skipped_pairs', []))} skipped; "
             f"{p.get('clouds')} clouds, {p.get('dense_points')} points"]
        chk = (p.get("dense") or {}).get("sigma_check") or {}
        if chk.get("compared", 0) >= 1:
            n = chk["compared"]
            L.append(f"- their σ checked where {n} pair{'s' if n > 1 else ''} of pairs that "
                     f"share no photo overlap ({chk['cell_m']:g} m cells): they differ by "
                     f"{chk['disagreement_m']:.3f} m, eq. 5.3 gave {chk['predicted_m']:.3f} m, "
                     f"so σ × {chk['scale']:.2f}")
        if p.get("lens"):
            from lorna_geo.colmap.lens import lens_text

            L.append(f"- lens not determined by the photos ({lens_text(p['lens'])}): the "
                     "camera held as given" if p["lens"].get("held") else
                     f"- lens calibrated in the BA (the dense pairs use it): "
                     f"{lens_text(p['lens'])}")
        sw = p.get("sweep")
        if sw:
            L.append(f"- no rectified pair gave points: multi-view plane sweep at "
                     f"{sw.get('cell_m', float('nan')):g} m, {sw.get('swept', 0)} of "
                     f"{sw.get('tiles', 0)} tiles swept, {sw.get('points', 0)} points"
                     + (f" (skipped: {', '.join(f'{k} {v}' for k, v in sw['skipped'].items())})"
                        if sw.get("skipped") else ""))
        if p.get("no_cloud_reason"):
            L.append(f"- no cloud: {p['no_cloud_reason']}")
        lv = p.get("level") or {}
        # (a levelled frame is among the SfM's notes, which the report lists)
        if not lv.get("leveled") and "ground_tilt_deg" in lv:
            L.append(f"- frame kept: ground plane {lv['ground_tilt_deg']:.1f}° from level, cameras "
                     f"{lv['axes_from_priors_deg']:.1f}° from their priors (σ "
                     f"{lv['prior_tilt_sigma_deg']:.1f}°), {lv['axes_from_ground_normal_deg']:.1f}° "
                     "from the ground's normal")
        rep = read_import_report(ds.root)
        hint = _width_hint(report.get("resolution") or {}, rep)
        if hint:
            L.append(hint)
        if rep is not None:
            yc = (rep.get("yaw_check") or {})
            fixed = yc.get("corrected_deg") or {}
            if yc.get("gauge"):
                L.append(f"- import-photos yaw check ({yc['gauge']}, "
                         f"{yc.get('gauge_pairs', 0)} pairs): "
                         + (", ".join(f"{k} {v:+.1f}°" for k, v in fixed.items()) + " corrected"
                            if fixed else "no EXIF/XMP yaw contradicted"))
        return "\n".join(L) + "\n"


def _width_hint(resolution: dict[str, Any], import_report: dict[str, Any] | None) -> str | None:
    """report.md's line when the photos were imported too coarse to resolve the lander's
    limit rock: the ``import-photos --width`` that would (never more than the photos
    hold, from the import report's widths)."""
    from lorna_geo.sfm.resolution import Resolution

    try:
        r = Resolution(**resolution)
    except TypeError:
        return None
    width = r.width_for_limit_rock()
    if width is None:
        return None
    full = None
    try:
        meta = ((import_report or {}).get("metadata") or {}).values()
        full = min(int(m["width"]) for m in meta if m.get("width")) if meta else None
    except (TypeError, ValueError, KeyError, AttributeError):
        full = None
    rock = f"{100 * r.limit_rock_width_m:.0f} cm"
    msg = (f"- at {100 * r.ground_pixel_m:.1f} cm per pixel the dense step resolves rocks from "
           f"{100 * r.resolved_px * r.ground_pixel_m:.0f} cm wide ({r.resolved_px:g} px); the "
           f"lander's limit rock (~{rock}) needs photos {width} px wide")
    if full is not None and width > full:
        return msg + f", more than the {full} px the camera took: narrower rocks stay p_safe's prior"
    return msg + (f": `import-photos --width {width}`" + (f" (the photos are {full} px)" if full else ""))


def _sweep(ds: Dataset, ours: SfmRun, cfg: LornaConfig, progress: ProgressFn
           ) -> tuple[list[PointCloud], dict[str, Any]]:
    """:func:`lorna_geo.sfm.sweep.sweep_clouds` over the registered photos at the map's
    finest cell, over the ground the photos see finely enough: the sparse points within
    ``SWEEP_GSD_CELLS`` map cells of ground pixel (range ≤ f × that) of a registered
    camera, their 2nd–98th percentiles, at most ``MAX_MAP_CELLS`` cells a side round their
    median. The summary's ``bounds_m`` is the window (``reconstruct`` centres its map there:
    an oblique camera sees ground far from below itself)."""
    from lorna_geo.sfm.resolution import MAX_MAP_CELLS
    from lorna_geo.sfm.sweep import sparse_point_sigma, sweep_clouds

    names = [f.image for f in ds.frames if f.image in ours.wTc]
    idx = {f.image: k for k, f in enumerate(ds.frames)}
    P = np.asarray(ours.points, np.float64).reshape(-1, 3)
    # each point's own σ (eq. 5.3 over its track at the SfM's reprojection precision, the
    # 68th percentile of its errors): the sweep's check weighs its residuals by it
    err = ours.reprojection_errors_px()
    err = err[np.isfinite(err)]
    sigma_px = float(np.percentile(err, 68)) if len(err) else 1.0
    C_obs = np.array([ours.wTc[ours.images[i]][:3, 3] if ours.images[i] in ours.wTc
                      else np.full(3, np.nan) for i in ours.obs_image]).reshape(-1, 3)
    S = sparse_point_sigma(P, ours.obs_point, C_obs, ours.camera.focal_px, sigma_px)
    fin = np.isfinite(P).all(axis=1)
    P, S = P[fin], S[fin]
    cell = float(cfg.map.finest_resolution_m)
    C = np.array([ours.wTc[n][:3, 3] for n in names])
    if len(P):
        near = np.min(np.linalg.norm(P[:, None, :] - C[None, :, :], axis=-1), axis=1)
        keep = near <= ds.camera.focal_px * SWEEP_GSD_CELLS * cell
        P, S = P[keep], S[keep]
    if len(P) < 20:
        return [], {"skipped": {"too_few_sparse_points_in_range": len(P)}}
    lo = np.percentile(P[:, :2], 2.0, axis=0)
    hi = np.percentile(P[:, :2], 98.0, axis=0)
    mid, half = np.median(P[:, :2], axis=0), 0.5 * MAX_MAP_CELLS * cell
    lo, hi = np.maximum(lo, mid - half), np.minimum(hi, mid + half)
    if not (hi > lo).all():
        return [], {"skipped": {"degenerate_window": len(P)}}
    bounds = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
    images = [ds.load_image(idx[n], grayscale=True) for n in names]
    clouds, summary = sweep_clouds(images, [ours.wTc[n] for n in names], ds.camera, P, cell,
                                   bounds=bounds, progress=progress,
                                   timestamp=float(ds.frames[idx[names[-1]]].timestamp),
                                   point_sigma=S)
    summary["bounds_m"] = list(bounds)
    summary["sparse_sigma_px"] = sigma_px
    return clouds, summary


def _level(ds: Dataset, ours: SfmRun) -> dict[str, Any]:
    """:func:`lorna_geo.colmap.level.level_to_ground` with the dataset's priors and their
    tilt σ (``priors_sigma.csv``, the larger of the camera-x and -y rotation σ)."""
    from lorna_geo.colmap.level import level_to_ground
    from lorna_geo.dataset.priors import read_prior_sigmas

    sig = read_prior_sigmas(ds.root)
    if not sig:
        return {"leveled": False, "reason": "the dataset has no priors_sigma.csv"}
    tilt = {k: float(np.degrees(max(v.sigma_rot_rad[0], v.sigma_rot_rad[1])))
            for k, v in sig.items()}
    return level_to_ground(ours, {f.image: f.wTc for f in ds.frames}, tilt)


def _stack_debug(debug: Path, mosaic_png: Path) -> None:
    """Replace ``debug`` by itself above ``mosaic_png`` (both scaled to one width)."""
    import cv2

    from lorna_geo.core.io import atomic_path

    top, bottom = cv2.imread(str(debug)), cv2.imread(str(mosaic_png))
    if top is None or bottom is None:
        return
    w = max(top.shape[1], bottom.shape[1])

    def fit(img: NDArray[np.uint8]) -> NDArray[np.uint8]:
        s = w / img.shape[1]
        img = cv2.resize(img, (w, int(round(img.shape[0] * s))), interpolation=cv2.INTER_AREA
                         if s < 1 else cv2.INTER_LINEAR)
        return img

    both = np.vstack([fit(top), fit(bottom)])
    with atomic_path(debug) as tmp:
        ok, buf = cv2.imencode(".png", both)
        if ok:
            Path(tmp).write_bytes(buf.tobytes())


__all__ = ["PhotoSetPath", "median_image_shift", "photo_set_path", "photo_set_reason",
           "recorded_reference"]
