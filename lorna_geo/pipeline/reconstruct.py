"""``lorna-geo reconstruct DATASET --out RUN``: images → depth → map → landing sites.

A monocular dataset goes through keyframe SfM (:class:`lorna_geo.sfm.pipeline.KeyframeSfM`:
tracking with a sliding-window bundle adjustment, then one bundle adjustment over every
keyframe and the dense pairs from those poses); a stereo dataset (``camera.stereo``) through
the stereo rig node, frame by frame, with the input poses. The clouds are fused into the
multi-resolution map, landing sites are detected on its layers (with
``sfm.multiview.enabled``, each candidate of a monocular flight must also pass the
multi-view check of :mod:`lorna_geo.sfm.multiview` on the keyframes), and the run folder
gets the outputs of DESIGN §4, the keyframes' refined poses (``frames_refined.csv``,
frames.csv columns) and a report: pose error against ground truth before and after the
bundle adjustment, DEM error, site precision, the time of every stage.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Collection
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lorna_geo.config import LornaConfig
from lorna_geo.core.dem import Dem
from lorna_geo.core.errors import DatasetError
from lorna_geo.core.io import atomic_write_text
from lorna_geo.core.lander import Lander, load_lander
from lorna_geo.core.pointcloud import PointCloud
from lorna_geo.core.poses import inverse, relative_rotation_error_deg
from lorna_geo.core.progress import ProgressFn, null_progress
from lorna_geo.core.run import StageTimer, prepare_run_dir, write_report
from lorna_geo.dataset.contract import Dataset, Frame, read_dataset, write_frames_csv
from lorna_geo.pipeline.depth_figures import _dense_figures, _depth_stats

log = logging.getLogger(__name__)

F64 = NDArray[np.float64]


# --- pose metrics -----------------------------------------------------------------------
def pose_errors(est: dict[int, F64], truth: list[F64]) -> dict[str, float]:
    """Errors of poses ``est`` (frame index → wTc) against ``truth`` (all frames):
    absolute position (median / RMSE, m), rotation (median, deg), and between consecutive
    entries: the relative displacement error |Δc_est − Δc_true| and the RPE translation
    (TUM: translation of (T_i⁻¹T_j)_true⁻¹ · (T_i⁻¹T_j)_est), medians (m)."""
    ks = sorted(est)
    if not ks:
        return {}
    pos = np.array([np.linalg.norm(est[k][:3, 3] - truth[k][:3, 3]) for k in ks])
    rot = np.array([relative_rotation_error_deg(truth[k][:3, :3], est[k][:3, :3]) for k in ks])
    out = {"n": len(ks), "position_median_m": float(np.median(pos)),
           "position_rmse_m": float(np.sqrt(np.mean(pos**2))),
           "rotation_median_deg": float(np.median(rot))}
    if len(ks) >= 2:
        disp, rpe = [], []
        for i, j in zip(ks[:-1], ks[1:], strict=True):
            disp.append(np.linalg.norm((est[j][:3, 3] - est[i][:3, 3])
                                       - (truth[j][:3, 3] - truth[i][:3, 3])))
            E = inverse(inverse(truth[i]) @ truth[j]) @ (inverse(est[i]) @ est[j])
            rpe.append(np.linalg.norm(E[:3, 3]))
        out["relative_displacement_median_m"] = float(np.median(disp))
        out["rpe_translation_median_m"] = float(np.median(rpe))
    return out


def _ratio(a: dict[str, float], b: dict[str, float], key: str) -> float | None:
    if key in a and key in b and b[key] > 0:
        return float(a[key] / b[key])
    return None


# --- truth for site precision ------------------------------------------------------------
def resolvable_truth(dem: Dem, rocks: list[Any], lander: Lander, gsd_m: float,
                     at_xy: NDArray[np.floating] | None = None) -> NDArray[np.bool_]:
    """True safe mask (on the grid of ``dem``) counting only hazards a camera with ground
    sample distance ``gsd_m`` can resolve: rocks no taller or no wider than two ground
    pixels are taken out of the true DEM (their cells replaced by the ground around them,
    a normalised Gaussian convolution) before the exact hazard maps are recomputed.
    ``at_xy`` (N, 2): evaluate only around these points (the rest of the mask is False) —
    enough for site precision and much faster than the whole DEM."""
    import cv2

    from lorna_geo.sim.ground_truth import hazard_maps

    h = np.asarray(dem.height, dtype=np.float32)
    r = dem.resolution
    mask = np.zeros(h.shape, np.uint8)
    for rk in rocks:
        if rk.height <= 2 * gsd_m or rk.diameter <= 2 * gsd_m:
            i = int((rk.y - dem.y0) / r)
            j = int((rk.x - dem.x0) / r)
            cv2.circle(mask, (j, i), max(1, int(np.ceil(0.65 * rk.diameter / r))), 1, -1)
    keep = (mask == 0).astype(np.float32)
    sig = max(1.0, 1.0 / r)  # 1 m: wider than the rocks taken out
    num = cv2.GaussianBlur(np.where(keep > 0, h, 0).astype(np.float32), (0, 0), sig)
    den = cv2.GaussianBlur(keep, (0, 0), sig)
    with np.errstate(invalid="ignore", divide="ignore"):
        bg = num / den
    hr = np.where((mask > 0) & (den > 1e-3), np.minimum(h, bg), h).astype(np.float32)
    if at_xy is None:
        return hazard_maps(Dem(hr, dem.x0, dem.y0, r), lander).safe
    out = np.zeros(h.shape, bool)
    half = int(np.ceil((lander.envelope_radius_m + 1.0) / r)) + 2
    for x, y in np.asarray(at_xy, dtype=float).reshape(-1, 2):
        i, j = int((y - dem.y0) / r), int((x - dem.x0) / r)
        i0, j0 = max(0, i - half), max(0, j - half)
        i1, j1 = min(h.shape[0], i + half + 1), min(h.shape[1], j + half + 1)
        if i1 <= i0 or j1 <= j0:
            continue
        sub = Dem(hr[i0:i1, j0:j1], dem.x0 + j0 * r, dem.y0 + i0 * r, r)
        safe = hazard_maps(sub, lander).safe
        out[i0:i1, j0:j1] |= safe
    return out


def _scenario_terrain(ds: Dataset) -> Any | None:
    """The simulated terrain of a dataset made by ``lorna-geo simulate`` (from its
    scenario.json), or None."""
    p = ds.root / "scenario.json"
    if not p.is_file():
        return None
    try:
        from lorna_geo.core import config as cfgmod
        from lorna_geo.sim.scenarios import ScenarioConfig, build_terrain

        meta = json.loads(p.read_text())
        scn = cfgmod.from_dict(ScenarioConfig, meta["scenario"])
        return build_terrain(scn, int(meta.get("seed", 0)))
    except Exception as e:  # noqa: BLE001 - the resolvable-hazard score is optional
        log.warning("cannot rebuild the scenario terrain from %s: %s", p, e)
        return None


# --- the run -----------------------------------------------------------------------------
def export_layer_with_data(layers: list[Dem], k: int) -> int | None:
    """The layer written as cloud.ply: ``k`` (map.export_layer, −1 = finest) when it has an
    observed cell, else the finest layer that has one, None when none has. From high up
    every point's footprint is coarser than the finest layer, which stays empty by the
    level-of-detail rule: exporting it failed the whole run after half its files."""
    n = len(layers)
    want = k % n if n else 0

    def has_data(i: int) -> bool:
        d = layers[i]
        obs = np.isfinite(np.asarray(d.height))
        if d.observed is not None:
            obs &= np.asarray(d.observed, bool)
        return bool(obs.any())

    if n and has_data(want):
        return want
    return next((i for i in range(n - 1, -1, -1) if has_data(i)), None)


def _write_map_files(run: Path, m: Any, layers: list[Dem], export_layer: int,
                     timer: StageTimer) -> int | None:
    """``dem_layer{k}.npz`` of every layer and ``cloud.ply`` of
    :func:`export_layer_with_data` (an empty PLY without observed cells) into ``run``;
    returns the exported layer."""
    from lorna_geo.map import open3d_io

    with timer("write_map"):
        m.write_layers(run)
        k_cloud = export_layer_with_data(layers, export_layer)
        if k_cloud is None:
            write_empty_ply(run / "cloud.ply")
        else:
            open3d_io.write_cloud_ply(run / "cloud.ply", m.export_cloud(k_cloud))
    return k_cloud


def write_empty_ply(path: str | Path) -> None:
    """A valid PLY with no vertices (Open3D refuses to write an empty cloud): the run
    folder keeps the same files whatever the flight saw."""
    atomic_write_text(path, "ply\nformat ascii 1.0\ncomment lorna_geo: the map has no observed "
                      "cell\nelement vertex 0\nproperty double x\nproperty double y\n"
                      "property double z\nproperty double sigma\nend_header\n")


class _MapFeed:
    """The run's map and its fusion counts, fused one cloud after the other; a monocular
    flight's clouds go in as the dense pass makes them (:func:`_mono_clouds`), so the map
    fuses a pair while the workers triangulate the next ones."""

    def __init__(self, cfg: LornaConfig, centre: F64, cams: F64) -> None:
        from lorna_geo.map.multires import MultiResMap

        self.m = MultiResMap(cfg.map, center_xy=centre)
        span = float(np.ptp(cams[:, :2], axis=0).max()) if len(cams) > 1 else 0.0
        if span > self.m.extent_m:
            log.warning("the flight spans %.0f m but the map window is %.0f m: the ends fall "
                        "outside (raise map.size_m)", span, self.m.extent_m)
        self.fused = {"accepted": 0, "rejected_invalid": 0, "rejected_gate": 0}

    def __call__(self, c: PointCloud) -> None:
        st = self.m.fuse(c, timestamp=c.timestamp or 0.0)
        d = st.to_dict()
        for key in self.fused:
            self.fused[key] += int(d.get(key, 0))


def _mono_clouds(ds: Dataset, cfg: LornaConfig, timer: StageTimer, progress: ProgressFn,
                 report: dict[str, Any], feed: _MapFeed | None = None
                 ) -> tuple[list[PointCloud], dict[int, F64], dict[int, F64],
                            dict[int, NDArray[np.uint8]], Future[dict[str, Any]]]:
    """Clouds, refined keyframe poses, their priors and the keyframes' grey images (all by
    frame index) of a monocular flight, and the clouds' figures being computed beside the
    caller's next stages (:func:`_dense_figures`, for the report). ``feed``: gets each
    cloud as soon as it is done (in the order of the returned list)."""
    from lorna_geo.sfm.pipeline import KeyframeSfM

    sfm = KeyframeSfM(ds.camera, cfg.sfm, dense_online=False, keep_history=True)
    n = len(ds.frames)
    frames_out = []
    for k, fr in enumerate(ds.frames):
        with timer("load"):
            img = ds.load_image(k, grayscale=True)
        with timer("sfm_tracking"):
            r = sfm.add_frame(img, fr.wTc, fr.timestamp, ds.range_of(k))
        frames_out.append({"image": fr.image, "keyframe": r.is_keyframe, "skipped": r.skipped,
                           "reason": r.reason, "tracked": r.n_tracked,
                           "reproj_rmse_px": None if r.ba is None else r.ba.reproj_rmse_px})
        progress(k + 1, n, f"tracking {fr.image}")
    with timer("sfm_global_ba_and_dense"):
        g = sfm.finalize(dense=True, progress=progress,
                         on_cloud=None if feed is None else lambda _, d: feed(d.cloud))
    st = sfm.stats
    report["sfm"] = {
        "frames": st.n_frames, "skipped": st.n_skipped, "keyframes": st.n_keyframes,
        "restarts": st.n_restarts, "clouds": len(g.clouds),
        "rangefinder": {"returns": len(ds.ranges), "used": cfg.sfm.keyframes.use_rangefinder,
                        "range_factors_global_ba": st.n_ranges},
        "points": int(sum(len(d.cloud) for _, d in g.clouds)),
        "reasons": dict(st.reasons), "finalize_reasons": g.reasons,
        "global_ba": None if g.ba is None else {
            "reproj_rmse_px": g.ba.reproj_rmse_px, "reproj_rmse_initial_px": g.ba.reproj_rmse_initial_px,
            "iterations": g.ba.iterations, "points": g.ba.n_points_in_graph,
            "observations": g.ba.n_observations, "seconds": g.ba.seconds},
        "median_sigma_z_m": None, "median_sigma_z_disparity_m": None,
        "frames_detail": frames_out,
    }
    if not g.clouds:
        report["sfm"]["no_cloud_reason"] = (g.reasons[0] if g.reasons else
                                            st.reasons.most_common(1)[0][0] if st.reasons else "")
    if ds.has_true_depth and g.clouds:
        report["depth_error"] = None  # (its place in the report; filled by the figures)
    # the σ medians and the depth error are figures only (nothing downstream reads them):
    # on a ×2 flight's ~15 M points they cost as much as the map and the detection, so they
    # run beside them
    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="reconstruct-figures")
    figures = pool.submit(_dense_figures, ds, list(g.clouds), list(sfm.pair_plans), timer)
    pool.shutdown(wait=False)  # the one task runs to its end
    if ds.true_frames is not None and sfm.pair_poses:
        # the live (sliding-window) estimate: consecutive keyframes as last solved together
        T = [f.wTc for f in ds.true_frames]
        disp, rpe, disp0 = [], [], []
        ks = sorted(g.wTc)
        for i, j in zip(ks[:-1], ks[1:], strict=True):
            if (i, j) not in sfm.pair_poses:
                continue
            A, B = sfm.pair_poses[(i, j)]
            e2 = pose_errors({0: A, 1: B}, [T[i], T[j]])
            e0 = pose_errors({0: ds.frames[i].wTc, 1: ds.frames[j].wTc}, [T[i], T[j]])
            disp.append(e2["relative_displacement_median_m"])
            rpe.append(e2["rpe_translation_median_m"])
            disp0.append(e0["relative_displacement_median_m"])
        if disp:
            report["pose_error_keyframes_window"] = {
                "pairs": len(disp), "relative_displacement_median_m": float(np.median(disp)),
                "rpe_translation_median_m": float(np.median(rpe)),
                "prior_relative_displacement_median_m": float(np.median(disp0)),
                "relative_displacement_ratio": float(np.median(disp0) / np.median(disp))}
    priors = {k: ds.frames[k].wTc for k in g.wTc}
    images = {kf.index: kf.image for kf in sfm.history}
    return [d.cloud for _, d in g.clouds], g.wTc, priors, images, figures


def _stereo_clouds(ds: Dataset, cfg: LornaConfig, timer: StageTimer, progress: ProgressFn,
                   report: dict[str, Any]) -> list[PointCloud]:
    from lorna_geo.sfm.dense import depth_errors
    from lorna_geo.sfm.stereo_rig import StereoRigNode

    node = StereoRigNode(ds.camera, cfg.sfm.dense, cfg.sfm.stereo)
    clouds: list[PointCloud] = []
    errs: list[F64] = []
    sig: list[F64] = []
    empty: dict[str, int] = {}
    n = len(ds.frames)
    for k, fr in enumerate(ds.frames):
        with timer("load"):
            left = ds.load_image(k, grayscale=True)
            right = ds.load_image(k, right=True, grayscale=True)
        with timer("stereo"):
            c = node.process(left, right, fr.wTc, fr.timestamp)
        if len(c):
            clouds.append(c)
            res = node.last_result
            if ds.has_true_depth and res is not None:
                zmax = node.max_useful_altitude_m()
                keep = res.depth <= zmax
                sub = dataclasses.replace(res, points_cam=res.points_cam[keep],
                                          sigma_z=res.sigma_z[keep])
                e, s = depth_errors(sub, ds.camera, ds.load_depth(k, true=True))
                errs.append(e)
                sig.append(s)
        else:
            empty[node.last.reason] = empty.get(node.last.reason, 0) + 1
        progress(k + 1, n, f"stereo {fr.image}")
    report["stereo"] = {"frames": n, "clouds": len(clouds),
                        "points": int(sum(len(c) for c in clouds)),
                        "max_useful_altitude_m": node.max_useful_altitude_m(),
                        "empty_frames": empty}
    if errs:
        report["depth_error"] = _depth_stats(errs, sig, sig)
    return clouds


def flight_altitude_agl(ds: Dataset, cfg: LornaConfig) -> tuple[float, str]:
    """The flight's altitude above ground before any reconstruction: the median range-finder
    return (a nadir camera's boresight range), else the priors' median height above
    ``sfm.keyframes.ground_z_guess_m``; with the source named."""
    rng = [r for r, _ in (v for v in ds.ranges.values() if v is not None) if np.isfinite(r)]
    if rng:
        return float(np.median(rng)), f"median of {len(rng)} range-finder returns"
    z = float(np.median([f.wTc[2, 3] for f in ds.frames]))
    return z - cfg.sfm.keyframes.ground_z_guess_m, "pose priors above sfm.keyframes.ground_z_guess_m"


def _scenario_rock_abundance(ds: Dataset) -> float | None:
    """Golombek k of a simulated dataset's terrain (scenario.json), or None. A procedural
    terrain's k is the one its rocks were drawn with; a HiRISE DTM is rendered as loaded
    (resampled from its ~1 m posting, no rocks placed on it), so the rendered ground holds
    no rock under a metre: k 0. A challenge DEM's rocks are its own (unknown k): None."""
    p = ds.root / "scenario.json"
    if not p.is_file():
        return None
    try:
        scn = json.loads(p.read_text())["scenario"]
        source = scn.get("source", "procedural")
        if source == "hirise":
            return 0.0
        if source != "procedural":
            return None
        return float(scn.get("terrain", {}).get("rock_abundance_k", 0.0))
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        log.warning("cannot read the rock abundance of %s: %s", p, e)
        return None


def resolve_run_config(ds: Dataset, cfg: LornaConfig, lander: Lander, profile: str = "auto",
                       pinned: Collection[str] = (), altitude: tuple[float, str] | None = None,
                       photos: bool = False, photo_min_width_px: int = 1000
                       ) -> tuple[LornaConfig, Lander, Any]:
    """The run's config and lander after the resolution-aware choice
    (:func:`lorna_geo.sfm.resolution.resolve_config`) for this dataset's camera and
    altitude, with a simulated dataset's own rock abundance as p_safe's prior (unless the
    config sets it). ``altitude``: (m above ground, source) when known better than
    :func:`flight_altitude_agl` (a photo survey's SfM); ``photos``: the photo-set path."""
    from lorna_geo.sfm.resolution import resolve_config

    k = _scenario_rock_abundance(ds)
    if (k is not None and "lsd.rock_abundance_k" not in pinned
            and cfg.lsd.rock_abundance_k == LornaConfig().lsd.rock_abundance_k):
        cfg = dataclasses.replace(cfg, lsd=dataclasses.replace(cfg.lsd, rock_abundance_k=k))
        pinned = {*pinned, "lsd.rock_abundance_k"}
    agl, src = altitude if altitude is not None else flight_altitude_agl(ds, cfg)
    xy = np.array([f.wTc[:2, 3] for f in ds.frames])
    track = float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()) if len(xy) > 1 else 0.0
    span = float(np.ptp(xy, axis=0).max()) if len(xy) > 1 else 0.0
    return resolve_config(ds.camera, agl, lander, cfg, profile, pinned, altitude_source=src,
                          stereo=ds.is_stereo, track_length_m=track, photos=photos,
                          survey_span_m=span if photos else None,
                          photo_min_width_px=photo_min_width_px)


def reconstruct(dataset: str | Path | Dataset, out: str | Path, config: LornaConfig | None = None,
                lander: Lander | str = "default", progress: ProgressFn = null_progress,
                profile: str = "auto", pinned: Collection[str] = ()) -> dict[str, Any]:
    """Run the whole offline pipeline on a dataset and write the run folder ``out``.
    ``profile``: "auto" (default) picks the resolution-aware settings for the dataset's
    camera and altitude, keeping every knob the config sets (a value other than the
    default, or a dotted key in ``pinned``); "fast": the config as given.
    Returns the report (also written as report.json / report.md).

    numpy's huge-page advice is off meanwhile (:mod:`lorna_geo.pipeline.hugepages`: the
    kernel's share of an auto run's CPU went from a fifth to a twentieth)."""
    from lorna_geo.pipeline.hugepages import numpy_hugepages_off

    with numpy_hugepages_off():
        return _reconstruct(dataset, out, config, lander, progress, profile, pinned)


def _reconstruct(dataset: str | Path | Dataset, out: str | Path, config: LornaConfig | None,
                 lander: Lander | str, progress: ProgressFn, profile: str,
                 pinned: Collection[str]) -> dict[str, Any]:
    from lorna_geo.lsd.detect import detect_sites
    from lorna_geo.lsd.output import write_detection
    from lorna_geo.lsd.scoring import site_precision
    from lorna_geo.map.fuse import dem_error

    cfg = config or LornaConfig()
    t_start = time.perf_counter()
    timer = StageTimer()
    with timer("load"):
        ds = dataset if isinstance(dataset, Dataset) else read_dataset(dataset, check_images=True)
    if not ds.frames:
        raise DatasetError(ds.root / "frames.csv", "the dataset has no frames")
    lander_obj = lander if isinstance(lander, Lander) else load_lander(lander)
    from lorna_geo.colmap.photoset import photo_set_path

    # sparse, large-motion photo sets (import-photos) take the descriptor-matching path;
    # its SfM runs first, as it knows the height above the ground the priors may not
    photo = photo_set_path(ds, cfg.photos)  # None for stereo sets and video-rate flights
    agl = None
    oblique = None
    min_width = 1000
    if photo is not None:
        photo.sfm(ds, timer, progress)
        # from here on, the lens as the SfM calibrated it (dense pairs, sweep, mosaic)
        ds = photo.calibrated(ds)
        agl = photo.altitude_agl()
        oblique = _oblique_view(photo, ds)
        if oblique is not None and oblique.oblique:
            # tilted photos: the ground pixel at the image centres' slant range and
            # incidence (lorna_geo.sfm.oblique), not the height above the ground over f
            agl = (oblique.nadir_equivalent_altitude_m(),
                   f"nadir equivalent of the SfM's {oblique.text(ds.camera.focal_px)} "
                   f"at {ds.camera.width} px")
        min_width = photo.sfm_width(ds)
    cfg, lander_obj, resolution = resolve_run_config(ds, cfg, lander_obj, profile, pinned,
                                                     altitude=agl, photos=photo is not None,
                                                     photo_min_width_px=min_width)
    run = prepare_run_dir(out, cfg)
    report: dict[str, Any] = {"command": "reconstruct", "dataset": str(ds.root),
                              "mode": "stereo" if ds.is_stereo else "sfm",
                              "frames": len(ds.frames), "lander": dataclasses.asdict(lander_obj),
                              "resolution": resolution.to_dict()}
    truth = [f.wTc for f in ds.true_frames] if ds.true_frames is not None else None
    refined: dict[int, F64] = {}
    kf_images: dict[int, NDArray[np.uint8]] = {}  # the SfM's keyframes (video-rate flights)
    figures: Future[dict[str, Any]] | None = None  # the dense clouds' figures (mono SfM)
    feed: _MapFeed | None = None  # the map, when the SfM fuses into it (mono SfM)
    if ds.is_stereo:
        clouds = _stereo_clouds(ds, cfg, timer, progress, report)
    else:
        if photo is not None:
            clouds, refined, priors = photo.clouds(ds, cfg, timer, progress, report)
        else:
            cams = np.array([f.wTc[:3, 3] for f in ds.frames])
            feed = _MapFeed(cfg, cams[:, :2].mean(axis=0), cams)
            clouds, refined, priors, kf_images, figures = _mono_clouds(ds, cfg, timer, progress,
                                                                       report, feed)
        if refined:  # the keyframes' bundle-adjusted poses, for stages rerun on this folder
            write_frames_csv(run / "frames_refined.csv",
                             [Frame(ds.frames[k].image, ds.frames[k].timestamp, refined[k])
                              for k in sorted(refined)])
        if truth is not None and refined:
            before, after = pose_errors(priors, truth), pose_errors(refined, truth)
            report["pose_error_keyframes"] = {
                "before_ba": before, "after_ba": after,
                "relative_displacement_ratio": _ratio(before, after, "relative_displacement_median_m"),
                "rpe_ratio": _ratio(before, after, "rpe_translation_median_m")}

    # --- map ---------------------------------------------------------------------------
    with timer("map"):
        cams = np.array([f.wTc[:3, 3] for f in ds.frames])
        centre = cams[:, :2].mean(axis=0)
        swept = (report.get("photos") or {}).get("sweep") or {}
        if clouds and swept.get("bounds_m"):
            # oblique photos: the swept ground lies ahead of the cameras, not below them
            x_lo, y_lo, x_hi, y_hi = swept["bounds_m"]
            centre = np.array([0.5 * (x_lo + x_hi), 0.5 * (y_lo + y_hi)])
            size = max(cfg.map.size_m, x_hi - x_lo, y_hi - y_lo)
            if oblique is not None and oblique.oblique:
                # (the window resolve_config sized from a nadir footprint, image width ×
                # ground pixel, is not what tilted photos see: the swept ground is)
                size = max(x_hi - x_lo, y_hi - y_lo) + 2.0 * cfg.map.finest_resolution_m
            cfg = dataclasses.replace(cfg, map=dataclasses.replace(cfg.map, size_m=float(size)))
            prepare_run_dir(run, cfg)  # config.yaml: the window the map really has
        if feed is None:  # (a monocular flight's map has its clouds already)
            feed = _MapFeed(cfg, centre, cams)
            for c in clouds:
                feed(c)
        m, fused = feed.m, feed.fused
        layers = m.layer_dems()
    report["map"] = {"n_layers": m.n_layers, "resolutions_m": list(m.resolutions),
                     "extent_m": m.extent_m, "observed_cells": list(m.n_observed()),
                     "points": fused}
    # --- landing sites (the map's files written beside them) -------------------------
    # The detection reads the layers, not the files: the npz compression and the PLY
    # (zlib and Open3D release the GIL) run while the multi-view check sweeps.
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="reconstruct-map-files") as files:
        map_files = files.submit(_write_map_files, run, m, layers, cfg.map.export_layer, timer)
        alt = float(np.median(cams[:, 2]))
        mv_check = None
        if cfg.sfm.multiview.enabled and kf_images and refined:
            from lorna_geo.sfm.multiview import MultiViewSiteCheck

            ks = sorted(refined)
            mv_check = MultiViewSiteCheck([kf_images[k] for k in ks], [refined[k] for k in ks],
                                          ds.camera, lander_obj, cfg.sfm.multiview)
        gsd = _ground_pixel_at_detection(layers, alt, resolution.focal_px,
                                         resolution.ground_pixel_m)
        if oblique is not None and oblique.oblique:
            gsd = resolution.ground_pixel_m  # tilted photos: camera height over f is not it
        with timer("detect"):
            det = detect_sites(layers, lander_obj, cfg.lsd, altitude_m=alt,
                               timestamp=float(ds.frames[-1].timestamp), verify=mv_check,
                               ground_pixel_m=gsd)
        with timer("write_sites"):
            write_detection(run, det, layers[det.layer] if det.layer >= 0 else layers[-1])
    report["map"]["cloud_layer"] = map_files.result()
    if ds.origin is not None:  # georeferenced outputs (DESIGN §4); skipped without 'geo'
        from lorna_geo.pipeline.georef import write_georeferenced

        with timer("write_georef"):
            report["georef"] = write_georeferenced(run, ds.origin, layers, det.sites,
                                                   cfg.map.export_layer if clouds else None)
    report["sites"] = {"n": len(det.sites), "layer": det.layer, "reason": det.reason,
                       "candidates": len(det.candidates), "min_p_safe": cfg.lsd.min_p_safe,
                       "ground_pixel_m": gsd, "p_subresolution_prior": det.p_subres,
                       "best": [s.to_dict() for s in det.sites[:5]]}
    if mv_check is not None:
        decided = [c for _, c in mv_check.checks if c.roughness_m is not None]
        report["sites"]["multiview_check"] = {
            "checked": len(mv_check.checks), "rejected": det.rejected_verify,
            "undecided_few_views": len(mv_check.checks) - len(decided),
            "keep_undecided": cfg.sfm.multiview.keep_undecided,
            "limit_m": mv_check.limit_m, "retention": cfg.sfm.multiview.retention,
            "median_views": float(np.median([c.n_views for c in decided])) if decided else None,
            "seconds_per_check": mv_check.seconds / max(1, len(mv_check.checks)),
            "rejected_sites": [{"position": list(s.position[:2]), "roughness_map_m": s.roughness_m,
                                "roughness_multiview_m": c.roughness_m, "views": c.n_views}
                               for s, c in mv_check.checks if not c.ok]}

    # --- against ground truth -------------------------------------------------------------
    if ds.has_true_dem:
        tdem = ds.true_dem()
        report["dem_error"] = {f"layer{k}": dem_error(layers[k], tdem) for k in range(len(layers))}
        if tdem.safe is not None:
            report["sites"]["precision_all_hazards"] = site_precision(det.sites, tdem) if det.sites else None
            if not ds.is_stereo and det.sites:
                ter = _scenario_terrain(ds)
                if ter is not None:
                    gsd = (alt - float(np.nanmedian(tdem.height))) / ds.camera.focal_px
                    xy = np.array([s.position[:2] for s in det.sites])
                    safe_r = resolvable_truth(tdem, ter.rocks, lander_obj, gsd, at_xy=xy)
                    report["sites"]["precision_resolvable_hazards"] = site_precision(
                        det.sites, tdem, safe_r)
                    report["sites"]["resolvable_gsd_m"] = gsd
    photo_md = ""
    if photo is not None:  # reference comparisons, sites over the image mosaic
        with timer("photo_report"):
            photo_md = photo.finish(ds, run, layers, det, report)
    if figures is not None:
        f = figures.result()
        for k in ("median_sigma_z_m", "median_sigma_z_disparity_m"):
            report["sfm"][k] = f.get(k)
        if "depth_error" in f:
            report["depth_error"] = f["depth_error"]
    report["timings_s"] = dict(timer.seconds)
    report["timings_s"]["total"] = time.perf_counter() - t_start
    write_report(run, report, _markdown(report) + photo_md)
    return report


def _oblique_view(photo: Any, ds: Dataset) -> Any:
    """The photo SfM's :class:`lorna_geo.sfm.oblique.CentreView` (None without one)."""
    from lorna_geo.sfm.oblique import centre_view

    ours = getattr(photo, "ours", None)
    if ours is None or not ours.wTc:
        return None
    return centre_view(ds.camera, ours.wTc, ours.points)


def _ground_pixel_at_detection(layers: list[Dem], alt_z: float, focal_px: float,
                               fallback: float) -> float:
    """Ground pixel (m) of the flight over the mapped ground: (median camera z − median
    observed height) / f, with f (px) of the images as the dense step read them;
    ``fallback`` (the pre-run estimate) without observed cells."""
    for d in reversed(layers):
        h = np.asarray(d.height)
        ok = np.isfinite(h) if d.observed is None else np.isfinite(h) & np.asarray(d.observed, bool)
        if ok.any():
            agl = alt_z - float(np.median(h[ok]))
            if agl > 0:
                return float(agl / focal_px)
    return float(fallback)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _markdown(r: dict[str, Any]) -> str:
    lines = [f"# reconstruct {r['dataset']}", "", f"- mode: {r['mode']}, {r['frames']} frames"]
    if "resolution" in r:
        from lorna_geo.sfm.resolution import Resolution

        lines += ["", "## Resolution", ""] + Resolution(**{
            **r["resolution"], "image_px": tuple(r["resolution"]["image_px"]),
            "footprint_m": tuple(r["resolution"]["footprint_m"]),
            "kept": tuple(r["resolution"]["kept"])}).markdown() + [""]
    if "sfm" in r:
        s = r["sfm"]
        lines.append(f"- SfM: {s['keyframes']} keyframes, {s['skipped']} frames skipped, "
                     f"{s['clouds']} dense clouds, {s['points']} points")
        if s.get("no_cloud_reason"):
            lines.append(f"- no SfM cloud: {s['no_cloud_reason']}")
        rf = s.get("rangefinder") or {}
        if rf.get("returns"):
            lines.append(f"- range finder: {rf['returns']} returns, "
                         + (f"{rf['range_factors_global_ba']} range factors in the global BA"
                            if rf["used"] else "not used (sfm.keyframes.use_rangefinder off)"))
    if "stereo" in r:
        s = r["stereo"]
        lines.append(f"- stereo rig: {s['clouds']} clouds, {s['points']} points, "
                     f"z_max (eq. 5.4) {s['max_useful_altitude_m']:.2f} m")
    if "pose_error_keyframes" in r:
        p = r["pose_error_keyframes"]
        lines += ["", "## Pose error of the keyframes (vs ground truth)", "",
                  "| | before BA | after BA |", "|---|---|---|"]
        for k in ("position_median_m", "rotation_median_deg", "relative_displacement_median_m",
                  "rpe_translation_median_m"):
            lines.append(f"| {k} | {_fmt(p['before_ba'].get(k))} | {_fmt(p['after_ba'].get(k))} |")
        lines.append(f"\nrelative displacement error ratio (prior / BA): "
                     f"{_fmt(p['relative_displacement_ratio'])}; RPE ratio {_fmt(p['rpe_ratio'])}")
    if "depth_error" in r:
        d = r["depth_error"]
        lines += ["", "## Dense depth error (vs true depth)", "",
                  f"- {d.get('n_points')} points: median |error| {_fmt(d.get('median_abs_error_m'))} m, "
                  f"median σ_z {_fmt(d.get('median_sigma_z_disparity_m'))} m (eq. 5.3), ratio "
                  f"{_fmt(d.get('ratio_median_error_to_sigma_disparity'))}, "
                  f"{_fmt(100 * d.get('share_within_sigma_disparity', float('nan')))} % of the "
                  f"points within it; with the pair's pose "
                  f"uncertainty σ_z {_fmt(d.get('median_sigma_z_m'))} m, ratio "
                  f"{_fmt(d.get('ratio_median_error_to_sigma'))}"]
        if d.get("pair_scale_error_median_abs") is not None:
            lines.append(f"- pairs' scale error (median |·|): {_fmt(d['pair_scale_error_median_abs'])}")
    if "dem_error" in r:
        lines += ["", "## DEM error (observed cells)", "", "| layer | cells | RMSE m | p95 m |",
                  "|---|---|---|---|"]
        for k, e in r["dem_error"].items():
            lines.append(f"| {k} | {e.get('n_cells')} | {_fmt(e.get('rmse_m'))} | "
                         f"{_fmt(e.get('p95_abs_m'))} |")
    s = r["sites"]
    lines += ["", "## Landing sites", "", f"- {s['n']} sites on layer {s['layer']}"
              + (f" ({s['reason']})" if s["reason"] else "")]
    if "candidates" in s:
        lines.append(f"- {s['candidates']} candidates under p_safe {s['min_p_safe']:g} "
                     "(candidates.json: to verify, not to land on); sub-resolution rock prior "
                     f"{_fmt(s['p_subresolution_prior'])} at ground pixel {_fmt(s['ground_pixel_m'])} m")
    for k in ("precision_all_hazards", "precision_resolvable_hazards"):
        if k in s:
            lines.append(f"- {k}: {_fmt(s[k])}")
    if "multiview_check" in s:
        mc = s["multiview_check"]
        lines.append(f"- multi-view check: {mc['checked']} candidates checked, {mc['rejected']} "
                     f"rejected (roughness > {_fmt(mc['limit_m'])} m), "
                     f"{mc['undecided_few_views']} seen by too few views "
                     f"({'kept' if mc['keep_undecided'] else 'dropped'})")
    lines += ["", "## Time per stage (s)", ""] + [f"- {k}: {v:.3f}" for k, v in r["timings_s"].items()]
    return "\n".join(lines) + "\n"
