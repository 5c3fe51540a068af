"""Bundle adjustment with pose priors: a GTSAM factor graph (DESIGN §5).

One ``Pose3`` per frame (``X(i)``, the camera→world pose ``wTc`` of the OpenCV optical
camera, which is also GTSAM's camera convention), one ``Point3`` per track (``L(j)``,
world frame), a ``GenericProjectionFactorCal3_S2`` per observation with a Huber robust
noise model, and a ``PriorFactorPose3`` per frame from the input pose and its covariance.
Solved with Levenberg–Marquardt; marginal pose covariances from ``gtsam.Marginals``.

Works for any camera orientation and per-frame intrinsics. Lens distortion is removed from
the measurements before they enter the graph (Cal3_S2 is an ideal pinhole), so the
reprojection errors are those of the ideal pinhole camera with the same K.

GTSAM is used only inside ``lorna_geo.sfm``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X
from numpy.typing import ArrayLike, NDArray

from lorna_geo.core.camera import Camera
from lorna_geo.sfm.config import BAConfig
from lorna_geo.sfm.tracks import Tracks

log = logging.getLogger(__name__)

F64 = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class PosePrior:
    """A pose measurement for one frame.

    wTc: (4, 4) camera→world pose (ENU world, OpenCV optical camera).
    sigma_rot_rad: (3,) 1-σ of the rotation, rad, about the camera axes (GTSAM Pose3
    tangent: the perturbation is applied on the right, in the camera/body frame).
    sigma_pos_m: (3,) 1-σ of the position, metres, along the camera axes (body frame, as
    GTSAM); pass equal values for an isotropic prior, which is then frame-independent.
    cov: optional full (6, 6) covariance in GTSAM order (rotation, then translation, body
    frame); overrides the sigmas when given.
    """

    wTc: F64
    sigma_rot_rad: F64
    sigma_pos_m: F64
    cov: F64 | None = None

    def __post_init__(self) -> None:
        T = np.asarray(self.wTc, dtype=float)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"PosePrior.wTc must be a finite (4, 4) pose, got shape {T.shape}")
        sr = np.broadcast_to(np.asarray(self.sigma_rot_rad, dtype=float), (3,)).copy()
        sp = np.broadcast_to(np.asarray(self.sigma_pos_m, dtype=float), (3,)).copy()
        if not (np.isfinite(sr).all() and (sr > 0).all()):
            raise ValueError(f"PosePrior.sigma_rot_rad must be 3 positive numbers, got {sr}")
        if not (np.isfinite(sp).all() and (sp > 0).all()):
            raise ValueError(f"PosePrior.sigma_pos_m must be 3 positive numbers, got {sp}")
        object.__setattr__(self, "wTc", T.copy())
        object.__setattr__(self, "sigma_rot_rad", sr)
        object.__setattr__(self, "sigma_pos_m", sp)
        if self.cov is not None:
            c = np.asarray(self.cov, dtype=float)
            if c.shape != (6, 6) or not np.isfinite(c).all():
                raise ValueError(f"PosePrior.cov must be a finite (6, 6) matrix, got {c.shape}")
            object.__setattr__(self, "cov", 0.5 * (c + c.T))

    def covariance(self) -> F64:
        """(6, 6) covariance in GTSAM order (rotation, translation; body frame)."""
        if self.cov is not None:
            return self.cov.copy()
        return np.diag(np.concatenate([self.sigma_rot_rad, self.sigma_pos_m]) ** 2)


@dataclass(eq=False)
class BAResult:
    """Output of :func:`bundle_adjust`.

    wTc: refined camera→world poses, one (4, 4) per input prior.
    pose_cov: marginal covariance (6, 6) of each refined pose, GTSAM order (rotation then
    translation, camera/body frame); NaN when not computed or not computable.
    points: (J, 3) world points (NaN for tracks that never entered the graph).
    point_valid: (J,) bool — triangulated, in front of every observing camera and with an
    RMS reprojection error ≤ cfg.max_reproj_px after the solve.
    reproj_rmse_px: RMS reprojection error (px) over the observations of valid points,
    after the solve; reproj_rmse_initial_px the same before it (initial poses and points).
    initial_error / final_error: the factor graph's total error (½ Σ robust whitened
    squared residuals, priors included) at the initial values and at the solution.
    """

    wTc: list[F64]
    pose_cov: list[F64]
    points: F64
    point_valid: NDArray[np.bool_]
    reproj_rmse_px: float
    initial_error: float
    final_error: float
    reproj_rmse_initial_px: float = float("nan")
    iterations: int = 0
    n_observations: int = 0
    n_points_in_graph: int = 0
    seconds: float = 0.0
    stats: dict[str, float] = field(default_factory=dict)


def _as_camera_list(cameras: Camera | list[Camera], n: int) -> list[Camera]:
    if isinstance(cameras, Camera):
        return [cameras] * n
    cams = list(cameras)
    if len(cams) != n:
        raise ValueError(f"bundle_adjust: {len(cams)} cameras for {n} pose priors; "
                         "pass one Camera, or one per prior")
    for i, c in enumerate(cams):
        if not isinstance(c, Camera):
            raise TypeError(f"bundle_adjust: cameras[{i}] is {type(c).__name__}, expected Camera")
    return cams


def _cal(c: Camera) -> gtsam.Cal3_S2:
    return gtsam.Cal3_S2(float(c.fx), float(c.fy), 0.0, float(c.cx), float(c.cy))


def undistorted_uv(cameras: list[Camera], tracks: Tracks) -> F64:
    """(M, 2) measurements of ``tracks`` moved to the ideal pinhole of each frame's K."""
    uv = tracks.uv.copy()
    for i in np.unique(tracks.frame_idx):
        c = cameras[int(i)]
        if c.has_distortion:
            m = tracks.frame_idx == i
            uv[m] = c.undistort_pixels(tracks.uv[m])
    return uv


def project_points(camera: Camera, wTc: ArrayLike, p_w: ArrayLike) -> tuple[F64, NDArray[np.bool_]]:
    """Ideal-pinhole pixels (N, 2) of world points (N, 3) and their "in front" mask."""
    T = np.asarray(wTc, dtype=float)
    p = (np.asarray(p_w, dtype=float).reshape(-1, 3) - T[:3, 3]) @ T[:3, :3]
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = camera.fx * p[:, 0] / z + camera.cx
        v = camera.fy * p[:, 1] / z + camera.cy
    return np.stack([u, v], axis=1), z > 0


def triangulate_tracks(
    cameras: Camera | list[Camera],
    wTcs: list[F64],
    tracks: Tracks,
    min_track_length: int = 2,
    min_angle_deg: float = 0.5,
    n_tracks: int | None = None,
) -> tuple[F64, NDArray[np.bool_]]:
    """Triangulate every track from the given poses (GTSAM DLT, ``triangulatePoint3``).

    Returns points (J, 3) world (NaN where not triangulated) and a (J,) valid mask: the
    track has ≥ ``min_track_length`` observations, a ray angle ≥ ``min_angle_deg`` and lies
    in front of every camera that sees it.
    """
    cams = _as_camera_list(cameras, len(wTcs))
    J = tracks.n_tracks if n_tracks is None else n_tracks
    pts = np.full((J, 3), np.nan)
    ok = np.zeros(J, dtype=bool)
    if not len(tracks):
        return pts, ok
    uv = undistorted_uv(cams, tracks)
    gcams = [gtsam.PinholeCameraCal3_S2(gtsam.Pose3(np.asarray(T, dtype=float)), _cal(c))
             for T, c in zip(wTcs, cams, strict=True)]
    centres = np.array([np.asarray(T, dtype=float)[:3, 3] for T in wTcs])
    cos_min = np.cos(np.radians(min_angle_deg))
    for j, rows in enumerate(tracks.by_track()):
        if len(rows) < min_track_length:
            continue
        fr = tracks.frame_idx[rows]
        if np.unique(fr).size < 2:
            continue
        cset = gtsam.CameraSetCal3_S2([gcams[int(i)] for i in fr])
        meas = [uv[r].reshape(2, 1) for r in rows]
        try:
            p = np.asarray(gtsam.triangulatePoint3(cset, meas, 1e-9, False)).reshape(3)
        except RuntimeError:
            continue
        if not np.isfinite(p).all():
            continue
        rays = p - centres[fr]
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        # the widest pair of rays decides how well depth is constrained
        if float((rays @ rays.T).min()) > cos_min:
            continue
        front = all(
            (np.asarray(wTcs[int(i)])[:3, :3].T @ (p - centres[int(i)]))[2] > 0 for i in fr
        )
        if not front:
            continue
        pts[j] = p
        ok[j] = True
    return pts, ok


def _reproj_residuals(cams: list[Camera], wTcs: list[F64], pts: F64, tracks: Tracks,
                      uv: F64) -> tuple[F64, NDArray[np.bool_]]:
    """(M,) reprojection error norms (px) and (M,) in-front mask."""
    err = np.full(len(tracks), np.inf)
    front = np.zeros(len(tracks), dtype=bool)
    for i in np.unique(tracks.frame_idx):
        m = np.flatnonzero(tracks.frame_idx == i)
        proj, f = project_points(cams[int(i)], wTcs[int(i)], pts[tracks.track_idx[m]])
        e = np.linalg.norm(proj - uv[m], axis=1)
        e[~f | ~np.isfinite(e)] = np.inf
        err[m], front[m] = e, f
    return err, front


def _rmse(err: F64) -> float:
    e = err[np.isfinite(err)]
    return float(np.sqrt(np.mean(e * e))) if e.size else float("nan")


def bundle_adjust(
    cameras: Camera | list[Camera],
    priors: list[PosePrior],
    tracks: Tracks,
    points_init: ArrayLike | None,
    cfg: BAConfig | None = None,
) -> BAResult:
    """Refine poses and points by a GTSAM bundle adjustment with pose priors.

    cameras: one Camera for all frames, or one per prior (intrinsics are held fixed).
    priors: one :class:`PosePrior` per frame; frame i of ``tracks`` is ``priors[i]``.
    tracks: observations (frame, track, pixel); J = tracks.n_tracks, or the rows of
    ``points_init`` if larger.
    points_init: (J, 3) world initial points, NaN rows (or None for all) are triangulated
    from the prior poses.
    Returns a :class:`BAResult`. Frames without observations keep their prior (with the
    prior covariance as marginal).
    """
    t0 = time.perf_counter()
    cfg = cfg or BAConfig()
    n = len(priors)
    if n == 0:
        raise ValueError("bundle_adjust: no pose priors given")
    cams = _as_camera_list(cameras, n)
    if len(tracks) and tracks.n_frames > n:
        raise ValueError(f"bundle_adjust: tracks refer to frame {tracks.n_frames - 1} but only "
                         f"{n} pose priors were given")
    J = tracks.n_tracks
    if points_init is not None:
        p0 = np.asarray(points_init, dtype=float)
        if p0.ndim != 2 or p0.shape[1] != 3 or p0.shape[0] < J:
            raise ValueError(f"bundle_adjust: points_init must have shape ({J}, 3), got {p0.shape}")
        J = p0.shape[0]
        pts = p0.copy()
    else:
        pts = np.full((J, 3), np.nan)

    wTc0 = [p.wTc for p in priors]
    uv = undistorted_uv(cams, tracks)
    lengths = tracks.track_lengths(J)
    need = ~np.isfinite(pts).all(axis=1)
    if need.any():
        tri, ok = triangulate_tracks(cams, wTc0, tracks, cfg.min_track_length,
                                     cfg.min_triangulation_angle_deg, J)
        pts[need & ok] = tri[need & ok]
    in_graph = np.isfinite(pts).all(axis=1) & (lengths >= cfg.min_track_length)
    obs = np.flatnonzero(in_graph[tracks.track_idx]) if len(tracks) else np.zeros(0, np.int64)

    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for i, pr in enumerate(priors):
        T = gtsam.Pose3(pr.wTc)
        graph.add(gtsam.PriorFactorPose3(X(i), T, gtsam.noiseModel.Gaussian.Covariance(pr.covariance())))
        values.insert(X(i), T)
    base = gtsam.noiseModel.Isotropic.Sigma(2, cfg.pixel_sigma_px)
    noise = gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Huber.Create(cfg.huber_k_px / cfg.pixel_sigma_px), base)
    gcal = [_cal(c) for c in cams]
    for r in obs:
        i, j = int(tracks.frame_idx[r]), int(tracks.track_idx[r])
        graph.add(gtsam.GenericProjectionFactorCal3_S2(uv[r], noise, X(i), L(j), gcal[i]))
    for j in np.flatnonzero(in_graph):
        values.insert(L(int(j)), pts[j])

    err0, _ = _reproj_residuals(cams, wTc0, pts, tracks.select(obs), uv[obs])
    initial_error = float(graph.error(values))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(cfg.max_iterations)
    params.setRelativeErrorTol(cfg.relative_error_tol)
    params.setAbsoluteErrorTol(cfg.absolute_error_tol)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    result = optimizer.optimize()
    final_error = float(graph.error(result))

    wTc = [np.asarray(result.atPose3(X(i)).matrix(), dtype=float) for i in range(n)]
    out_pts = np.full((J, 3), np.nan)
    for j in np.flatnonzero(in_graph):
        out_pts[j] = np.asarray(result.atPoint3(L(int(j))), dtype=float).reshape(3)

    sub = tracks.select(obs)
    err, front = _reproj_residuals(cams, wTc, out_pts, sub, uv[obs])
    sq = np.bincount(sub.track_idx, weights=np.where(np.isfinite(err), err * err, 1e12), minlength=J)
    cnt = np.bincount(sub.track_idx, minlength=J)
    nback = np.bincount(sub.track_idx, weights=(~front).astype(float), minlength=J)
    with np.errstate(invalid="ignore", divide="ignore"):
        rms_pt = np.sqrt(sq / np.maximum(cnt, 1))
    valid = in_graph & (cnt >= cfg.min_track_length) & (nback == 0) & (rms_pt <= cfg.max_reproj_px)
    keep = valid[sub.track_idx]

    pose_cov = [np.full((6, 6), np.nan) for _ in range(n)]
    if cfg.compute_covariance:
        try:
            marg = gtsam.Marginals(graph, result)
            pose_cov = [np.asarray(marg.marginalCovariance(X(i)), dtype=float) for i in range(n)]
        except RuntimeError as e:  # indeterminate system: report NaN rather than fail
            log.warning("bundle_adjust: marginal covariances not computable: %s", e)

    res = BAResult(
        wTc=wTc, pose_cov=pose_cov, points=out_pts, point_valid=valid,
        reproj_rmse_px=_rmse(err[keep]), initial_error=initial_error, final_error=final_error,
        reproj_rmse_initial_px=_rmse(err0[keep]), iterations=int(optimizer.iterations()),
        n_observations=int(obs.size), n_points_in_graph=int(in_graph.sum()),
        seconds=time.perf_counter() - t0,
    )
    log.debug("BA: %d frames, %d points, %d obs, %d it, error %.4g -> %.4g, rmse %.3f px",
              n, res.n_points_in_graph, res.n_observations, res.iterations, initial_error,
              final_error, res.reproj_rmse_px)
    return res
