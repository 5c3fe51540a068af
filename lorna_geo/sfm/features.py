"""OpenCV features for the keyframe buffer: Shi–Tomasi corners (cv2.goodFeaturesToTrack)
tracked frame to frame by pyramidal Lucas–Kanade (cv2.calcOpticalFlowPyrLK) with a
forward–backward consistency check, optionally on the previous image turned by the
camera's rotation between the frames (gyro-aided tracking)."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from lorna_geo.sfm.config import FeatureConfig

F32 = NDArray[np.float32]


def to_grey(img: ArrayLike) -> NDArray[np.uint8]:
    """(H, W) uint8 grey from grey or RGB input (uint8 or float in [0, 1])."""
    a = np.asarray(img)
    if a.ndim == 3:
        a = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY if a.shape[2] == 3 else cv2.COLOR_RGBA2GRAY)
    if a.dtype != np.uint8:
        scale = 255.0 if a.dtype.kind == "f" and float(np.nanmax(a, initial=0.0)) <= 1.0 else 1.0
        a = np.clip(np.nan_to_num(a * scale), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(a)


def detect(img: NDArray[np.uint8], cfg: FeatureConfig, n_max: int | None = None,
           avoid: ArrayLike | None = None) -> F32:
    """Corners (N, 2) float32 px. ``avoid``: (K, 2) existing features — no new corner
    within cfg.min_distance_px of them (keeps the buffer evenly spread)."""
    n = cfg.max_features if n_max is None else n_max
    if n <= 0:
        return np.zeros((0, 2), np.float32)
    mask = None
    if avoid is not None and len(np.asarray(avoid)):
        mask = np.full(img.shape[:2], 255, np.uint8)
        r = max(1, round(cfg.min_distance_px))
        for x, y in np.asarray(avoid, dtype=np.float32).reshape(-1, 2):
            cv2.circle(mask, (round(float(x)), round(float(y))), r, 0, -1)
    pts = cv2.goodFeaturesToTrack(img, maxCorners=int(n), qualityLevel=cfg.quality_level,
                                  minDistance=cfg.min_distance_px, mask=mask,
                                  blockSize=cfg.block_size)
    if pts is None:
        return np.zeros((0, 2), np.float32)
    return pts.reshape(-1, 2).astype(np.float32)


def rotation_homography(K_prev: ArrayLike, K_cur: ArrayLike, cRp: ArrayLike) -> NDArray[np.float64]:
    """The infinite homography H = K_cur·R·K_prev⁻¹ (3, 3): where a pixel of the previous
    view lies in the current one when the camera only turned by ``cRp`` (previous camera
    frame → current camera frame). Exact for distant points, close for the ground seen
    from a height much larger than the step."""
    H = np.asarray(K_cur, float) @ np.asarray(cRp, float) @ np.linalg.inv(np.asarray(K_prev, float))
    return H / H[2, 2]


def track(prev: NDArray[np.uint8], cur: NDArray[np.uint8], pts: ArrayLike,
          cfg: FeatureConfig, predicted: ArrayLike | None = None,
          homography: ArrayLike | None = None) -> tuple[F32, NDArray[np.bool_]]:
    """Track ``pts`` (N, 2) from ``prev`` to ``cur``. ``predicted`` (N, 2): where the
    points are expected in ``cur`` (e.g. from the pose priors) — the search starts there,
    so motions far beyond the pyramid's reach are tracked. ``homography`` (3, 3): the
    camera's turn between the frames (:func:`rotation_homography`); ``prev`` is warped by
    it before tracking, so that Lucas–Kanade, which models a pure shift of each window,
    compares windows that look alike — a turned or tilted window gives shifted matches
    (pixels off with a 20° yaw step) and look-alike lock-ons. Returns new positions (N, 2)
    in ``cur`` and a (N,) mask of tracks that converged both ways within cfg.fb_max_px
    and stay inside the image."""
    p0 = np.asarray(pts, dtype=np.float32).reshape(-1, 1, 2)
    if p0.shape[0] == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, bool)
    if homography is not None:
        H = np.asarray(homography, dtype=np.float64)
        if H.shape != (3, 3) or not np.isfinite(H).all():
            raise ValueError(f"track: homography must be a finite (3, 3) matrix, got {H.shape}")
        h, w = cur.shape[:2]
        prev = cv2.warpPerspective(prev, H, (w, h), flags=cv2.INTER_LINEAR,
                                   borderMode=cv2.BORDER_REPLICATE)
        p0 = cv2.perspectiveTransform(p0.astype(np.float64), H).astype(np.float32)
    lk = dict(winSize=(cfg.lk_window_px, cfg.lk_window_px), maxLevel=cfg.lk_levels,
              criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
    guess = None if predicted is None else \
        np.asarray(predicted, dtype=np.float32).reshape(-1, 1, 2).copy()
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(
        prev, cur, p0, guess, flags=0 if guess is None else cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
    p0b, st2, _ = cv2.calcOpticalFlowPyrLK(cur, prev, p1, None, **lk)
    fb = np.linalg.norm((p0 - p0b).reshape(-1, 2), axis=1)
    p1 = p1.reshape(-1, 2)
    h, w = cur.shape[:2]
    ok = (st1.reshape(-1) == 1) & (st2.reshape(-1) == 1) & (fb <= cfg.fb_max_px) \
        & (p1[:, 0] >= 0) & (p1[:, 1] >= 0) & (p1[:, 0] <= w - 1) & (p1[:, 1] <= h - 1)
    return p1, ok


def match_pair(img_a: NDArray[np.uint8], img_b: NDArray[np.uint8], cfg: FeatureConfig,
               predicted_shift: ArrayLike | None = None) -> tuple[F32, F32]:
    """Wide-baseline correspondences between two images (SIFT, Lowe ratio test, mutual
    best, fundamental-matrix RANSAC) for steps too big to track. Returns matched pixels
    (K, 2) in a and (K, 2) in b. ``predicted_shift`` (2,): expected median image motion
    a → b (from the pose priors); matches farther than cfg.match_gate_px from it are
    dropped before RANSAC."""
    sift = cv2.SIFT_create(nfeatures=cfg.match_features)
    ka, da = sift.detectAndCompute(img_a, None)
    kb, db = sift.detectAndCompute(img_b, None)
    empty = (np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32))
    if da is None or db is None or len(ka) < 8 or len(kb) < 8:
        return empty
    bf = cv2.BFMatcher(cv2.NORM_L2)
    fwd = bf.knnMatch(da, db, k=2)
    back = {m.queryIdx: m.trainIdx for m in bf.match(db, da)}
    pa, pb = [], []
    for pair in fwd:
        if len(pair) < 2:
            continue
        m, n = pair
        if m.distance < cfg.match_ratio * n.distance and back.get(m.trainIdx) == m.queryIdx:
            pa.append(ka[m.queryIdx].pt)
            pb.append(kb[m.trainIdx].pt)
    if len(pa) < 8:
        return empty
    a, b = np.array(pa, np.float32), np.array(pb, np.float32)
    if predicted_shift is not None:
        near = np.linalg.norm((b - a) - np.asarray(predicted_shift, np.float32), axis=1) <= cfg.match_gate_px
        a, b = a[near], b[near]
        if len(a) < 8:
            return empty
    _, inl = cv2.findFundamentalMat(a, b, cv2.FM_RANSAC, 1.5, 0.999)
    if inl is None:
        return empty
    keep = inl.reshape(-1) > 0
    return a[keep], b[keep]
