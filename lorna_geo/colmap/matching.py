"""Features and verified matches of a photo set: OpenCV SIFT on each image (grey, working
size), ratio-test matching of the pairs the priors suggest (all pairs for small sets;
otherwise a sequential window plus the nearest priors), essential-matrix RANSAC with the
known intrinsics (keypoints undistorted through the camera's lens), and tracks by
union-find over the verified matches (a track that sees one image twice is dropped)."""

from __future__ import annotations

import logging
import time
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from lorna_geo.colmap.config import OursConfig
from lorna_geo.core.progress import ProgressFn
from lorna_geo.dataset.contract import Dataset
from lorna_geo.sfm.tracks import Tracks

log = logging.getLogger(__name__)
F64 = NDArray[np.float64]


def select_pairs(centres: F64, cfg: OursConfig) -> list[tuple[int, int]]:
    """Image pairs to match from the prior camera centres (N, 3)."""
    n = len(centres)
    if n <= cfg.exhaustive_max_images:
        return [(i, j) for i in range(n) for j in range(i + 1, n)]
    pairs = {(i, j) for i in range(n) for j in range(i + 1, min(n, i + 1 + cfg.sequential_overlap))}
    d = np.linalg.norm(centres[:, None] - centres[None], axis=2)
    for i in range(n):
        for j in np.argsort(d[i])[1: cfg.spatial_neighbors + 1]:
            pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)


def _workers() -> int:
    return max(1, min(4, cv2.getNumberOfCPUs()))


def _features(ds: Dataset, cfg: OursConfig) -> tuple[list[F64], list[NDArray[np.float32]]]:
    """SIFT keypoints (N_i, 2) px and descriptors per image; OpenCV releases the GIL, so
    images are processed in a small thread pool."""

    def one(i: int) -> tuple[F64, NDArray[np.float32]]:
        det = (cv2.ORB_create(nfeatures=cfg.max_features, fastThreshold=10)
               if cfg.detector == "orb" else cv2.SIFT_create(nfeatures=cfg.max_features))
        img = ds.load_image(i, grayscale=True)
        # never detect on fewer than detect_min_width_px columns: small images keep full size
        s = min(1.0, max(cfg.detect_scale, cfg.detect_min_width_px / img.shape[1]))
        if s != 1.0:
            # OpenCV's SIFT upsamples ×2 first (first octave −1); detecting on a half-size
            # image makes its finest octave the original resolution (VLFeat's default
            # first octave 0) at a quarter of the cost.
            img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        k, d = det.detectAndCompute(img, None)
        uv = (np.array([p.pt for p in k], float).reshape(-1, 2) + 0.5) / s - 0.5
        return uv, d if d is not None else np.zeros((0, 128), np.float32)

    with ThreadPoolExecutor(_workers()) as ex:
        out = list(ex.map(one, range(len(ds.frames))))
    return [o[0] for o in out], [o[1] for o in out]


_NONE = (np.zeros((0, 2), np.int64), None, None)


def _match_pair(d1: NDArray, d2: NDArray, k1: F64, k2: F64, K: F64, cfg: OursConfig,
                seed: int = 0) -> tuple[NDArray[np.int64], F64 | None, F64 | None]:
    """Verified matches (Q, 2) of keypoint indices (FLANN k-d tree or brute force, ratio test, essential
    matrix RANSAC), the relative rotation c2_R_c1 and unit translation t (x_c2 = R·x_c1 + t)
    of the essential matrix (None when they were not recovered)."""
    if len(d1) < 8 or len(d2) < 8:
        return _NONE
    # OpenCV's RNG (FLANN's random k-d tree, RANSAC) is per thread: seed it here so runs
    # are reproducible whatever thread a pair lands on.
    cv2.setRNGSeed(seed)
    if d1.dtype == np.uint8:
        knn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(d1, d2, k=2)
    elif cfg.flann_checks > 0:
        # approximate k-d tree search: ~7x faster than brute force at 3000 SIFT features
        # with a negligible loss of ratio-test matches
        knn = cv2.FlannBasedMatcher({"algorithm": 1, "trees": cfg.flann_trees},
                                    {"checks": cfg.flann_checks}).knnMatch(d1, d2, k=2)
    else:
        knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d1, d2, k=2)
    m = np.array([(a.queryIdx, a.trainIdx) for a, b in (p for p in knn if len(p) == 2)
                  if a.distance < cfg.ratio * b.distance], np.int64).reshape(-1, 2)
    if len(m) < max(cfg.min_inliers, 8):
        return _NONE
    # one-to-one: keep the first query for each train index
    _, first = np.unique(m[:, 1], return_index=True)
    m = m[np.sort(first)]
    p1, p2 = k1[m[:, 0]], k2[m[:, 1]]
    R = t = None
    if cfg.usac_screen and not _usac_verifies(p1, p2, K, cfg):
        return _NONE
    try:
        E, mask = cv2.findEssentialMat(p1, p2, K, method=cv2.RANSAC, prob=0.999,
                                       threshold=cfg.ransac_px)
        if E is not None and E.shape == (3, 3) and mask is not None:
            _, R, t, _ = cv2.recoverPose(E, p1, p2, K, mask=mask.copy())
            t = t.ravel()
    except cv2.error:
        # OpenCV's 5-point solver asserts on some degenerate samples; fall back to F.
        E, mask = cv2.findFundamentalMat(p1, p2, cv2.FM_RANSAC, cfg.ransac_px, 0.999)
    if E is None or mask is None:
        return _NONE
    m = m[mask.ravel().astype(bool)]
    return (m, R, t) if len(m) >= cfg.min_inliers else _NONE


def _usac_verifies(p1: F64, p2: F64, K: F64, cfg: OursConfig) -> bool:
    """Whether OpenCV's USAC essential matrix of the matched points has ``min_inliers``
    inliers: a cheap screen before the RANSAC that verifies the pair. USAC (SPRT, local
    optimisation) stops as soon as a model is certain; RANSAC runs all its 1000
    five-point samples on every pair below ~37 % inliers, the failing ones included
    (odm_data_lewis, all pairs: 72 ms a pair against 7; the 39 failing pairs took 60 %
    of RANSAC's time). RANSAC stays the verifier and USAC keeps its own random state, so
    a pair that passes gets exactly the inliers it had without the screen. Those that
    RANSAC verified and USAC does not are at the level of unrelated pairs (lewis: 2 of
    97, 15 inliers each, where the 39 failing pairs' best models reach 9-13)."""
    try:
        E, mask = cv2.findEssentialMat(p1, p2, K, method=cv2.USAC_DEFAULT, prob=0.999,
                                       threshold=cfg.ransac_px)
    except cv2.error:
        return True  # a degenerate sample in its solver: leave the pair to RANSAC
    return E is not None and mask is not None and int(mask.sum()) >= cfg.min_inliers


def build_tracks(kps: list[F64], matches: dict[tuple[int, int], NDArray[np.int64]]) -> Tracks:
    """Union-find (connected components) over (image, keypoint) nodes; components that
    contain two keypoints of one image are inconsistent and dropped."""
    offs = np.cumsum([0] + [len(k) for k in kps])
    rows, cols = [], []
    for (i, j), m in matches.items():
        rows.append(offs[i] + m[:, 0])
        cols.append(offs[j] + m[:, 1])
    if not rows:
        return Tracks.empty()
    r, c = np.concatenate(rows), np.concatenate(cols)
    N = int(offs[-1])
    g = coo_matrix((np.ones(len(r)), (r, c)), shape=(N, N))
    _, lab = connected_components(g, directed=False)
    used = np.zeros(N, bool)
    used[r] = True
    used[c] = True
    nodes = np.flatnonzero(used)
    img = np.searchsorted(offs, nodes, side="right") - 1
    comp = lab[nodes]
    # drop components with a repeated image
    key = comp.astype(np.int64) * len(kps) + img
    uk, cnt = np.unique(key, return_counts=True)
    bad_comp = np.unique(uk[cnt > 1] // len(kps))
    keep = ~np.isin(comp, bad_comp)
    nodes, img, comp = nodes[keep], img[keep], comp[keep]
    _, track = np.unique(comp, return_inverse=True)
    uv = np.concatenate(kps)[nodes]
    return Tracks(img.astype(np.int64), track.astype(np.int64), uv)


def refine_tracks_lk(images: list[NDArray[np.uint8]], tracks: Tracks, window_px: int = 15,
                     max_shift_px: float = 1.5, fb_max_px: float = 0.2) -> tuple[Tracks, int]:
    """Sub-pixel refinement of every observation against its track's first observation by
    pyramidal Lucas–Kanade on the full-size grey images (one level, started at the matched
    position; forward–backward checked). Observations that move more than
    ``max_shift_px`` or fail the check keep their detected position. Returns the refined
    tracks and the number of observations moved."""
    if not len(tracks):
        return tracks, 0
    uv = tracks.uv.copy()
    order = np.lexsort((tracks.frame_idx, tracks.track_idx))
    t_sorted = tracks.track_idx[order]
    first = np.r_[True, t_sorted[1:] != t_sorted[:-1]]
    ref_row = np.empty(len(tracks), np.int64)
    ref_row[order] = order[np.maximum.accumulate(np.where(first, np.arange(len(order)), 0))]
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.01)
    win = (window_px, window_px)
    moved = 0
    rows = np.flatnonzero(ref_row != np.arange(len(tracks)))
    ref_f = tracks.frame_idx[ref_row[rows]]
    tgt_f = tracks.frame_idx[rows]
    for a, b in {(int(x), int(y)) for x, y in zip(ref_f, tgt_f, strict=True)}:
        sel = rows[(ref_f == a) & (tgt_f == b)]
        p0 = tracks.uv[ref_row[sel]].astype(np.float32).reshape(-1, 1, 2)
        p1 = tracks.uv[sel].astype(np.float32).reshape(-1, 1, 2)
        q1, st, _ = cv2.calcOpticalFlowPyrLK(images[a], images[b], p0, p1.copy(), winSize=win,
                                             maxLevel=0, criteria=crit,
                                             flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        q0, st2, _ = cv2.calcOpticalFlowPyrLK(images[b], images[a], q1, p0.copy(), winSize=win,
                                              maxLevel=0, criteria=crit,
                                              flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        q1, q0 = q1.reshape(-1, 2), q0.reshape(-1, 2)
        ok = (st.ravel() == 1) & (st2.ravel() == 1)
        ok &= np.linalg.norm(q1 - p1.reshape(-1, 2), axis=1) <= max_shift_px
        ok &= np.linalg.norm(q0 - p0.reshape(-1, 2), axis=1) <= fb_max_px
        uv[sel[ok]] = q1[ok]
        moved += int(ok.sum())
    return Tracks(tracks.frame_idx, tracks.track_idx, uv), moved


class PairMatcher:
    """Features of every image of ``ds`` (:func:`_features`), then verified matches of
    any pairs asked for (:meth:`match`, accumulated in ``matches``/``rel``)."""

    def __init__(self, ds: Dataset, cfg: OursConfig) -> None:
        self.cfg, self.n, self.K = cfg, len(ds.frames), ds.camera.K
        self.kps, self.descs = _features(ds, cfg)
        cam = ds.camera
        self.kps_u = [cam.undistort_pixels(k) if cam.has_distortion and len(k) else k
                      for k in self.kps]
        self.tried: set[tuple[int, int]] = set()
        self.matches: dict[tuple[int, int], NDArray[np.int64]] = {}
        self.rel: dict[tuple[int, int], tuple[F64, int, F64]] = {}

    def match(self, pairs: list[tuple[int, int]]) -> int:
        """Verify the ``pairs`` (i < j) not tried yet; returns how many verified."""
        pairs = [p for p in pairs if p not in self.tried]
        self.tried.update(pairs)
        cfg, n = self.cfg, self.n
        with ThreadPoolExecutor(_workers()) as ex:
            found = list(ex.map(lambda p: _match_pair(
                self.descs[p[0]], self.descs[p[1]], self.kps_u[p[0]], self.kps_u[p[1]],
                self.K, cfg, cfg.seed * 1_000_003 + p[0] * n + p[1]), pairs))
        k = 0
        for p, (m, R, t) in zip(pairs, found, strict=True):
            if len(m):
                self.matches[p] = m
                k += 1
                if R is not None:
                    self.rel[p] = (R, len(m), t)
        return k


def _matcher(ds: Dataset, cfg: OursConfig, stages: dict[str, float] | None,
             progress: ProgressFn) -> PairMatcher:
    stages = {} if stages is None else stages
    ts = time.perf_counter()
    pm = PairMatcher(ds, cfg)
    stages["features"] = time.perf_counter() - ts
    ts = time.perf_counter()
    pairs = select_pairs(np.array([f.wTc[:3, 3] for f in ds.frames]), cfg)
    progress(1, 4, f"ours: matching {len(pairs)} pairs")
    pm.match(pairs)
    stages["matching"] = time.perf_counter() - ts
    log.info("matching: %d pairs verified of %d", len(pm.matches), len(pairs))
    return pm
