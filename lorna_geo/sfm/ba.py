"""Bundle adjustment with pose priors: a GTSAM factor graph (DESIGN §5).

One ``Pose3`` per frame (``X(i)``, the camera→world pose ``wTc`` of the OpenCV optical
camera, which is also GTSAM's camera convention), one ``Point3`` per track (``L(j)``,
world frame), a ``GenericProjectionFactorCal3_S2`` per observation with a Huber robust
noise model, and a ``PriorFactorPose3`` per frame from the input pose and its covariance.
Priors that come from a drifting estimator (dead reckoning: a random walk) are strongly
correlated from frame to frame; their motion between two frames is far better known than
either pose. :class:`MotionPrior` adds that knowledge: a factor on the world-frame
displacement of the two camera centres (a ``gtsam.CustomFactor``) and a
``BetweenFactorPose3`` on their relative rotation, with the covariance of the walk's
increment. A :class:`RangeObservation` (a laser range finder's return on a tracked point)
adds a ``RangeFactor3D`` (Pose3, Point3) between the pose and the point: the metric length that fixes the
scale the images leave free. Solved with Levenberg–Marquardt; marginal pose covariances
from ``gtsam.Marginals``.

Works for any camera orientation and per-frame intrinsics. Lens distortion is removed from
the measurements before they enter the graph (Cal3_S2 is an ideal pinhole), so the
reprojection errors are those of the ideal pinhole camera with the same K.

With a :class:`LensPrior` the one camera all frames share is calibrated in the same solve
(self-calibration): one ``Cal3Bundler`` variable ``K(0)`` — focal length f and radial
k1, k2, COLMAP's RADIAL model, principal point held — with a Gaussian prior around the
camera's own values, and a ``GeneralSFMFactor2Cal3Bundler`` per observation on the raw
(distorted) pixels. A consumer camera's EXIF focal length is a nominal figure and its lens
unknown; a few pixels of radial error at the corners bend every pair's depth into a dome.

GTSAM is used only inside ``lorna_geo.sfm``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import cv2
import gtsam
import numpy as np
from gtsam.symbol_shorthand import K, L, X
from numpy.typing import ArrayLike, NDArray

from lorna_geo.core.camera import Camera
from lorna_geo.core.poses import inverse
from lorna_geo.sfm.ba_lens import LensState, quiet_stdout
from lorna_geo.sfm.config import BAConfig, LensPrior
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


@dataclass(frozen=True, eq=False)
class MotionPrior:
    """The motion between frames i and j as the pose priors measure it (random-walk drift).

    wTc_i, wTc_j: (4, 4) prior poses of the two frames; the factors hold the world-frame
    displacement c_j − c_i of the camera centres and the relative rotation R_iᵀR_j.
    sigma_pos_m: 1-σ of each world axis of that displacement (m): the walk's position
    increment between the two frames (per-step σ·√steps).
    rot_cov_world: (3, 3) covariance (rad²) of the rotation increment about the world axes
    (e.g. diag(tilt², tilt², yaw²)·steps).
    """

    i: int
    j: int
    wTc_i: F64
    wTc_j: F64
    sigma_pos_m: float
    rot_cov_world: F64

    def __post_init__(self) -> None:
        if self.i == self.j:
            raise ValueError(f"MotionPrior needs two different frames, got {self.i} twice")
        if not (np.isfinite(self.sigma_pos_m) and self.sigma_pos_m > 0):
            raise ValueError(f"MotionPrior.sigma_pos_m must be > 0, got {self.sigma_pos_m}")
        c = np.asarray(self.rot_cov_world, dtype=float)
        if c.shape != (3, 3) or not np.isfinite(c).all() or np.linalg.eigvalsh(0.5 * (c + c.T)).min() <= 0:
            raise ValueError("MotionPrior.rot_cov_world must be a positive definite (3, 3) matrix")
        for k in ("wTc_i", "wTc_j"):
            T = np.asarray(getattr(self, k), dtype=float)
            if T.shape != (4, 4) or not np.isfinite(T).all():
                raise ValueError(f"MotionPrior.{k} must be a finite (4, 4) pose")
            object.__setattr__(self, k, T.copy())
        object.__setattr__(self, "rot_cov_world", 0.5 * (c + c.T))


@dataclass(frozen=True)
class RangeObservation:
    """The distance from frame ``i``'s camera centre to track ``j``'s point, measured (a
    range finder whose beam hits the point): ``range_m`` with 1-σ ``sigma_m`` (m)."""

    i: int
    j: int
    range_m: float
    sigma_m: float

    def __post_init__(self) -> None:
        if not (np.isfinite(self.range_m) and self.range_m > 0):
            raise ValueError(f"RangeObservation.range_m must be > 0, got {self.range_m}")
        if not (np.isfinite(self.sigma_m) and self.sigma_m > 0):
            raise ValueError(f"RangeObservation.sigma_m must be > 0, got {self.sigma_m}")


def _displacement_factor(m: MotionPrior) -> gtsam.CustomFactor:
    """e = (c_j − c_i) − (c_j − c_i)_prior in the world frame; GTSAM's Pose3 retraction
    moves the centre by R·δv, so ∂c/∂ξ = [0 | R]."""
    d_meas = m.wTc_j[:3, 3] - m.wTc_i[:3, 3]

    def err(this: gtsam.CustomFactor, v: gtsam.Values, H: gtsam.JacobianVector | None) -> F64:
        a, b = v.atPose3(this.keys()[0]), v.atPose3(this.keys()[1])
        e = np.asarray(b.translation()) - np.asarray(a.translation()) - d_meas
        if H is not None:
            Ha, Hb = np.zeros((3, 6)), np.zeros((3, 6))
            Ha[:, 3:] = -a.rotation().matrix()
            Hb[:, 3:] = b.rotation().matrix()
            H[0], H[1] = Ha, Hb
        return e

    noise = gtsam.noiseModel.Isotropic.Sigma(3, float(m.sigma_pos_m))
    return gtsam.CustomFactor(noise, gtsam.KeyVector([X(m.i), X(m.j)]), err)


def _rotation_factor(m: MotionPrior) -> gtsam.BetweenFactorPose3:
    """Relative rotation R_iᵀR_j; Pose3's between error is in frame j's tangent, so the
    world-axis covariance turns into R_jᵀ·C·R_j; the translation part is left free (the
    displacement factor holds it, in the world frame)."""
    Rj = m.wTc_j[:3, :3]
    cov = np.zeros((6, 6))
    cov[:3, :3] = Rj.T @ m.rot_cov_world @ Rj
    cov[3:, 3:] = np.eye(3) * 1e6
    rel = gtsam.Pose3(inverse(m.wTc_i) @ m.wTc_j)
    return gtsam.BetweenFactorPose3(X(m.i), X(m.j), rel, gtsam.noiseModel.Gaussian.Covariance(cov))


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
    outliers: (M,) bool per observation of the input tracks — removed with its outlying
    track (``outlier_rounds``); such tracks have no point.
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
    n_ranges: int = 0
    seconds: float = 0.0
    stats: dict[str, float] = field(default_factory=dict)
    joint_cov: dict[tuple[int, int], F64] = field(default_factory=dict)
    outliers: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))
    #: the calibrated camera (a :class:`LensPrior` solve), else None
    camera: Camera | None = None
    _graph: object | None = field(default=None, repr=False)
    _values: object | None = field(default=None, repr=False)
    _marg: object | None = field(default=None, repr=False)

    def _marginals(self) -> gtsam.Marginals | None:
        if self._marg is None and self._graph is not None:
            try:
                self._marg = gtsam.Marginals(self._graph, self._values)
            except RuntimeError as e:
                # GTSAM's message runs to ten lines of advice; its first two name the variable
                log.warning("bundle_adjust: marginal covariances not computable: %s",
                            " ".join(str(e).split("\n")[:3]).strip() or type(e).__name__)
                self._graph = None
        return self._marg  # type: ignore[return-value]

    def marginal(self, i: int) -> F64:
        """(6, 6) marginal covariance of pose i (computed on first use; NaN if singular)."""
        if np.isfinite(self.pose_cov[i]).all():
            return self.pose_cov[i]
        m = self._marginals()
        if m is None:
            return np.full((6, 6), np.nan)
        self.pose_cov[i] = np.asarray(m.marginalCovariance(X(int(i))), dtype=float)
        return self.pose_cov[i]

    def lens_covariance(self) -> F64:
        """(3, 3) marginal covariance of the calibrated (f px, k1, k2) (computed on use;
        NaN without a calibrated camera or when not computable). Every point gets a prior
        of σ 1 km first: one point seen from two nearly parallel rays makes the whole
        system indeterminate for ``gtsam.Marginals`` (odm_data_lewis), and such a prior
        changes the lens's covariance by nothing measurable."""
        if self.camera is None or self._graph is None or self._values is None:
            return np.full((3, 3), np.nan)
        g, v = gtsam.NonlinearFactorGraph(), self._values
        g.push_back(self._graph)
        weak = gtsam.noiseModel.Isotropic.Sigma(3, 1e3)
        for key in v.keys():  # noqa: SIM118 (gtsam.Values is not iterable)
            if gtsam.Symbol(key).chr() == ord("l"):
                g.add(gtsam.PriorFactorPoint3(key, v.atPoint3(key), weak))
        try:
            return np.asarray(gtsam.Marginals(g, v).marginalCovariance(K(0)), dtype=float)
        except RuntimeError as e:
            log.warning("bundle_adjust: the lens's covariance is not computable: %s",
                        " ".join(str(e).split("\n")[:2]).strip() or type(e).__name__)
            return np.full((3, 3), np.nan)

    def joint_marginal(self, i: int, j: int) -> F64:
        """(12, 12) joint marginal covariance of poses i and j (order X(i), X(j))."""
        key = (int(i), int(j))
        if key not in self.joint_cov:
            m = self._marginals()
            if m is None:
                return np.full((12, 12), np.nan)
            kv = gtsam.KeyVector([X(key[0]), X(key[1])])
            self.joint_cov[key] = np.asarray(m.jointMarginalCovariance(kv).fullMatrix(), dtype=float)
        return self.joint_cov[key]


def relative_pose_sigmas(joint_cov: ArrayLike, wTc_ref: ArrayLike, wTc_other: ArrayLike
                         ) -> tuple[float, float]:
    """1-σ of a pair's relative pose where it matters for stereo depth, from the (12, 12)
    joint marginal (GTSAM order: ω_ref, v_ref, ω_other, v_other; body frames).

    Returns (σ_b, σ_θ): σ_b (m) of the baseline length (the camera centres' difference
    along the baseline — it scales every depth, δz/z = δb/b) and σ_θ (rad) of the relative
    rotation about the axis perpendicular to the baseline and the reference optical axis
    (it shifts every disparity by f·δθ)."""
    C = np.asarray(joint_cov, dtype=float)
    A, B = np.asarray(wTc_ref, dtype=float), np.asarray(wTc_other, dtype=float)
    Ra, Rb = A[:3, :3], B[:3, :3]
    u = B[:3, 3] - A[:3, 3]
    u /= np.linalg.norm(u)
    J_c = np.zeros((3, 12))
    J_c[:, 3:6], J_c[:, 9:12] = -Ra, Rb  # δc = R·δv for GTSAM's Pose3 retraction
    J_w = np.zeros((3, 12))
    J_w[:, 0:3], J_w[:, 6:9] = -Ra, Rb  # world-frame rotation perturbations
    a = np.cross(Ra[:, 2], u)
    na = np.linalg.norm(a)
    a = a / na if na > 1e-9 else Ra[:, 1]
    s_b = float(np.sqrt(max(u @ (J_c @ C @ J_c.T) @ u, 0.0)))
    s_t = float(np.sqrt(max(a @ (J_w @ C @ J_w.T) @ a, 0.0)))
    return s_b, s_t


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
    method: str = "two_view",
) -> tuple[F64, NDArray[np.bool_]]:
    """Triangulate every track from the given poses.

    method "two_view": linear triangulation (cv2.triangulatePoints, batched per frame pair)
    from the two observations of the track whose frames are farthest apart — a starting
    point for the bundle adjustment, fast for thousands of tracks. "gtsam": the DLT over
    all observations (gtsam.triangulatePoint3), one call per track.

    Returns points (J, 3) world (NaN where not triangulated) and a (J,) valid mask: the
    track has ≥ ``min_track_length`` observations in two or more frames, a ray angle
    ≥ ``min_angle_deg`` and lies in front of every camera that sees it.
    """
    cams = _as_camera_list(cameras, len(wTcs))
    J = tracks.n_tracks if n_tracks is None else n_tracks
    pts = np.full((J, 3), np.nan)
    ok = np.zeros(J, dtype=bool)
    if not len(tracks):
        return pts, ok
    uv = undistorted_uv(cams, tracks)
    T = [np.asarray(x, dtype=float) for x in wTcs]
    centres = np.array([x[:3, 3] for x in T])
    lengths = tracks.track_lengths(J)
    # first and last observing frame of each track (by frame index)
    order = np.lexsort((tracks.frame_idx, tracks.track_idx))
    tr_s, fr_s = tracks.track_idx[order], tracks.frame_idx[order]
    first = np.full(J, -1)
    last = np.full(J, -1)
    r_first = np.full(J, -1)
    r_last = np.full(J, -1)
    first[tr_s[::-1]], r_first[tr_s[::-1]] = fr_s[::-1], order[::-1]
    last[tr_s], r_last[tr_s] = fr_s, order
    cand = np.flatnonzero((lengths >= min_track_length) & (first >= 0) & (first != last))
    if method == "gtsam":
        rows_by_track = tracks.by_track()
        gcams = [gtsam.PinholeCameraCal3_S2(gtsam.Pose3(x), _cal(c)) for x, c in zip(T, cams, strict=True)]
        for j in cand:
            rows = rows_by_track[j]
            cset = gtsam.CameraSetCal3_S2([gcams[int(i)] for i in tracks.frame_idx[rows]])
            try:
                p = np.asarray(gtsam.triangulatePoint3(
                    cset, [uv[r].reshape(2, 1) for r in rows], 1e-9, False)).reshape(3)
            except RuntimeError:
                continue
            pts[j] = p
    else:
        P = [c.K @ inverse(x)[:3, :] for x, c in zip(T, cams, strict=True)]
        pair_key = first[cand] * (len(T) + 1) + last[cand]
        for key in np.unique(pair_key):
            sel = cand[pair_key == key]
            a, b = int(first[sel[0]]), int(last[sel[0]])
            X = cv2.triangulatePoints(P[a], P[b], uv[r_first[sel]].T.copy(), uv[r_last[sel]].T.copy())
            with np.errstate(divide="ignore", invalid="ignore"):
                pts[sel] = (X[:3] / X[3]).T
    fin = np.isfinite(pts).all(axis=1)
    # ray angle between the two farthest-apart views, and cheirality in every view
    j = np.flatnonzero(fin)
    ra = pts[j] - centres[first[j]]
    rb = pts[j] - centres[last[j]]
    cosang = np.einsum("ij,ij->i", ra, rb) / (np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1))
    good = np.zeros(J, dtype=bool)
    good[j] = cosang <= np.cos(np.radians(min_angle_deg))
    depth = np.einsum("ij,ij->i", pts[tracks.track_idx] - centres[tracks.frame_idx],
                      np.array([x[:3, 2] for x in T])[tracks.frame_idx])
    behind = np.bincount(tracks.track_idx, weights=(~(depth > 0)).astype(float), minlength=J) > 0
    ok = fin & good & ~behind
    pts[~ok] = np.nan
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


def _graph(priors: list[PosePrior], poses: list[F64], pts: F64, in_graph: NDArray[np.bool_],
           tracks: Tracks, uv: F64, obs: NDArray[np.int64], gcal: list[gtsam.Cal3_S2],
           motion: list[MotionPrior], ranges: list[RangeObservation], cfg: BAConfig,
           lens: LensState | None = None) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, int]:
    """The factor graph of :func:`bundle_adjust` over observations ``obs`` (rows of
    ``tracks``) and the points ``in_graph``, initial values ``poses`` and ``pts``; and the
    number of range factors in it. With ``lens``, the observations are raw pixels on the
    shared calibration ``K(0)``, which starts at ``lens.current`` with a prior at
    ``lens.prior``."""
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for i, pr in enumerate(priors):
        cov = gtsam.noiseModel.Gaussian.Covariance(pr.covariance())
        graph.add(gtsam.PriorFactorPose3(X(i), gtsam.Pose3(pr.wTc), cov))
        values.insert(X(i), gtsam.Pose3(poses[i]))
    for m in motion:
        graph.add(_displacement_factor(m))
        graph.add(_rotation_factor(m))
    base = gtsam.noiseModel.Isotropic.Sigma(2, cfg.pixel_sigma_px)
    noise = gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Huber.Create(cfg.huber_k_px / cfg.pixel_sigma_px), base)
    if lens is None:
        for r in obs:
            i, j = int(tracks.frame_idx[r]), int(tracks.track_idx[r])
            graph.add(gtsam.GenericProjectionFactorCal3_S2(uv[r], noise, X(i), L(j), gcal[i]))
    else:
        values.insert(K(0), LensState.cal(lens.current))
        graph.add(gtsam.PriorFactorCal3Bundler(K(0), LensState.cal(lens.prior),
                                               gtsam.noiseModel.Diagonal.Sigmas(lens.sigmas)))
        for r in obs:
            i, j = int(tracks.frame_idx[r]), int(tracks.track_idx[r])
            graph.add(gtsam.GeneralSFMFactor2Cal3Bundler(lens.uv_raw[r], noise, X(i), L(j),
                                                         K(0)))
    for j in np.flatnonzero(in_graph):
        values.insert(L(int(j)), pts[j])
    n_ranges = 0
    for ro in ranges:
        if in_graph[ro.j]:
            rn = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(
                cfg.range_huber_k), gtsam.noiseModel.Isotropic.Sigma(1, ro.sigma_m))
            graph.add(gtsam.RangeFactor3D(X(ro.i), L(ro.j), float(ro.range_m), rn))
            n_ranges += 1
    return graph, values, n_ranges


def bundle_adjust(
    cameras: Camera | list[Camera],
    priors: list[PosePrior],
    tracks: Tracks,
    points_init: ArrayLike | None,
    cfg: BAConfig | None = None,
    wTc_init: list[F64] | None = None,
    joint_pairs: list[tuple[int, int]] | None = None,
    motion: list[MotionPrior] | None = None,
    ranges: list[RangeObservation] | None = None,
    outlier_rounds: int = 0,
    lens: LensPrior | None = None,
    lens_nominal: Camera | None = None,
) -> BAResult:
    """Refine poses and points by a GTSAM bundle adjustment with pose priors.

    cameras: one Camera for all frames, or one per prior (intrinsics are held fixed).
    priors: one :class:`PosePrior` per frame; frame i of ``tracks`` is ``priors[i]``.
    tracks: observations (frame, track, pixel); J = tracks.n_tracks, or the rows of
    ``points_init`` if larger.
    points_init: (J, 3) world initial points, NaN rows (or None for all) are triangulated
    from the prior poses.
    wTc_init: optional initial poses (default: the priors' poses), e.g. a warm start from
    an earlier solve; tracks are triangulated from these.
    joint_pairs: frame pairs (i, j) whose joint marginal covariance (12, 12) (order X(i),
    X(j)) is wanted in ``BAResult.joint_cov``.
    motion: optional :class:`MotionPrior` per pair of frames (indices into ``priors``) —
    the priors' relative motion with the covariance of a drifting estimator's increment.
    ranges: optional :class:`RangeObservation` per measured (frame, track) distance; a
    ranged point triangulation could not start is placed on frame i's ray at that range.
    outlier_rounds: up to this many times, the tracks with an observation whose
    reprojection error exceeds cfg.max_reproj_px after the solve are removed and the graph
    solved again from the solution (``BAResult.outliers`` marks their observations).
    lens: calibrate the camera in the solve (:class:`LensPrior`; one Camera for all
    frames, radial distortion only), starting from ``cameras`` with the prior centred on
    ``lens_nominal`` (default: ``cameras``; e.g. a warm start from an earlier calibration
    with the prior still on EXIF's camera); the result is ``BAResult.camera`` and the
    reprojection errors are of that camera.
    Returns a :class:`BAResult`. Frames without observations keep their prior (with the
    prior covariance as marginal).
    """
    t0 = time.perf_counter()
    cfg = cfg or BAConfig()
    n = len(priors)
    if n == 0:
        raise ValueError("bundle_adjust: no pose priors given")
    cams = _as_camera_list(cameras, n)
    if lens is not None and any(c != cams[0] for c in cams):
        raise ValueError("bundle_adjust: lens self-calibration needs one camera shared by "
                         "every frame")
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

    if wTc_init is not None and len(wTc_init) != n:
        raise ValueError(f"bundle_adjust: {len(wTc_init)} initial poses for {n} priors")
    wTc0 = [p.wTc for p in priors] if wTc_init is None else [np.asarray(T, float) for T in wTc_init]
    uv = undistorted_uv(cams, tracks)
    lengths = tracks.track_lengths(J)
    need = ~np.isfinite(pts).all(axis=1)
    if need.any():
        tri, ok = triangulate_tracks(cams, wTc0, tracks, cfg.min_track_length,
                                     cfg.min_triangulation_angle_deg, J)
        pts[need & ok] = tri[need & ok]
    ranges = list(ranges or [])
    for ro in ranges:
        if not (0 <= ro.i < n and 0 <= ro.j < J):
            raise ValueError(f"bundle_adjust: range from frame {ro.i} to track {ro.j}, only "
                             f"{n} frames and {J} tracks")
        if not np.isfinite(pts[ro.j]).all():
            rows = np.flatnonzero((tracks.track_idx == ro.j) & (tracks.frame_idx == ro.i))
            if rows.size:
                T, c = wTc0[ro.i], cams[ro.i]
                u, v = uv[rows[0]]  # already on the ideal pinhole
                ray = np.array([(u - c.cx) / c.fx, (v - c.cy) / c.fy, 1.0])
                pts[ro.j] = T[:3, 3] + T[:3, :3] @ (ray / np.linalg.norm(ray)) * ro.range_m
    in_graph = np.isfinite(pts).all(axis=1) & (lengths >= cfg.min_track_length)
    obs = np.flatnonzero(in_graph[tracks.track_idx]) if len(tracks) else np.zeros(0, np.int64)
    obs0 = obs

    for m in motion or []:
        if not (0 <= m.i < n and 0 <= m.j < n):
            raise ValueError(f"bundle_adjust: motion prior between frames {m.i} and {m.j}, "
                             f"only {n} frames")
    if outlier_rounds < 0:
        raise ValueError(f"bundle_adjust: outlier_rounds must be >= 0, got {outlier_rounds}")
    gcal = [_cal(c) for c in cams]
    lstate = LensState.start(lens_nominal or cams[0], cams[0], lens, tracks.uv) \
        if lens is not None else None
    err0, _ = _reproj_residuals(cams, wTc0, pts, tracks.select(obs), uv[obs])
    outlier = np.zeros(len(tracks), dtype=bool)
    poses, iterations = wTc0, 0
    initial_error = float("nan")
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(cfg.max_iterations)
    params.setRelativeErrorTol(cfg.relative_error_tol)
    params.setAbsoluteErrorTol(cfg.absolute_error_tol)
    # With a lens to calibrate, the camera as given is solved first: from a start with
    # points behind a camera GeneralSFMFactor2 gives those observations no error and no
    # gradient (gtsam's CheiralityException path), where the fixed camera's factor gives
    # them a large one, and the free lens then settles in a minimum with them there
    # (odm_data_seneca: 3.7 deg from COLMAP against 0.29 deg).
    stages = ([None] if lstate is None else [None, lstate]) + [lstate] * outlier_rounds
    for rnd, lens_now in enumerate(stages):
        graph, values, n_ranges = _graph(priors, poses, pts, in_graph, tracks, uv, obs, gcal,
                                         motion or [], ranges, cfg, lens_now)
        if rnd == 0:
            initial_error = float(graph.error(values))
        optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        with quiet_stdout(lens_now is not None):
            result = optimizer.optimize()
        iterations += int(optimizer.iterations())
        poses = [np.asarray(result.atPose3(X(i)).matrix(), dtype=float) for i in range(n)]
        for j in np.flatnonzero(in_graph):
            pts[j] = np.asarray(result.atPoint3(L(int(j))), dtype=float).reshape(3)
        if lens_now is None and lstate is not None:
            # on to the lens from this solution, without the tracks it leaves behind a
            # camera: GeneralSFMFactor2 would hold them by nothing
            _, front = _reproj_residuals(cams, poses, pts, tracks.select(obs), uv[obs])
            behind = np.unique(tracks.track_idx[obs[~front]])
            if behind.size:
                gone = np.isin(tracks.track_idx[obs], behind)
                outlier[obs[gone]] = True
                obs = obs[~gone]
                in_graph[behind] = False
            continue
        if lstate is not None:
            # the residuals below are of the camera as calibrated so far
            lstate.current = lstate.camera_of(result.atCal3Bundler(K(0)))
            cams = [lstate.current] * n
            uv = undistorted_uv(cams, tracks)
        if rnd == len(stages) - 1:
            break
        # A wrong track (LK locked onto a look-alike, typical when the attitude changes
        # between frames and the image moves far) keeps pulling with Huber's constant
        # force however far it is; the near-planar ground leaves the relative rotation
        # loosely held, so a handful of them tilt the pair by tenths of a degree. They
        # are removed and the graph solved again from the solution.
        # The whole track goes: the observations before the one that jumped are as
        # suspect (LK drifted onto the look-alike over several frames).
        e, _ = _reproj_residuals(cams, poses, pts, tracks.select(obs), uv[obs])
        bad_tr = np.unique(tracks.track_idx[obs[~(e <= cfg.max_reproj_px)]])
        if not bad_tr.size:
            break
        bad = np.isin(tracks.track_idx[obs], bad_tr)
        outlier[obs[bad]] = True
        obs = obs[~bad]
        in_graph[bad_tr] = False
    final_error = float(graph.error(result))
    log.debug("BA: %d outlying observations removed", int(outlier.sum()))

    wTc = poses
    out_pts = np.full((J, 3), np.nan)
    out_pts[in_graph] = pts[in_graph]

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
    res = BAResult(
        wTc=wTc, pose_cov=pose_cov, points=out_pts, point_valid=valid,
        reproj_rmse_px=_rmse(err[keep]), initial_error=initial_error, final_error=final_error,
        reproj_rmse_initial_px=_rmse(err0[np.isin(obs0, obs) & valid[tracks.track_idx[obs0]]]),
        iterations=iterations,
        n_observations=int(obs.size), n_points_in_graph=int(in_graph.sum()), n_ranges=n_ranges,
        outliers=outlier, camera=None if lstate is None else lstate.current,
        _graph=graph, _values=result,
    )

    if cfg.compute_covariance:
        for i in range(n):
            res.marginal(i)
    for i, j in joint_pairs or []:
        res.joint_marginal(i, j)
    res.seconds = time.perf_counter() - t0
    log.debug("BA: %d frames, %d points, %d obs, %d it, error %.4g -> %.4g, rmse %.3f px, "
              "%.2f s", n, res.n_points_in_graph, res.n_observations, res.iterations,
              initial_error, final_error, res.reproj_rmse_px, res.seconds)
    return res
