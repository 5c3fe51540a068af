"""Our pipeline on the same images as COLMAP: pose priors + features + GTSAM BA.

OpenCV SIFT on each image (grey, working size), ratio-test matching of the pairs the
priors suggest (all pairs for small sets; otherwise a sequential window plus the nearest
priors), essential-matrix RANSAC with the known intrinsics, tracks by union-find over the
verified matches (a track that sees one image twice is dropped; all in
:mod:`lorna_geo.colmap.matching`), then the sfm area's
bundle adjustment (:func:`lorna_geo.sfm.ba.bundle_adjust`) with the priors and their
sigmas (``priors_sigma.csv`` when the dataset has it). Observations with a large
reprojection error after a pass are removed and the BA is run again (``refine_passes``).

An image counts as registered when at least ``min_points_registered`` valid points are
seen in it; the others keep only their prior and are listed in the notes. The lens of an
EXIF camera is calibrated in the BA (:mod:`lorna_geo.colmap.lens`).

``lens_prior``, ``lens_text``, ``select_pairs`` and ``build_tracks`` stay importable from
here.
"""

from __future__ import annotations

import dataclasses
import heapq
import logging
import time

import cv2
import numpy as np
from numpy.typing import NDArray

from lorna_geo.colmap.config import OursConfig
from lorna_geo.colmap.incremental import IncrementalResult, incremental_poses, overlap_pairs
from lorna_geo.colmap.lens import _at_image_size, lens_prior, lens_summary, lens_text
from lorna_geo.colmap.matching import _matcher, build_tracks, refine_tracks_lk, select_pairs
from lorna_geo.colmap.model import SfmRun
from lorna_geo.core.camera import Camera
from lorna_geo.core.poses import rot_z
from lorna_geo.core.progress import ProgressFn, null_progress
from lorna_geo.dataset.contract import Dataset
from lorna_geo.dataset.photos import recorded_sfm_width
from lorna_geo.dataset.priors import read_prior_sigmas
from lorna_geo.sfm.ba import PosePrior, bundle_adjust
from lorna_geo.sfm.config import BAConfig
from lorna_geo.sfm.tracks import Tracks

log = logging.getLogger(__name__)
F64 = NDArray[np.float64]
__all__ = ["build_tracks", "check_prior_yaws", "gps_sigma_from_images", "lens_prior", "lens_text",
           "looks_down", "match_images", "run_ours", "select_pairs", "sfm_view",
           "well_triangulated", "yaw_corrections"]


def looks_down(wTc: list[F64], min_cos: float = 0.8) -> bool:
    """All the poses' cameras look down (optical axis · −z ≥ ``min_cos``): a nadir set."""
    return bool(all(-T[2, 2] >= min_cos for T in wTc))


def _circular_medoid(z: NDArray[np.complex128]) -> int:
    """Index of the unit phasor in ``z`` closest (in summed angle) to all the others: a
    circular median that is one of the samples."""
    return int(np.argmin([np.abs(np.angle(z / zk)).sum() for zk in z]))


def yaw_corrections(wTc: list[F64], rel: dict[tuple[int, int], tuple],
                    max_tilt_deg: float = 10.0, min_gauge_baseline_m: float = 5.0,
                    info: dict | None = None) -> F64:
    """Yaw corrections ψ (N,) rad about world +z such that Rz(ψ_i)·R_i agrees with the
    image geometry: each verified pair gives ψ_i − ψ_j from its essential-matrix rotation
    c_j R c_i vs the priors' (pairs whose discrepancy is not about the vertical, by more
    than ``max_tilt_deg``, are ignored); propagated along the maximum-inlier spanning
    tree, then each image re-voted by its neighbours (outlier pairs outvoted).

    Gauge (the one yaw the relative rotations leave free): when the pairs carry the
    essential matrix's unit translation t (``rel[(i, j)] = (R, inliers, t)``), from the
    GPS — each pair with a horizontal prior baseline ≥ ``min_gauge_baseline_m`` compares the
    direction of camera j seen from camera i (−Rᵀt, turned into the world by the corrected
    rotation of i) with the direction between the two prior positions, and the circular
    median of those offsets is taken: the absolute yaw then comes from the GPS track and
    the images, not from the compass. Otherwise (or with fewer than 2 such pairs) the
    circular mean of the corrections (the majority of the priors' yaws is kept).
    ``info`` (optional) receives the gauge used, its pairs and their spread (deg).
    Meant for nadir sets, where a flipped gimbal yaw is the gross prior error that breaks
    a BA."""
    n = len(wTc)
    psi = np.full(n, np.nan)
    delta: dict[tuple[int, int], float] = {}
    for (i, j), v in list(rel.items()):
        R_meas = v[0]
        Ri, Rj = wTc[i][:3, :3], wTc[j][:3, :3]
        D = R_meas @ (Rj.T @ Ri).T  # camera-j frame discrepancy
        w = cv2.Rodrigues(D)[0].ravel()
        u = Rj.T @ np.array([0.0, 0.0, 1.0])
        tilt = np.linalg.norm(w - (w @ u) * u)
        if tilt > np.radians(max_tilt_deg):
            continue  # not a yaw-only discrepancy: a wrong essential matrix, ignore the pair
        delta[(i, j)] = float(w @ u)  # = ψ_i − ψ_j
    rel = {e: rel[e] for e in delta}
    # maximum spanning tree by inliers, from every component's first node
    order = sorted(rel, key=lambda e: -rel[e][1])
    adj: dict[int, list[tuple[int, float]]] = {}
    for (i, j) in order:
        adj.setdefault(i, []).append((j, -delta[(i, j)]))
        adj.setdefault(j, []).append((i, delta[(i, j)]))
    for root in range(n):
        if not np.isnan(psi[root]) or root not in adj:
            continue
        psi[root] = 0.0
        # Prim-like growth: always take the strongest edge out of the tree
        heap = [(-rel[(min(root, k), max(root, k))][1], root, k, d) for k, d in adj[root]]
        heapq.heapify(heap)
        while heap:
            _, a, b, d = heapq.heappop(heap)
            if not np.isnan(psi[b]):
                continue
            psi[b] = psi[a] + d
            for k, d2 in adj.get(b, []):
                if np.isnan(psi[k]):
                    heapq.heappush(heap, (-rel[(min(b, k), max(b, k))][1], b, k, d2))
    # Robust refinement: each image takes the circular mean of its neighbours' predictions
    # that agree within 15° with their medoid (a wrong pair in the tree is outvoted).
    for _ in range(10):
        for i in range(n):
            if i not in adj or np.isnan(psi[i]):
                continue
            pred = np.array([psi[k] - d for k, d in adj[i] if np.isfinite(psi[k])])
            if pred.size < 2:
                continue
            z = np.exp(1j * pred)
            best = pred[_circular_medoid(z)]  # never far from itself: ``near`` is not empty
            near = np.abs(np.angle(z / np.exp(1j * best))) < np.radians(15.0)
            psi[i] = float(np.angle(z[near].mean()))
    ok = np.isfinite(psi)
    info = {} if info is None else info
    info["unchecked"] = [int(k) for k in np.flatnonzero(~ok)]  # no verified pair: left as is
    if ok.any():
        gauge = float(np.arctan2(np.sin(psi[ok]).mean(), np.cos(psi[ok]).mean()))
        info.update({"gauge": "priors (circular mean)", "gauge_pairs": 0})
        off = []
        for (i, j), v in rel.items():
            if len(v) < 3 or v[2] is None or not (ok[i] and ok[j]):
                continue
            b = wTc[j][:3, 3] - wTc[i][:3, 3]
            if np.hypot(b[0], b[1]) < min_gauge_baseline_m:
                continue
            d = rot_z(psi[i]) @ wTc[i][:3, :3] @ (-np.asarray(v[0]).T @ np.asarray(v[2], float))
            if np.hypot(d[0], d[1]) < 0.5 * np.linalg.norm(d):
                continue  # mostly along the optical axis: no horizontal direction
            off.append(np.arctan2(b[1], b[0]) - np.arctan2(d[1], d[0]))
        if len(off) >= 2:
            z = np.exp(1j * np.array(off))
            med = float(np.angle(z[_circular_medoid(z)]))
            gauge = -med
            spread = np.degrees(np.abs(np.angle(z * np.exp(-1j * med))))
            info.update({"gauge": "GPS baselines vs image baselines", "gauge_pairs": len(off),
                         "gauge_spread_median_deg": float(np.median(spread))})
        psi[ok] = np.angle(np.exp(1j * (psi[ok] - gauge)))
    return np.where(ok, psi, 0.0)


def sfm_view(ds: Dataset, cfg: OursConfig) -> Dataset:
    """``ds`` at the width the SfM works at (``cfg.max_width_px``; None: the width
    import-photos recorded, else the images' own)."""
    w = cfg.max_width_px if cfg.max_width_px is not None else recorded_sfm_width(ds.root)
    return ds.at_width(int(w)) if w else ds


def _in_image_pixels(uv: F64, view: Camera, full: Camera) -> F64:
    """Pixels (N, 2) of the ``view`` camera (``full`` scaled, :meth:`Camera.scaled`) in
    ``full``'s pixels (pixel-centre convention)."""
    if view is full:
        return uv
    s = np.array([view.width / full.width, view.height / full.height])
    return (np.asarray(uv, np.float64) + 0.5) / s - 0.5


def match_images(ds: Dataset, cfg: OursConfig, stages: dict[str, float] | None = None,
                 progress: ProgressFn = null_progress
                 ) -> tuple[list[F64], dict[tuple[int, int], NDArray[np.int64]],
                            dict[tuple[int, int], tuple[F64, int, F64]]]:
    """Features of every image and verified matches of the pairs the priors suggest
    (:func:`select_pairs`). Returns keypoints (N_i, 2) px per image, matches
    {(i, j): (Q, 2) keypoint indices} and the essential-matrix geometry
    {(i, j): (c_j R c_i, inliers, unit t)} of the pairs where it was recovered.
    ``stages`` (optional) receives the seconds of "features" and "matching". The images
    are seen at :func:`sfm_view`'s width; the keypoints are returned in their own pixels."""
    view = sfm_view(ds, cfg)
    pm = _matcher(view, cfg, stages, progress)
    return [_in_image_pixels(k, view.camera, ds.camera) for k in pm.kps], pm.matches, pm.rel


def check_prior_yaws(ds: Dataset, cfg: OursConfig | None = None,
                     progress: ProgressFn = null_progress) -> tuple[F64, dict]:
    """Yaw corrections (N,) rad of ``ds``'s priors from the image geometry
    (:func:`match_images` → :func:`yaw_corrections`, GPS-baseline gauge) and the gauge
    info. Zeros when the set is not nadir or nothing matched."""
    cfg = cfg or OursConfig()
    wTc = [f.wTc for f in ds.frames]
    info: dict = {}
    if not looks_down(wTc):
        return np.zeros(len(wTc)), {"gauge": "not a nadir set: not checked"}
    _, _, rel = match_images(ds, cfg, progress=progress)
    if not rel:
        return np.zeros(len(wTc)), {"gauge": "no verified pair: not checked"}
    return yaw_corrections(wTc, rel, info=info), info


def well_triangulated(wTc: list[F64], points: F64, tracks: Tracks, min_angle_deg: float,
                      max_depth_ratio: float = 0.0) -> NDArray[np.bool_]:
    """Points (J,) in front of every camera that sees them and whose rays meet at
    ``min_angle_deg`` or more (the largest angle between a ray and the track's first
    ray; COLMAP filters at 1.5°): a two-view point with a tiny parallax is placed
    anywhere along its ray, e.g. kilometres away, and would wreck a DEM grid. With
    ``max_depth_ratio`` > 0 also within that factor of the median depth (an
    epipolar-consistent false match lands far off the scene)."""
    J = len(points)
    if not len(tracks) or not J:
        return np.ones(J, bool)
    C = np.array([T[:3, 3] for T in wTc])
    Rz = np.array([T[:3, 2] for T in wTc])  # optical axes (world)
    ray = points[tracks.track_idx] - C[tracks.frame_idx]
    depth = np.einsum("ij,ij->i", ray, Rz[tracks.frame_idx])
    in_front = depth > 0
    if in_front.any() and max_depth_ratio > 0:
        med = float(np.median(depth[in_front]))
        in_front &= (depth <= max_depth_ratio * med) & (depth >= med / max_depth_ratio)
    ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-12)
    order = np.argsort(tracks.track_idx, kind="stable")
    t_sorted = tracks.track_idx[order]
    first = np.r_[True, t_sorted[1:] != t_sorted[:-1]]
    first_row = order[np.maximum.accumulate(np.where(first, np.arange(len(order)), 0))]
    ref = np.empty_like(ray)
    ref[order] = ray[first_row]
    cosang = np.nan_to_num(np.clip(np.einsum("ij,ij->i", ray, ref), -1.0, 1.0), nan=1.0)
    min_cos = np.full(J, 1.0)
    np.minimum.at(min_cos, tracks.track_idx, cosang)
    front = np.ones(J, bool)
    np.logical_and.at(front, tracks.track_idx, in_front)
    return front & (min_cos <= np.cos(np.radians(min_angle_deg)))


def gps_sigma_from_images(prior_wTc: list[F64], init_wTc: list[F64 | None],
                          min_images: int = 5) -> tuple[float, float] | None:
    """Robust horizontal and vertical 1-σ (m) of the prior centres about the centres of
    the images' own reconstruction Sim(3)-placed on them (``init_wTc``, None where an
    image was not placed): the geotags' real scatter. A camera-side GPS's height can be off
    by 20 m over a short flight (odm_data_lewis), five times its nominal 4 m, and priors
    that tight bend the block to fit it."""
    r = np.array([T[:3, 3] - P[:3, 3] for P, T in zip(prior_wTc, init_wTc, strict=True)
                  if T is not None])
    if len(r) < min_images:
        return None
    # median of |r_xy| for a 2-D Gaussian is σ·sqrt(2 ln 2); of |r_z| it is 0.6745 σ
    sh = float(np.median(np.hypot(r[:, 0], r[:, 1])) / np.sqrt(2 * np.log(2)))
    sv = float(np.median(np.abs(r[:, 2])) / 0.6745)
    return sh, sv


def _with_prior(q: PosePrior, R: F64, sigma_h: float = 0.0, sigma_v: float = 0.0) -> PosePrior:
    """``q`` with the rotation ``R`` and its world-axis position σ raised to at least
    ``sigma_h`` (east, north) and ``sigma_v`` (up), never lowered; the position covariance
    keeps its world-frame shape and goes into GTSAM's body frame of ``R``."""
    cov = q.covariance()
    R0 = q.wTc[:3, :3]
    world = R0 @ cov[3:, 3:] @ R0.T
    d = np.sqrt(np.diag(world))
    s = np.maximum(d, [sigma_h, sigma_h, sigma_v]) / np.maximum(d, 1e-12)
    world = world * np.outer(s, s)
    out = np.zeros((6, 6))
    out[:3, :3] = cov[:3, :3]
    out[3:, 3:] = R.T @ world @ R
    T = q.wTc.copy()
    T[:3, :3] = R
    return PosePrior(T, q.sigma_rot_rad, q.sigma_pos_m, out)


def run_ours(ds: Dataset, cfg: OursConfig | None = None, ba_cfg: BAConfig | None = None,
             progress: ProgressFn = null_progress) -> SfmRun:
    """Priors + features + GTSAM BA on ``ds``. Returns an :class:`SfmRun` named "ours" in
    the priors' world frame (ENU for imported photos). The images are seen at
    :func:`sfm_view`'s width; the run's camera and observations are ``ds``'s own."""
    cfg = cfg or OursConfig()
    full = ds
    ds = sfm_view(ds, cfg)
    if ds is not full:
        log.info("ours: SfM on the images at %d px (they are %d px)", ds.camera.width,
                 full.camera.width)
    run = _run_ours(ds, cfg, ba_cfg, progress)
    shift = run.lens.get("corner_shift_px", 0.0) if not run.lens.get("held") else 0.0
    if run.camera is not ds.camera and shift >= cfg.lens_rematch_px:
        # the pairs were verified through the pinhole, whose error at the corners then
        # exceeds the RANSAC threshold many times over: the outer matches, the ones the
        # lens bends most, were lost. Once more through the calibrated lens (garfield's
        # Parrot Sequoia, 95 px: 1.60 -> 0.41 deg from COLMAP's RADIAL model)
        log.info("ours: the lens moves the corners %.0f px; matching again through it",
                 shift)
        first, nominal = run, ds.camera
        full = full.with_camera(_at_image_size(first.camera, ds.camera, full.camera))
        ds = sfm_view(full, cfg)
        run = _run_ours(ds, cfg, ba_cfg, progress)
        run.seconds += first.seconds
        run.lens["first_round_corner_shift_px"] = shift
        if "f_px" in run.lens:  # the change of f against EXIF's, not the first round's
            run.lens.update(nominal_f_px=nominal.fx, f_change=run.lens["f_px"] / nominal.fx - 1)
    if ds is not full:
        run.obs_uv = _in_image_pixels(run.obs_uv, ds.camera, full.camera)
        run.camera = _at_image_size(run.camera, ds.camera, full.camera)
        run.notes.append(f"ours: SfM on the images at {ds.camera.width} px (they are "
                         f"{full.camera.width} px)")
    return run


def _run_ours(ds: Dataset, cfg: OursConfig, ba_cfg: BAConfig | None,
              progress: ProgressFn) -> SfmRun:
    t0 = time.perf_counter()
    names = [f.image for f in ds.frames]
    run = SfmRun("ours", ds.camera, names, {})
    n = len(names)
    progress(0, 4, "ours: features")
    sig = read_prior_sigmas(ds.root) or {}
    if any(q.sigma_rot_rad.max() >= np.radians(cfg.image_attitude_min_sigma_deg)
           for q in sig.values()):
        # attitude unknown: the views are oblique to each other, SIFT's localisation with
        # them, and the epipolar threshold looser (see OursConfig.ransac_px)
        cfg = dataclasses.replace(cfg, ransac_px=cfg.ransac_px_unknown_attitude)
    pm = _matcher(ds, cfg, run.stages, progress)
    kps, matches, rel = pm.kps, pm.matches, pm.rel
    tracks = build_tracks(kps, matches)
    if cfg.refine_lk and len(tracks):
        ts = time.perf_counter()
        grey = [ds.load_image(i, grayscale=True) for i in range(n)]
        tracks, moved = refine_tracks_lk(grey, tracks, cfg.lk_window_px)
        run.stages["refine_lk"] = time.perf_counter() - ts
        log.info("ours: LK refined %d of %d observations", moved, len(tracks))
    log.info("ours: %d pairs verified, %d tracks, %d observations", len(matches),
             tracks.n_tracks, len(tracks))

    prior_wTc = [f.wTc.copy() for f in ds.frames]
    if cfg.fix_prior_yaw and looks_down(prior_wTc) and rel:
        psi = yaw_corrections(prior_wTc, rel, info=run.yaw_check)
        for k, a in enumerate(psi):
            if abs(np.degrees(a)) >= cfg.yaw_fix_min_deg:
                prior_wTc[k][:3, :3] = rot_z(a) @ prior_wTc[k][:3, :3]
                run.notes.append(f"ours: prior yaw of {names[k]} contradicts the image geometry "
                                 f"by {np.degrees(a):+.1f} deg; corrected before the BA")
        run.prior_wTc = prior_wTc
    priors = []
    for f, T0 in zip(ds.frames, prior_wTc, strict=True):
        s = sig.get(f.image)
        if s is None:
            priors.append(PosePrior(T0, np.full(3, np.radians(cfg.prior_sigma_rot_deg)),
                                    np.full(3, cfg.prior_sigma_pos_m)))
        else:
            priors.append(PosePrior(T0, s.sigma_rot_rad, s.sigma_pos_m))
    wTc_init: list[F64] | None = None
    points_init: F64 | None = None
    placed_all = False
    loose = np.radians(cfg.image_attitude_min_sigma_deg)
    unknown_attitude = [q.sigma_rot_rad.max() >= loose for q in priors]
    if cfg.incremental_init and any(unknown_attitude) and rel and len(tracks):
        ts = time.perf_counter()
        inc = incremental_poses(ds.camera, tracks, rel, [q.wTc for q in priors],
                                cfg.incremental)
        run.stages["incremental_init"] = time.perf_counter() - ts
        if inc is not None and cfg.guided_pairs:
            ts = time.perf_counter()
            extra = overlap_pairs(ds.camera, inc, tracks, pm.tried, cfg.guided_min_share,
                                  cfg.guided_per_image, [q.wTc for q in priors])
            got = pm.match(extra)
            run.stages["guided_matching"] = time.perf_counter() - ts
            log.info("ours: %d more pairs from the placed images' overlap, %d verified",
                     len(extra), got)
            if got:
                ts = time.perf_counter()
                tracks = build_tracks(kps, matches)
                if cfg.refine_lk:
                    tracks, _ = refine_tracks_lk(
                        [ds.load_image(i, grayscale=True) for i in range(n)], tracks,
                        cfg.lk_window_px)
                if inc.info["not_resected"]:
                    inc = incremental_poses(ds.camera, tracks, rel, [q.wTc for q in priors],
                                            cfg.incremental)
                else:
                    # every image placed: keep the poses; the BA triangulates the new
                    # tracks from them (a second build cost a seventh of garfield's run)
                    inc = IncrementalResult(inc.wTc, np.full((tracks.n_tracks, 3), np.nan),
                                            inc.order, inc.info)
                run.stages["incremental_init"] += time.perf_counter() - ts
        if inc is not None:
            run.incremental = inc.info
            # the images' own reconstruction gave every loose prior its rotation
            placed_all = all(T is not None for T, u in zip(inc.wTc, unknown_attitude,
                                                          strict=True) if u)
            wTc_init = [q.wTc if T is None else T for q, T in zip(priors, inc.wTc, strict=True)]
            points_init = inc.points
            for k, (q, T) in enumerate(zip(priors, inc.wTc, strict=True)):
                if T is not None and unknown_attitude[k]:
                    # attitude unknown (the nadir guess): the images' rotation is the prior
                    priors[k] = _with_prior(q, T[:3, :3])
            gps = gps_sigma_from_images([q.wTc for q in priors], inc.wTc)
            if gps is not None:
                run.incremental["prior_centre_residual_sigma_m"] = list(gps)
                priors = [_with_prior(q, q.wTc[:3, :3], *gps) for q in priors]
    # The first pass holds the rotations at most warm_start_sigma_rot_deg from their
    # priors; the last starts from its poses with the priors' own sigmas. Loose rotation
    # priors (photos without gimbal attitude) from the nadir guess let the first solve
    # wander into a wrong minimum (odm_data_caliterra: 3.9° from COLMAP against 0.9°).
    cap = np.radians(cfg.warm_start_sigma_rot_deg)
    first = [PosePrior(q.wTc, np.minimum(q.sigma_rot_rad, cap), q.sigma_pos_m) for q in priors] \
        if cfg.warm_start_sigma_rot_deg > 0 else priors
    # Pass 1 stops early (it only has to expose the outliers); the last pass converges.
    # From the incremental reconstruction (itself bundle-adjusted) it has less to do than
    # from the priors: 5 iterations instead of 10 left lewis, garfield, seneca and
    # caliterra as close to COLMAP (0.80/0.86/0.31/0.09 deg against 0.85/0.88/0.31/0.09)
    # and saved a third of lewis's BA; brighton (from its gimbal priors) moved away at 5.
    first_it = (cfg.first_pass_iterations_incremental if wTc_init is not None
                else cfg.first_pass_iterations)
    ba_first = BAConfig(compute_covariance=False, relative_error_tol=cfg.first_pass_tol,
                        max_iterations=first_it)
    ba_cfg = ba_cfg or BAConfig(compute_covariance=False, relative_error_tol=cfg.last_pass_tol)
    lens = lens_prior(ds, cfg)
    progress(2, 4, "ours: bundle adjustment")
    ts = time.perf_counter()
    res = None
    cur = tracks
    cam = ds.camera  # each pass starts from the lens the one before calibrated
    for p in range(max(1, cfg.refine_passes)):
        if len(cur) == 0:
            break
        last = p + 1 >= cfg.refine_passes
        start = wTc_init
        res = bundle_adjust(cam, priors if last else first, cur, points_init,
                            ba_cfg if last else ba_first, wTc_init=wTc_init, lens=lens,
                            lens_nominal=ds.camera)
        if last and first is not priors and wTc_init is not None and (
                cfg.cold_start_when_placed or not placed_all):
            # the same graph solved from the priors too: the warm start is a better start
            # for some sets, not all (seneca from the nadir guess: 3.2 m from COLMAP warm,
            # 0.3 m cold); the lower total error (reprojection + priors) is kept. Not
            # when the incremental start placed every loose-attitude image: its priors'
            # rotations are then that reconstruction's, the start from them the warm
            # start with the GPS positions, not an independent guess (the four sets
            # without gimbal attitude: the same error or a worse one, 0.3-2.4 s each)
            cold = bundle_adjust(cam, priors, cur, points_init, ba_cfg, lens=lens,
                                 lens_nominal=ds.camera)
            log.info("ours: final BA error %.1f warm-started, %.1f from the priors; kept "
                     "the %s", res.final_error, cold.final_error,
                     "warm start" if res.final_error <= cold.final_error else "priors' start")
            res = res if res.final_error <= cold.final_error else cold
        if last and res.camera is not None:
            run.lens = lens_summary(res.camera, ds.camera, res.lens_covariance())
            sig = run.lens.get("corner_shift_sigma_px", float("inf"))
            if not run.lens["corner_shift_px"] >= cfg.lens_min_significance * sig:
                # the photos do not see the lens (few, or their points near the centre):
                # a calibration of noise bends the pairs more than the nominal lens does
                # (6 brighton photos at 640 px: 2.4 ± 2.9 px at the corners). Decided on
                # the last pass: the first stops early, its lens barely off the nominal
                log.info("ours: lens not determined by the photos (%s); the camera held "
                         "as given", lens_text(run.lens))
                run.lens = {**run.lens, "held": 1.0}
                res = bundle_adjust(ds.camera, priors, cur, points_init, ba_cfg,
                                    wTc_init=start)
        wTc_init = list(res.wTc)
        cam = res.camera or cam
        if last:
            break
        # drop outlying observations, restart from the refined poses and points
        tmp = SfmRun("tmp", res.camera or ds.camera, names,
                     {nm: T for nm, T in zip(names, res.wTc, strict=True)},
                     res.points, None, cur.frame_idx, cur.track_idx, cur.uv)
        err = tmp.reprojection_errors_px()
        keep = np.isfinite(err) & (err <= cfg.outlier_px) & res.point_valid[cur.track_idx]
        cur = cur.select(keep)
        # re-index the tracks compactly
        _, tid = np.unique(cur.track_idx, return_inverse=True)
        points_init = res.points[np.unique(cur.track_idx)]
        cur = Tracks(cur.frame_idx, tid.astype(np.int64), cur.uv)
    run.stages["bundle_adjustment"] = time.perf_counter() - ts
    if res is None:
        run.notes.append("ours: no verified matches; poses are the priors only")
        run.unregistered_reasons = {nm: "no image pair verified (essential-matrix RANSAC "
                                        f"with >= {cfg.min_inliers} inliers)" for nm in names}
        run.wTc = {}
        run.seconds = time.perf_counter() - t0
        return run
    if res.camera is not None:
        run.camera = res.camera
        log.info("ours: lens calibrated in the BA: %s", lens_text(run.lens))
    valid = res.point_valid & well_triangulated(res.wTc, res.points, cur,
                                                cfg.min_triangulation_angle_deg,
                                                cfg.max_depth_ratio)
    keep_obs = valid[cur.track_idx]
    jmap = -np.ones(len(valid), np.int64)
    jmap[valid] = np.arange(int(valid.sum()))
    run.points = res.points[valid]
    run.obs_image = cur.frame_idx[keep_obs]
    run.obs_point = jmap[cur.track_idx[keep_obs]]
    run.obs_uv = cur.uv[keep_obs]
    run.colors = _colors(ds, run)
    per_img = np.bincount(run.obs_image, minlength=n)
    tried = np.zeros(n, int)
    for i, j in select_pairs(np.array([f.wTc[:3, 3] for f in ds.frames]), cfg):
        tried[i] += 1
        tried[j] += 1
    verified = np.zeros(n, int)
    for i, j in matches:
        verified[i] += 1
        verified[j] += 1
    for k, name in enumerate(names):
        if per_img[k] >= cfg.min_points_registered:
            run.wTc[name] = res.wTc[k]
            continue
        # the reason, from the first stage that lost the image
        if verified[k] == 0:
            why = (f"none of its {tried[k]} candidate pairs (the nearest priors) verified "
                   f"{cfg.min_inliers} essential-matrix inliers: no overlap, low texture "
                   "or a prior far off")
        else:
            why = (f"{verified[k]} of {tried[k]} pairs verified, but only {per_img[k]} of its "
                   f"points survived the BA's outlier, parallax (>= "
                   f"{cfg.min_triangulation_angle_deg} deg) and depth checks")
        run.unregistered_reasons[name] = why
        run.notes.append(f"ours: {name} not registered ({per_img[k]} valid points < "
                         f"{cfg.min_points_registered}): {why}; only its prior is known")
    run.seconds = time.perf_counter() - t0
    progress(4, 4, "ours: done")
    log.info("ours: %d/%d registered, %d points, rmse %.3f px, %.2f s", len(run.wTc), n,
             len(run.points), res.reproj_rmse_px, run.seconds)
    return run


def _colors(ds: Dataset, run: SfmRun) -> NDArray[np.uint8]:
    """RGB colour of each point from its first observation."""
    cols = np.full((len(run.points), 3), 200, np.uint8)
    if not len(run.points):
        return cols
    first = {}
    for r in range(len(run.obs_point)):
        first.setdefault(int(run.obs_point[r]), r)
    by_img: dict[int, list[int]] = {}
    for j, r in first.items():
        by_img.setdefault(int(run.obs_image[r]), []).append(j)
    # a point's colour is cosmetic: on large images decode at a quarter size (libjpeg's
    # DCT scaling: a tenth of fountain-P11's run went into decoding them at full size)
    f = 4 if ds.camera.width >= 2048 else 1
    for k, js in by_img.items():
        img = cv2.imread(str(ds.image_path(k)), cv2.IMREAD_REDUCED_COLOR_4) if f > 1 else None
        if img is None:
            img, f = ds.load_image(k), 1
        if img.ndim == 2:
            img = np.repeat(img[:, :, None], 3, axis=2)
        js_a = np.array(js)
        uv = np.rint((run.obs_uv[[first[j] for j in js]] + 0.5) / f - 0.5).astype(int)
        u = np.clip(uv[:, 0], 0, img.shape[1] - 1)
        v = np.clip(uv[:, 1], 0, img.shape[0] - 1)
        cols[js_a] = img[v, u, :3][:, ::-1]
    return cols
