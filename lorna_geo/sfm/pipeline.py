"""Keyframe structure from motion (DESIGN §5): the library behind ``lorna-geo reconstruct``.

Every frame: features are tracked from the previous frame (Lucas–Kanade; when the camera
turned, on the previous image turned by the priors' rotation); a GTSAM bundle adjustment
over the keyframe buffer and the new frame refines the poses, with priors from the input
poses, and tracks it cannot fit leave the buffer. The frame becomes a keyframe when the
baseline/depth to the last keyframe reaches ``keyframes.keyframe_ratio``, or the share of
its features still tracked (retention) or the image overlap falls below the configured
minimum. A new keyframe is paired with the buffered keyframe whose overlap is enough and
whose baseline/depth ratio is in the band (closest to ``keyframes.pair_target_ratio``),
and the pair gives a dense cloud (rectification from the refined relative pose, SGBM) with
σ_z from eq. 5.3 plus the BA uncertainty of the relative pose.

A frame may carry a range-finder return (boresighted with the camera: the range along the
optical axis). When it becomes a keyframe a track starts at its principal point — the
laser spot — and the range from that keyframe to the spot's point enters every bundle
adjustment the keyframe is in: monocular images fix the shape of the flight, the pose
priors its scale only as well as their drift allows, the range finder to a few
centimetres.

Degenerate input never stops the pipeline: a frame with too few features is skipped and
counted; without lateral motion (hover) no pair qualifies and the result says why.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import time
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lorna_geo.core.camera import Camera
from lorna_geo.core.poses import inverse
from lorna_geo.core.progress import ProgressFn, null_progress
from lorna_geo.sfm import features
from lorna_geo.sfm.ba import bundle_adjust, project_points, relative_pose_sigmas
from lorna_geo.sfm.config import SfmConfig
from lorna_geo.sfm.dense import DegeneratePairError, DenseResult, dense_pair
from lorna_geo.sfm.global_pass import global_pass, share_error
from lorna_geo.sfm.priors import WindowPriors, range_observations
from lorna_geo.sfm.records import FrameResult, GlobalResult, Keyframe, PairPlan, SfmStats
from lorna_geo.sfm.tracks import Tracks

# the records (lorna_geo.sfm.records) stay importable from here, where they were made
__all__ = ["FrameResult", "GlobalResult", "Keyframe", "KeyframeSfM", "PairPlan", "SfmStats"]

log = logging.getLogger(__name__)

F64 = NDArray[np.float64]

# bundle adjustment: rounds of removing observations beyond ba.max_reproj_px and solving
# again (a few wrong tracks tilt the pair; see ba.bundle_adjust), in a window whose camera
# turned (a de-rotated track): there LK locks onto look-alikes. Not otherwise: on nadir
# lock-step flights with drifting priors the rounds dropped enough tracks that rocky
# cruises mapped no site at all (Monte Carlo, 30 trials: 6 emergency landings on a hazard)
_OUTLIER_ROUNDS = 2
# frame-to-frame tracking turns the previous image by the priors' rotation when the
# camera turned at least this much (deg): LK's windows only shift, they do not turn
_DEROTATE_MIN_DEG = 1.0


def _turn_rad(wTc_a: F64, wTc_b: F64) -> float:
    """Angle (rad) of the rotation between two camera poses."""
    c = (np.trace(wTc_a[:3, :3].T @ wTc_b[:3, :3]) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


class KeyframeSfM:
    """Incremental keyframe SfM for one monocular camera.

    ``add_frame(image, wTc_prior, timestamp)`` → :class:`FrameResult`. Keyframe poses are
    re-refined every frame while in the buffer; :attr:`keyframe_poses` holds the latest
    estimate of every keyframe ever made and :attr:`pair_poses` the latest joint estimate
    of each pair of consecutive keyframes (for relative-error evaluation).
    """

    def __init__(self, camera: Camera, cfg: SfmConfig | None = None, dense_online: bool = True,
                 keep_history: bool = True) -> None:
        self.camera = camera
        self.cfg = cfg or SfmConfig()
        kc = self.cfg.keyframes
        self.priors = WindowPriors(kc)
        self.dense_online = dense_online
        # per-frame solves skip the marginals; keyframes ask for the ones they need
        self._ba_cfg = dataclasses.replace(self.cfg.ba, compute_covariance=False)
        self.keep_history = keep_history
        self.history: list[Keyframe] = []
        self.pair_plans: list[PairPlan] = []
        self.keyframes: collections.deque[Keyframe] = collections.deque(maxlen=kc.buffer_size)
        self.stats = SfmStats()
        self.keyframe_poses: dict[int, F64] = {}
        self.keyframe_priors: dict[int, F64] = {}
        self.pair_poses: dict[tuple[int, int], tuple[F64, F64]] = {}
        self._points: dict[int, F64] = {}
        self._prev: NDArray[np.uint8] | None = None
        self._prev_uv = np.zeros((0, 2), np.float32)
        self._prev_ids = np.zeros(0, np.int64)
        self._next_id = 0
        self._match_id0 = 1 << 62  # first track id of the latest wide-baseline match
        # verified wide-baseline matches are fewer than tracks but each is reliable
        self._min_matches = max(15, self.cfg.features.min_features // 2)
        self._last_wTc: F64 | None = None
        self._last_prior: F64 | None = None
        self._turned_at = -(1 << 62)  # index of the latest frame tracked de-rotated
        self._index = -1
        self._range: tuple[float, float] | None = None  # the current frame's return

    # ------------------------------------------------------------------------------------
    def add_frame(self, image: ArrayLike, wTc_prior: ArrayLike, timestamp: float = 0.0,
                  rangefinder: tuple[float, float] | None = None) -> FrameResult:
        """Process one frame: image (H, W) grey or RGB of ``camera``; wTc_prior (4, 4);
        optionally the range finder's return (range m from the camera centre along the
        optical axis, its 1-σ m)."""
        t0 = time.perf_counter()
        self._index += 1
        self.stats.n_frames += 1
        prior = np.asarray(wTc_prior, dtype=float)
        if prior.shape != (4, 4) or not np.isfinite(prior).all():
            raise ValueError(f"frame {self._index}: wTc_prior must be a finite (4, 4) pose")
        self._range = None
        if rangefinder is not None:
            r, sg = (float("nan") if v is None else float(v) for v in rangefinder)
            if not (np.isfinite(r) and r > 0 and np.isfinite(sg) and sg > 0):
                raise ValueError(f"frame {self._index}: rangefinder range_m must be a positive "
                                 f"distance with a positive sigma_m, got {rangefinder}")
            if self.cfg.keyframes.use_rangefinder:
                self._range = (r, sg)
        img = features.to_grey(image)
        if img.shape != (self.camera.height, self.camera.width):
            raise ValueError(f"frame {self._index}: image is {img.shape[1]}x{img.shape[0]}, the "
                             f"camera is {self.camera.width}x{self.camera.height}")
        res = FrameResult(self._index, float(timestamp), prior, prior)
        fc = self.cfg.features
        try:
            if self._prev is None:
                self._start(img, prior, res)
                return res
            ts = time.perf_counter()
            H = self._turn(prior)
            if H is not None:
                self._turned_at = res.index
            uv, ok = features.track(self._prev, img, self._prev_uv, fc, homography=H)
            pred = None
            if ok.sum() < max(fc.min_features, 0.5 * ok.size):
                # a big step (photos, dropped frames): start the search where the pose
                # priors put the points, on the scene depth seen so far
                pred = self._predict(prior)
                if pred is not None:
                    uv2, ok2 = features.track(self._prev, img, self._prev_uv, fc, pred, H)
                    if ok2.sum() > ok.sum():
                        uv, ok = uv2, ok2
            res.seconds["track"] = time.perf_counter() - ts
            uv, ids = uv[ok], self._prev_ids[ok]
            if ids.size < fc.min_features and fc.match_fallback and self.keyframes:
                ts = time.perf_counter()
                got = self._match_to_keyframe(img, pred)
                res.seconds["match"] = time.perf_counter() - ts
                if got is not None and got[1].size > ids.size:
                    uv, ids = got
            res.n_tracked = int(ids.size)
            need = fc.min_features if ids.size == 0 or ids[0] < self._match_id0 else \
                self._min_matches
            if ids.size < need:
                n_det = len(features.detect(img, fc, n_max=fc.min_features))
                if n_det < fc.min_features:
                    return self._skip(res, f"too few features ({n_det} < {fc.min_features})")
                # a textured frame that could not be tracked: start a new segment
                self.stats.n_restarts += 1
                self.keyframes.clear()
                self._start(img, prior, res, why=f"tracking lost ({ids.size} tracked), restarted")
                return res
            self._step(img, prior, uv, ids, res)
            return res
        finally:
            res.seconds["total"] = time.perf_counter() - t0
            for k, v in res.seconds.items():
                self.stats.seconds[k] += v
            if res.reason:
                self.stats.reasons[res.reason.split(" (")[0].split(":")[0]] += 1

    # ------------------------------------------------------------------------------------
    def _rounds(self, first_index: int) -> int:
        """BA outlier rounds for a window starting at frame ``first_index``: _OUTLIER_ROUNDS
        when a frame since then was tracked de-rotated (the camera turned), else 0."""
        return _OUTLIER_ROUNDS if self._turned_at >= first_index else 0

    def _turn(self, prior: F64) -> F64 | None:
        """The rotation homography from the previous frame to this one by the priors'
        relative rotation (features.rotation_homography), or None when the camera turned
        less than _DEROTATE_MIN_DEG (tracking on the unwarped images then: nothing to gain
        from resampling them)."""
        if self._last_wTc is None or self._last_prior is None:
            return None
        cur = self._last_wTc @ inverse(self._last_prior) @ prior
        if np.degrees(_turn_rad(self._last_wTc, cur)) < _DEROTATE_MIN_DEG:
            return None
        K = self.camera.K
        return features.rotation_homography(K, K, cur[:3, :3].T @ self._last_wTc[:3, :3])

    def _predict(self, prior: F64) -> NDArray[np.float32] | None:
        """Pixels in the new frame of the previous frame's features, from the refined last
        pose moved by the priors' motion, at each feature's triangulated depth (else the
        median scene depth, else the ground plane z = keyframes.ground_z_guess_m)."""
        if self._last_wTc is None or self._last_prior is None or not self._prev_ids.size:
            return None
        A = self._last_wTc
        B = A @ inverse(self._last_prior) @ prior
        pts = np.array([self._points.get(int(t), (np.nan,) * 3) for t in self._prev_ids])
        known = np.isfinite(pts).all(axis=1)
        if known.sum() >= 8:
            z = float(np.median(((pts[known] - A[:3, 3]) @ A[:3, :3])[:, 2]))
        else:
            ray_z = (A[:3, :3] @ np.array([0.0, 0.0, 1.0]))[2]
            if ray_z > -1e-3:  # not looking down: no ground-plane guess
                return None
            z = (self.cfg.keyframes.ground_z_guess_m - A[2, 3]) / ray_z
        if not (np.isfinite(z) and z > 0):
            return None
        p = self.camera.backproject(self._prev_uv, np.full(len(self._prev_uv), z))
        p_w = p @ A[:3, :3].T + A[:3, 3]
        p_w[known] = pts[known]
        uv, front = project_points(self.camera, B, p_w)
        uv[~front] = self._prev_uv[~front]
        return uv.astype(np.float32)

    def _match_to_keyframe(self, img: NDArray[np.uint8], pred: NDArray[np.float32] | None
                           ) -> tuple[NDArray[np.float32], NDArray[np.int64]] | None:
        """Wide-baseline fallback: SIFT matches between the latest keyframe and ``img``
        become new tracks (their keyframe observations are added to that keyframe).
        pred: :meth:`_predict`'s pixels of the previous frame's features in ``img`` (their
        median motion gates the matches), or None."""
        kf = self.keyframes[-1]
        shift = None if pred is None else np.median(pred - self._prev_uv, axis=0)
        a, b = features.match_pair(kf.image, img, self.cfg.features, shift)
        if len(a) < self._min_matches:
            return None
        self._match_id0 = self._next_id
        new_ids = np.arange(self._next_id, self._next_id + len(a), dtype=np.int64)
        self._next_id += len(a)
        kf.ids = np.concatenate([kf.ids, new_ids])
        kf.uv = np.concatenate([kf.uv, a]).astype(np.float32)
        return b.astype(np.float32), new_ids

    def _skip(self, res: FrameResult, why: str) -> FrameResult:
        res.skipped, res.reason = True, why
        self.stats.n_skipped += 1
        log.info("frame %d skipped: %s", res.index, why)
        return res

    def _start(self, img: NDArray[np.uint8], prior: F64, res: FrameResult,
               why: str = "first keyframe: no pair yet") -> None:
        fc = self.cfg.features
        pts = features.detect(img, fc)
        if len(pts) < fc.min_features:
            self._skip(res, f"too few features ({len(pts)} < {fc.min_features})")
            return
        ids = np.arange(self._next_id, self._next_id + len(pts), dtype=np.int64)
        self._next_id += len(pts)
        kf = Keyframe(res.index, res.timestamp, img, prior, prior, ids, pts)
        self._seed_laser(kf)
        self._add_keyframe(kf)
        self._prev, self._prev_uv, self._prev_ids = img, kf.uv, kf.ids
        self._last_wTc, self._last_prior = prior, prior
        res.is_keyframe, res.reason, res.n_tracked = True, why, len(pts)

    def _seed_laser(self, kf: Keyframe) -> None:
        """A new keyframe with a range-finder return starts a track at the principal point
        (the boresight: where the beam hits), tracked from here like any other feature."""
        if self._range is None:
            return
        tid = self._next_id
        self._next_id += 1
        kf.ids = np.concatenate([kf.ids, [tid]]).astype(np.int64)
        kf.uv = np.concatenate([kf.uv, [[self.camera.cx, self.camera.cy]]]).astype(np.float32)
        kf.laser = (tid, *self._range)
        self.stats.n_laser_keyframes += 1

    def _add_keyframe(self, kf: Keyframe) -> None:
        self.keyframes.append(kf)
        if self.keep_history:
            self.history.append(kf)
        live = set(np.concatenate([k.ids for k in self.keyframes]).tolist())
        self._points = {t: p for t, p in self._points.items() if t in live}
        self.stats.n_keyframes += 1
        self.keyframe_poses[kf.index] = kf.wTc
        self.keyframe_priors[kf.index] = kf.prior

    def _step(self, img: NDArray[np.uint8], prior: F64, uv: NDArray[np.float32],
              ids: NDArray[np.int64], res: FrameResult) -> None:
        cfg, kc = self.cfg, self.cfg.keyframes
        kfs = list(self.keyframes)
        nk = len(kfs)
        # --- bundle adjustment over the buffer + the new frame ---------------------------
        ts = time.perf_counter()
        obs_f = [np.full(k.ids.size, i) for i, k in enumerate(kfs)] + [np.full(ids.size, nk)]
        obs_id = np.concatenate([k.ids for k in kfs] + [ids])
        obs_uv = np.concatenate([k.uv for k in kfs] + [uv]).astype(float)
        uniq, tidx, counts = np.unique(obs_id, return_inverse=True, return_counts=True)
        usable = counts >= 2
        if usable.sum() > kc.max_ba_tracks:
            # the longest tracks, those seen by the new frame first: they tie the most
            # frames together and fix the new pose; the rest adds time, not accuracy. The
            # laser spots before all: they carry the scale
            lasers = [k.laser[0] for k in kfs if k.laser is not None]
            score = counts + 1000 * np.isin(uniq, ids) + 100000 * np.isin(uniq, lasers)
            order = np.argsort(-score, kind="stable")
            usable = np.zeros_like(usable)
            usable[order[: kc.max_ba_tracks]] = True
        keep = usable[tidx]
        uniq_kept, tidx = np.unique(obs_id[keep], return_inverse=True)
        tracks = Tracks(np.concatenate(obs_f)[keep], tidx, obs_uv[keep])
        # warm start: the new frame moves from the last refined pose by the prior's motion
        guess = self._last_wTc @ inverse(self._last_prior) @ prior
        init = [k.wTc for k in kfs] + [guess]
        pts0 = np.array([self._points.get(int(t), (np.nan,) * 3) for t in uniq_kept]).reshape(-1, 3)
        motion = self.priors.motion([(k.index, k.prior) for k in kfs] + [(res.index, prior)])
        pri = [self.priors.window_prior(k, i == 0) for i, k in enumerate(kfs)]
        ba = bundle_adjust(self.camera, pri + [self.priors.prior(prior, res.index, first=False)],
                           tracks, pts0, self._ba_cfg, wTc_init=init, motion=motion,
                           ranges=range_observations(kfs, uniq_kept),
                           outlier_rounds=self._rounds(kfs[0].index))
        res.seconds["ba"] = time.perf_counter() - ts
        if ba.outliers.any():
            # wrong tracks leave the buffer for good: else every later solve meets them
            rows = np.flatnonzero(keep)[ba.outliers]
            fr, bad_id = np.concatenate(obs_f)[rows], obs_id[rows]
            for i, k in enumerate(kfs):
                drop = np.isin(k.ids, bad_id[fr == i])
                if drop.any():
                    k.ids, k.uv = k.ids[~drop], k.uv[~drop]
            drop = np.isin(ids, bad_id[fr == nk])
            uv, ids = uv[~drop], ids[~drop]
        res.ba = ba
        for k, T in zip(kfs, ba.wTc[:nk], strict=True):
            k.wTc = T
            self.keyframe_poses[k.index] = T
        for a, b in zip(kfs[:-1], kfs[1:], strict=True):
            self.pair_poses[(a.index, b.index)] = (a.wTc, b.wTc)
        for t, p, v in zip(uniq_kept, ba.points, ba.point_valid, strict=True):
            if v:
                self._points[int(t)] = p
            else:
                self._points.pop(int(t), None)
        wTc = ba.wTc[nk]
        res.wTc = wTc
        self._last_wTc, self._last_prior = wTc, prior
        self._prev, self._prev_uv, self._prev_ids = img, uv, ids

        # --- scene depth and the geometry of every buffered keyframe to the new frame ---
        vis = np.isin(uniq_kept, ids) & ba.point_valid
        if vis.sum() < 8:
            res.reason = ("no triangulated structure: no lateral motion (hover?)"
                          f" ({int(vis.sum())} points)")
            return
        p_new = (ba.points[vis] - wTc[:3, 3]) @ wTc[:3, :3]
        z_med = float(np.median(p_new[:, 2]))
        z_lo, z_hi = np.percentile(p_new[:, 2], [2, 98])
        # a few badly triangulated points must not open the search band to the horizon
        z_lo, z_hi = max(float(z_lo), 0.5 * z_med), min(float(z_hi), 2.0 * z_med)
        geo = [self._geometry(k, wTc, ids, z_med) for k in kfs]
        ratio_last, retention_last, overlap_last = geo[-1]
        res.baseline_ratio = ratio_last
        make_kf = (ratio_last >= kc.keyframe_ratio or retention_last < kc.min_retention
                   or overlap_last < kc.min_overlap)
        if not make_kf:
            best = max(g[0] for g in geo)
            if best < kc.min_baseline_ratio:
                res.reason = (f"no lateral motion: largest baseline/depth {best:.3g} < "
                              f"{kc.min_baseline_ratio} (hover?)")
            else:
                res.reason = "not a keyframe"
            return
        # --- dense pair for the new keyframe --------------------------------------------
        cand = [(abs(np.log(g[0] / kc.pair_target_ratio)), i) for i, g in enumerate(geo)
                if kc.min_baseline_ratio <= g[0] <= kc.max_baseline_ratio
                and g[2] >= kc.pair_min_overlap and g[1] >= kc.pair_min_retention]
        new_kf = Keyframe(res.index, res.timestamp, img, prior, wTc, ids.copy(), uv.copy())
        res.is_keyframe = True
        if not cand:
            res.reason = ("no keyframe pair with baseline/depth in "
                          f"[{kc.min_baseline_ratio}, {kc.max_baseline_ratio}], overlap ≥ "
                          f"{kc.pair_min_overlap} and feature retention ≥ {kc.pair_min_retention}")
            if max(g[0] for g in geo) < kc.min_baseline_ratio:
                res.reason = (f"no lateral motion: largest baseline/depth "
                              f"{max(g[0] for g in geo):.3g} < {kc.min_baseline_ratio} (hover?)")
                res.is_keyframe = False
        elif not self.dense_online:
            _, i = min(cand)
            res.pair_index = kfs[i].index
            self.pair_plans.append(PairPlan(res.index, kfs[i].index, res.timestamp,
                                            (0.8 * max(z_lo, 1e-3), 1.25 * z_hi)))
            res.reason = "dense deferred to finalize"
        else:
            _, i = min(cand)
            k = kfs[i]
            res.pair_index = k.index
            ts = time.perf_counter()
            sig = None
            C = ba.joint_marginal(nk, i)
            if np.isfinite(C).all():
                sig = relative_pose_sigmas(C, wTc, k.wTc)
            res.seconds["marginals"] = time.perf_counter() - ts
            ts = time.perf_counter()
            try:
                d = dense_pair(img, k.image, self.camera, self.camera, wTc, k.wTc, cfg.dense,
                               depth_range_m=(0.8 * max(z_lo, 1e-3), 1.25 * z_hi),
                               timestamp=res.timestamp, pose_sigmas=sig)
            except DegeneratePairError as e:
                res.reason = f"pair degenerate: {e}"
            else:
                share_error(d, C, wTc, k.wTc, cfg.dense)
                res.dense, res.cloud = d, d.cloud
                self.stats.n_clouds += 1
                self.stats.n_points += len(d.cloud)
                res.reason = ""
            res.seconds["dense"] = time.perf_counter() - ts
        if res.is_keyframe:
            res.pose_cov = ba.marginal(nk)
            self._seed_laser(new_kf)
            self._prev_uv, self._prev_ids = new_kf.uv, new_kf.ids
            self._replenish(new_kf)
            full = len(self.keyframes) >= (self.keyframes.maxlen or 0)
            self.priors.anchor_next(ba, kfs, full)
            self._add_keyframe(new_kf)

    def _geometry(self, k: Keyframe, wTc: F64, ids: NDArray[np.int64], z: float
                  ) -> tuple[float, float, float]:
        """(baseline/depth, feature retention, image overlap) of keyframe ``k`` to the new
        frame at scene depth ``z``."""
        c = self.camera
        b = float(np.linalg.norm(wTc[:3, 3] - k.wTc[:3, 3]))
        retention = float(np.isin(k.ids, ids).mean()) if k.ids.size else 0.0
        gu, gv = np.meshgrid(np.linspace(0, c.width - 1, 8), np.linspace(0, c.height - 1, 6))
        g = np.stack([gu.ravel(), gv.ravel()], axis=1)
        p_w = c.backproject(g, np.full(len(g), z)) @ wTc[:3, :3].T + wTc[:3, 3]
        if c.has_distortion:
            # back through the lens: backproject removed the distortion, and the ideal
            # pinhole put a barrel lens's undistorted border outside the image even without
            # motion (k1 = -0.25: overlap 0.5 < min_overlap, every frame a keyframe). The
            # pixels' own extent, not their centres, bounds the image: the grid's border
            # points come back from the round trip a hair off the edge
            pc = (p_w - k.wTc[:3, 3]) @ k.wTc[:3, :3]
            uv, front = c.project(pc), pc[:, 2] > 0
            lo, hi_u, hi_v = -0.5, c.width - 0.5, c.height - 0.5
        else:
            uv, front = project_points(c, k.wTc, p_w)
            lo, hi_u, hi_v = 0.0, c.width - 1.0, c.height - 1.0
        inside = front & (uv[:, 0] >= lo) & (uv[:, 1] >= lo) & (uv[:, 0] <= hi_u) \
            & (uv[:, 1] <= hi_v)
        return b / z, retention, float(inside.mean())

    def _replenish(self, kf: Keyframe) -> None:
        """Top the tracked features of a new keyframe up to cfg.features.max_features."""
        fc = self.cfg.features
        n_new = fc.max_features - kf.ids.size
        if n_new < fc.max_features // 10:
            return
        pts = features.detect(kf.image, fc, n_max=n_new, avoid=kf.uv)
        if not len(pts):
            return
        new_ids = np.arange(self._next_id, self._next_id + len(pts), dtype=np.int64)
        self._next_id += len(pts)
        kf.ids = np.concatenate([kf.ids, new_ids])
        kf.uv = np.concatenate([kf.uv, pts]).astype(np.float32)
        self._prev_uv, self._prev_ids = kf.uv, kf.ids

    # ------------------------------------------------------------------------------------
    def finalize(self, dense: bool = True, progress: ProgressFn = null_progress,
                 on_cloud: Callable[[int, DenseResult], None] | None = None) -> GlobalResult:
        """Bundle-adjust every keyframe of the run together (needs ``keep_history``) and,
        with ``dense``, make the dense cloud of every planned pair from those poses
        (``dense_online=False``: tracking only plans them). The longer span pins the scale
        and heading of the whole flight better than any one buffer. ``on_cloud(index,
        result)``: each cloud as soon as it is done, in plan order (see
        :func:`~lorna_geo.sfm.global_pass.global_pass`)."""
        out = global_pass(self.camera, self.cfg, self._ba_cfg, self.history, self.pair_plans,
                          self.priors, self._rounds(self.history[0].index) if self.history else 0,
                          dense, progress, on_cloud)
        if out.ba is not None:
            self.stats.n_ranges = out.ba.n_ranges
        self.stats.n_clouds += len(out.clouds)
        self.stats.n_points += sum(len(d.cloud) for _, d in out.clouds)
        return out
