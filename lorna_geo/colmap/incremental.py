"""Initial poses from the images alone: a small incremental reconstruction (two-view start,
PnP resection, triangulation), brought into the priors' world frame by a Sim(3) onto the
prior camera centres (the GPS).

Why: the bundle adjustment triangulates its points from its starting poses. When the
priors' attitude is far off — a kite or a hand-held camera without gimbal data, whose
photos look anywhere from nadir to above the horizon (odm_data_lewis: tilts 7–100°,
150–178° from the nadir guess for a third of the photos) — those points are garbage and
the photos never register. COLMAP's incremental mapper does not need attitude priors;
this is its skeleton, with the final refinement left to the GTSAM BA and its priors:

1. the start pair: the verified pair with the most tracks triangulated at a median ray
   angle of at least ``min_init_angle_deg`` (its essential-matrix R, t; unit baseline);
2. repeatedly the unregistered image that sees the most triangulated tracks, by
   ``cv2.solvePnPRansac`` (EPnP + LM refinement on the inliers), then the tracks it makes
   triangulable (multi-view DLT over the registered observations, kept when every
   registered view reprojects within ``max_reproj_px`` and the rays meet at
   ``min_angle_deg`` or more); a bundle adjustment (the sfm BA with weak priors, one
   camera held) each time the registered set has grown by ``refine_growth`` and at the
   end, on each image's ``refine_points_per_image`` longest tracks; the other points and those that
   then fail the checks are triangulated again from the refined poses;
3. a Sim(3) of the registered centres onto the prior centres (RANSAC over triples, then
   Umeyama on the inliers, numpy only: the photo path runs without pycolmap; nearly
   collinear centres — one flight line — bring in the prior orientations, which fix the
   roll about the line).

Images it cannot resect keep their priors (the BA still lists them with the reason).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from lorna_geo.colmap.config import IncrementalConfig
from lorna_geo.core.camera import Camera
from lorna_geo.sfm.ba import PosePrior, bundle_adjust
from lorna_geo.sfm.config import BAConfig
from lorna_geo.sfm.tracks import Tracks

log = logging.getLogger(__name__)
F64 = NDArray[np.float64]


@dataclass
class IncrementalResult:
    """World poses (None where not resected) and points (J, 3; NaN where not
    triangulated) in the priors' frame, the resection order and a summary."""

    wTc: list[F64 | None]
    points: F64
    order: list[int] = field(default_factory=list)
    info: dict = field(default_factory=dict)


def _pose(R: F64, t: F64) -> F64:
    """wTc from the world→camera R, t (x_c = R·x_w + t)."""
    T = np.eye(4)
    T[:3, :3] = R.T
    T[:3, 3] = -R.T @ np.asarray(t, float).ravel()
    return T


class _Builder:
    """The growing reconstruction: poses (cTw 3×4) and points in the start pair's frame."""

    def __init__(self, camera: Camera, tracks: Tracks, n: int, cfg: IncrementalConfig) -> None:
        self.camera, self.tracks, self.cfg, self.n = camera, tracks, cfg, n
        self.f = float(0.5 * (camera.fx + camera.fy))
        self.xy = camera.pixels_to_normalized(tracks.uv)
        self.frame, self.track = tracks.frame_idx, tracks.track_idx
        self.J = tracks.n_tracks
        self.n_rows = len(tracks)
        self.P: dict[int, F64] = {}
        self.order: list[int] = []
        self.X = np.full((self.J, 3), np.nan)

    def _rows(self, tracks_: NDArray[np.int64]) -> NDArray[np.int64]:
        """Observation rows of ``tracks_`` in the registered images."""
        reg = np.zeros(self.n, bool)
        reg[list(self.P)] = True
        want = np.zeros(self.J, bool)
        want[tracks_] = True
        return np.flatnonzero(want[self.track] & reg[self.frame])

    def _proj(self) -> F64:
        """(n, 3, 4) cTw of the registered images (NaN elsewhere)."""
        P = np.full((self.n, 3, 4), np.nan)
        for k, M in self.P.items():
            P[k] = M
        return P

    def _good(self, X: F64, rows: NDArray[np.int64], P: F64) -> NDArray[np.bool_]:
        """(J,) the points X (J, 3) in front of and reprojecting within max_reproj_px in
        every registered view of ``rows``, with rays at min_angle_deg or more (tracks
        without rows: False)."""
        tr = self.track[rows]
        Pr = P[self.frame[rows]]
        x = np.einsum("rij,rj->ri", Pr[:, :, :3], X[tr]) + Pr[:, :, 3]
        with np.errstate(invalid="ignore", divide="ignore"):
            err = np.hypot(*(x[:, :2] / x[:, 2:] - self.xy[rows]).T) * self.f
            bad = ~(x[:, 2] > 0) | ~(err <= self.cfg.max_reproj_px)
        C = -np.einsum("rji,rj->ri", Pr[:, :, :3], Pr[:, :, 3])
        ray = X[tr] - C
        ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-12)
        # angle against the track's first registered ray (as COLMAP's largest angle, near)
        first = np.full(self.J, -1)
        first[tr[::-1]] = rows[::-1]
        ref = np.zeros((self.n_rows, 3))
        ref[rows] = ray
        cos = np.einsum("ij,ij->i", ray, ref[first[tr]])
        min_cos = np.ones(self.J)
        np.minimum.at(min_cos, tr, np.nan_to_num(cos, nan=1.0))
        ok = np.zeros(self.J, bool)
        ok[tr] = True
        np.logical_and.at(ok, tr, ~bad)
        return ok & (min_cos <= np.cos(np.radians(self.cfg.min_angle_deg)))

    def triangulate(self, tracks_to_try: NDArray[np.int64] | None = None) -> int:
        """Points for the tracks without one that two or more registered images see
        (multi-view DLT over their registered observations, normal equations)."""
        cand = np.arange(self.J) if tracks_to_try is None else np.asarray(tracks_to_try)
        cand = cand[~np.isfinite(self.X[cand, 0])]
        if not len(cand):
            return 0
        rows = self._rows(cand)
        tr = self.track[rows]
        cnt = np.bincount(tr, minlength=self.J)
        rows = rows[cnt[tr] >= 2]
        if not len(rows):
            return 0
        tr = self.track[rows]
        P = self._proj()
        Pr = P[self.frame[rows]]
        xy = self.xy[rows]
        e1 = xy[:, :1] * Pr[:, 2] - Pr[:, 0]
        e2 = xy[:, 1:] * Pr[:, 2] - Pr[:, 1]
        AtA = np.zeros((self.J, 4, 4))
        np.add.at(AtA, tr, np.einsum("ri,rj->rij", e1, e1) + np.einsum("ri,rj->rij", e2, e2))
        ut = np.unique(tr)
        w, V = np.linalg.eigh(AtA[ut])
        Xh = V[:, :, 0]
        X = np.full((self.J, 3), np.nan)
        with np.errstate(invalid="ignore", divide="ignore"):
            X[ut] = Xh[:, :3] / Xh[:, 3:]
        ok = self._good(X, rows, P) & np.isfinite(X[:, 0])
        self.X[ok] = X[ok]
        return int(ok.sum())

    def refine(self) -> None:
        """Bundle adjustment of the registered images and their points (the first image
        held, the others under weak priors that only keep the problem well posed); the
        points that then fail :meth:`_check` are dropped."""
        reg = sorted(self.P)
        fmap = -np.ones(self.n, np.int64)
        fmap[reg] = np.arange(len(reg))
        rows = np.flatnonzero((fmap[self.frame] >= 0) & np.isfinite(self.X[self.track, 0]))
        if len(rows) < 10:
            return
        # each image's longest tracks only: they hold the poses (every image keeps its
        # share, or one left out would keep a pose in the old scale); the rest are
        # triangulated again after
        cnt = np.bincount(self.track[rows], minlength=self.J)
        order = rows[np.lexsort((-cnt[self.track[rows]], self.frame[rows]))]
        f_sorted = self.frame[order]
        rank = np.arange(len(order)) - np.searchsorted(f_sorted, f_sorted)
        keep = np.unique(self.track[order[rank < self.cfg.refine_points_per_image]])
        drop = np.setdiff1d(np.flatnonzero(cnt), keep)
        self.X[drop] = np.nan
        rows = rows[np.isin(self.track[rows], keep)]
        tids, tnew = np.unique(self.track[rows], return_inverse=True)
        sub = Tracks(fmap[self.frame[rows]], tnew.astype(np.int64), self.tracks.uv[rows])
        wTc = [_pose(self.P[k][:, :3], self.P[k][:, 3]) for k in reg]
        C = np.array([T[:3, 3] for T in wTc])
        scale = float(np.median(np.linalg.norm(C - C.mean(0), axis=1))) or 1.0
        priors = [PosePrior(T, np.full(3, 1e-4 if a == 0 else 1.0),
                            np.full(3, 1e-4 * scale if a == 0 else 10.0 * scale))
                  for a, T in enumerate(wTc)]
        res = bundle_adjust(self.camera, priors, sub, self.X[tids],
                            BAConfig(compute_covariance=False, relative_error_tol=1e-4,
                                     max_iterations=self.cfg.refine_iterations,
                                     max_reproj_px=self.cfg.max_reproj_px))
        for a, k in enumerate(reg):
            T = np.linalg.inv(res.wTc[a])
            self.P[k] = T[:3, :4].copy()
        self.X[tids] = np.where(res.point_valid[:, None], res.points, np.nan)
        live = tids[np.isfinite(self.X[tids, 0])]
        ok = self._good(self.X, self._rows(live), self._proj())
        self.X[live[~ok[live]]] = np.nan

    def correspondences(self, i: int) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Rows of image i's observations whose track has a point, and those tracks."""
        rows = np.flatnonzero((self.frame == i) & np.isfinite(self.X[self.track, 0]))
        return rows, self.track[rows]

    def resect(self, i: int) -> int:
        """Register image i by PnP; returns the inliers (0 when it failed)."""
        rows, tr = self.correspondences(i)
        if len(rows) < self.cfg.min_pnp_points:
            return 0
        obj = self.X[tr].astype(np.float64)
        img = self.xy[rows].astype(np.float64)
        try:
            ok, rvec, tvec, inl = cv2.solvePnPRansac(
                obj, img, np.eye(3), None, iterationsCount=self.cfg.pnp_iterations,
                reprojectionError=self.cfg.max_reproj_px / self.f, confidence=0.9999,
                flags=cv2.SOLVEPNP_EPNP)
        except cv2.error:
            return 0
        if not ok or inl is None:
            return 0
        inl = inl.ravel()
        if len(inl) < max(self.cfg.min_pnp_points, self.cfg.min_pnp_inlier_ratio * len(rows)):
            return 0
        rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], np.eye(3), None, rvec, tvec)
        R = cv2.Rodrigues(rvec)[0]
        # recount after the refinement, in front of the camera: EPnP on a few far points
        # can land on a mirrored pose whose RANSAC count looked fine
        x = obj @ R.T + tvec.ravel()
        with np.errstate(invalid="ignore", divide="ignore"):
            err = np.hypot(*(x[:, :2] / x[:, 2:] - img).T) * self.f
        good = int(((x[:, 2] > 0) & (err <= self.cfg.max_reproj_px)).sum())
        log.debug("resect %d: %d correspondences, %d RANSAC inliers, %d after LM", i,
                  len(rows), len(inl), good)
        if good < max(self.cfg.min_pnp_points, self.cfg.min_pnp_inlier_ratio * len(rows)):
            return 0
        self.P[i] = np.c_[R, tvec.ravel()]
        return good


def umeyama(A: F64, B: F64, w: F64 | None = None) -> tuple[float, F64, F64]:
    """s, R, t minimising Σ w·|s·R·a + t − b|² (Umeyama 1991)."""
    w = np.ones(len(A)) if w is None else np.asarray(w, float)
    w = w / w.sum()
    ma, mb = w @ A, w @ B
    A0, B0 = A - ma, B - mb
    H = (w[:, None] * B0).T @ A0
    U, S, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    var = float(w @ np.sum(A0 ** 2, axis=1))
    s = float(np.trace(np.diag(S) @ D) / var) if var > 0 else 1.0
    return s, R, mb - s * R @ ma


def robust_sim3(src: list[F64], ref: list[F64], max_error_ratio: float,
                line_ratio: float, seed: int = 0, iterations: int = 300
                ) -> tuple[float, F64, F64, int] | None:
    """Sim(3) (s, R, t, inliers) of the ``src`` poses' centres onto the ``ref`` ones:
    RANSAC over centre triples with the threshold ``max_error_ratio`` × the reference
    spread, Umeyama on the inliers. When the inlier centres are nearly collinear (second
    singular value below ``line_ratio`` of the first) the rotation about the line is
    not fixed by them: the orientations join the fit (virtual points one spread along
    each camera axis, as :func:`lorna_geo.colmap.align._pose_refine`)."""
    A = np.array([T[:3, 3] for T in src])
    B = np.array([T[:3, 3] for T in ref])
    if len(A) < 3:
        return None
    spread = float(np.sqrt(np.mean(np.sum((B - B.mean(0)) ** 2, axis=1)))) or 1.0
    thr = max_error_ratio * spread
    rng = np.random.default_rng(seed)
    best, best_n = None, -1
    for _ in range(iterations):
        idx = rng.choice(len(A), 3, replace=False)
        if np.linalg.matrix_rank(A[idx] - A[idx].mean(0), tol=1e-9) < 2:
            continue
        s, R, t = umeyama(A[idx], B[idx])
        k = int((np.linalg.norm(s * A @ R.T + t - B, axis=1) <= thr).sum())
        if k > best_n:
            best, best_n = (s, R, t), k
    if best is None:
        return None
    s, R, t = best
    inl = np.linalg.norm(s * A @ R.T + t - B, axis=1) <= thr
    s, R, t = umeyama(A[inl], B[inl])
    sv = np.linalg.svd(B[inl] - B[inl].mean(0), compute_uv=False)
    if sv[0] > 0 and sv[1] / sv[0] < line_ratio:
        L = float(np.sqrt(np.mean(np.sum((A[inl] - A[inl].mean(0)) ** 2, axis=1)))) or 1.0
        P, Q = [], []
        for k in np.flatnonzero(inl):
            P.append(A[k])
            Q.append(B[k])
            for ax in range(3):
                P.append(A[k] + L * src[k][:3, ax])
                Q.append(B[k] + s * L * ref[k][:3, ax])
        s, R, t = umeyama(np.array(P), np.array(Q))
    return s, R, t, int(inl.sum())


def _start_pair(b: _Builder, rel: dict[tuple[int, int], tuple]) -> tuple[int, int] | None:
    """The verified pair with the most tracks triangulated (reprojection, angle) whose
    median ray angle is at least min_init_angle_deg; ties by inliers."""
    best, best_score = None, 0
    for (i, j), v in sorted(rel.items(), key=lambda kv: -kv[1][1]):
        if v[2] is None:
            continue
        b.P = {i: np.c_[np.eye(3), np.zeros(3)], j: np.c_[np.asarray(v[0], float),
                                                         np.asarray(v[2], float).ravel()]}
        shared = np.intersect1d(b.track[b.frame == i], b.track[b.frame == j])
        if len(shared) <= best_score:
            continue
        b.X[:] = np.nan
        made = b.triangulate(shared)
        if made <= best_score:
            continue
        pts = b.X[shared][np.isfinite(b.X[shared, 0])]
        c2 = -b.P[j][:, :3].T @ b.P[j][:, 3]
        a = np.einsum("ij,ij->i", pts, pts - c2) / (np.linalg.norm(pts, axis=1)
                                                     * np.linalg.norm(pts - c2, axis=1))
        if np.degrees(np.median(np.arccos(np.clip(a, -1, 1)))) >= b.cfg.min_init_angle_deg:
            best, best_score = (i, j), made
    return best


def _grow_model(camera: Camera, tracks: Tracks, rel: dict[tuple[int, int], tuple], n: int,
                cfg: IncrementalConfig, taken: set[int]) -> _Builder | None:
    """One model from a start pair of images outside ``taken``, grown by resection of
    images outside ``taken``; None when no start pair is left."""
    b = _Builder(camera, tracks, n, cfg)
    start = _start_pair(b, {p: v for p, v in rel.items() if not (set(p) & taken)})
    if start is None:
        return None
    i, j = start
    v = rel[start]
    b.P = {i: np.c_[np.eye(3), np.zeros(3)], j: np.c_[np.asarray(v[0], float),
                                                     np.asarray(v[2], float).ravel()]}
    b.X[:] = np.nan
    b.triangulate()
    b.refine()
    b.triangulate()
    b.order = [i, j]
    refined_at = 2
    failed: dict[int, int] = {}  # image -> correspondences when its resection failed
    while True:
        cand = []
        for k in range(n):
            if k in b.P or k in taken:
                continue
            c = len(b.correspondences(k)[0])
            if c >= cfg.min_pnp_points and c > failed.get(k, 0):
                cand.append((c, k))
        if not cand:
            break
        c, k = max(cand)
        if b.resect(k):
            b.order.append(k)
            rows = np.flatnonzero(b.frame == k)
            b.triangulate(np.unique(b.track[rows]))
            if len(b.P) >= cfg.refine_growth * refined_at:
                b.refine()
                b.triangulate()
                refined_at = len(b.P)
        else:
            failed[k] = c
    if len(b.P) > refined_at:
        b.refine()
        b.triangulate()
    return b


def incremental_poses(camera: Camera, tracks: Tracks, rel: dict[tuple[int, int], tuple],
                      prior_wTc: list[F64], cfg: IncrementalConfig | None = None
                      ) -> IncrementalResult | None:
    """Poses and points from the images (``tracks``: pixels as measured; ``rel``: the
    pairs' (c_j R c_i, inliers, unit t)) in the frame of the ``prior_wTc`` centres.

    When the first model stops growing (a turn between flight lines the matches do not
    bridge), another is started from the images left, up to ``max_models``; each model
    of ``min_model_images`` (at least three) or more images is placed on the priors by
    its own Sim(3) (smaller ones are left out). None when no model could be placed."""
    cfg = cfg or IncrementalConfig()
    n = len(prior_wTc)
    if not len(tracks) or not rel:
        return None
    wTc: list[F64 | None] = [None] * n
    pts = np.full((tracks.n_tracks, 3), np.nan)
    taken: set[int] = set()
    models = []
    order: list[int] = []
    for _ in range(cfg.max_models):
        b = _grow_model(camera, tracks, rel, n, cfg, taken)
        if b is None:
            break
        reg = sorted(b.P)
        taken.update(reg)
        if len(reg) < max(3, cfg.min_model_images):
            continue
        src = [_pose(b.P[k][:, :3], b.P[k][:, 3]) for k in reg]
        fit = robust_sim3(src, [np.asarray(prior_wTc[k], float) for k in reg],
                          cfg.align_max_error_ratio, cfg.align_line_ratio)
        if fit is None:
            continue
        sc, Rg, tg, n_inl = fit
        for k, T in zip(reg, src, strict=True):
            W = np.eye(4)
            W[:3, :3] = Rg @ T[:3, :3]
            W[:3, 3] = sc * Rg @ T[:3, 3] + tg
            wTc[k] = W
        X = sc * b.X @ Rg.T + tg
        new = ~np.isfinite(pts[:, 0]) & np.isfinite(X[:, 0])  # the larger model's first
        pts[new] = X[new]
        order += b.order
        models.append({"start_pair": b.order[:2], "images": reg, "sim3_inliers": n_inl,
                       "points": int(np.isfinite(b.X[:, 0]).sum())})
    if not models:
        return None
    placed = [k for k in range(n) if wTc[k] is not None]
    info = {"models": models, "resected": len(placed), "images": n,
            "points": int(np.isfinite(pts[:, 0]).sum()),
            "not_resected": sorted(set(range(n)) - set(placed))}
    log.info("incremental start: %d/%d images placed in %d model(s) of %s images, %d points",
             len(placed), n, len(models), [len(m["images"]) for m in models], info["points"])
    return IncrementalResult(wTc, pts, order, info)


def overlap_pairs(camera: Camera, inc: IncrementalResult, tracks: Tracks,
                  tried: set[tuple[int, int]], min_share: float = 0.2,
                  max_per_image: int = 6, prior_wTc: list[F64] | None = None
                  ) -> list[tuple[int, int]]:
    """Pairs (i < j) not in ``tried`` worth matching now that ``inc`` has placed the
    images: those where at least ``min_share`` of one image's points project inside the
    other (in front; up to ``max_per_image`` best per image), and for an image it did not
    place the pairs with the 2 × ``max_per_image`` nearest ``prior_wTc`` centres (all
    images without them). Prior positions say little about overlap when the cameras look
    anywhere (a kite's photos sharing a view from 30 m apart)."""
    n = len(inc.wTc)
    placed = [k for k in range(n) if inc.wTc[k] is not None]
    ok = np.isfinite(inc.points[tracks.track_idx, 0])
    pts = {k: inc.points[np.unique(tracks.track_idx[ok & (tracks.frame_idx == k)])]
           for k in placed}
    share = np.zeros((n, n))
    for j in placed:
        T = inc.wTc[j]
        R, c = T[:3, :3], T[:3, 3]  # type: ignore[index]
        for i in placed:
            if i == j or not len(pts[i]):
                continue
            x = (pts[i] - c) @ R
            front = x[:, 2] > 0
            u = camera.fx * x[front, 0] / x[front, 2] + camera.cx
            v = camera.fy * x[front, 1] / x[front, 2] + camera.cy
            inside = (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
            share[i, j] = inside.sum() / len(pts[i])
    score = np.maximum(share, share.T)
    out: set[tuple[int, int]] = set()
    for i in placed:
        cand = [(score[i, j], j) for j in placed
                if j != i and score[i, j] >= min_share and (min(i, j), max(i, j)) not in tried]
        for _, j in sorted(cand, reverse=True)[:max_per_image]:
            out.add((min(i, j), max(i, j)))
    for k in sorted(set(range(n)) - set(placed)):
        others = [j for j in range(n) if j != k and (min(k, j), max(k, j)) not in tried]
        if prior_wTc is not None:
            c = np.asarray(prior_wTc[k], float)[:3, 3]
            others = sorted(others, key=lambda j: float(np.linalg.norm(
                np.asarray(prior_wTc[j], float)[:3, 3] - c)))[: 2 * max_per_image]
        out.update((min(k, j), max(k, j)) for j in others)
    return sorted(out)


__all__ = ["IncrementalConfig", "IncrementalResult", "incremental_poses", "overlap_pairs"]
