"""Sim(3) alignment of one reconstruction onto another (or onto ground truth).

Robust over hypotheses, as GTSfM's ``align_poses_sim3_robust``: LO-RANSAC on the camera
centres (pycolmap ``estimate_sim3d_robust``), then Umeyama (``estimate_sim3d``) on the
inliers. With fewer than three common cameras (or degenerate, collinear centres) each
single pose gives a hypothesis (rotation from that pose, scale from the centre spread)
and the one with most inliers wins. Coplanar centres (a nadir survey at one altitude) do
not fix the tilt of the alignment; there the camera orientations join the final fit.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from lorna_geo.colmap.model import SfmRun
from lorna_geo.core.extras import lazy

# imported at first use: pycolmap is the optional extra 'colmap' (no aarch64 Linux wheel)
pycolmap = lazy("pycolmap", "the Sim(3) alignment (pycolmap)", "colmap")

log = logging.getLogger(__name__)
F64 = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Sim3:
    """x_ref = s·R·x_src + t."""

    s: float
    R: F64
    t: F64
    n_inliers: int = 0
    n_common: int = 0

    def apply(self, run: SfmRun) -> SfmRun:
        return run.transformed(self.s, self.R, self.t)

    def to_dict(self) -> dict[str, object]:
        return {"scale": self.s, "rotation": self.R.tolist(), "translation": self.t.tolist(),
                "n_inliers": self.n_inliers, "n_common_cameras": self.n_common}


def _umeyama(src: F64, tgt: F64) -> tuple[float, F64, F64] | None:
    sim = pycolmap.estimate_sim3d(src, tgt)
    if sim is None:
        return None
    M = np.asarray(sim.matrix())
    s = float(np.cbrt(np.linalg.det(M[:3, :3])))
    return s, M[:3, :3] / s, M[:3, 3].copy()


def align_sim3(src: dict[str, F64], ref: dict[str, F64], max_error_ratio: float = 0.1,
               seed: int = 0, planar_ratio: float = 0.02) -> Sim3 | None:
    """Sim(3) mapping ``src`` poses (name → wTc) onto ``ref`` poses over their common
    names. ``max_error_ratio``: inlier threshold as a share of the reference centres' RMS
    spread. ``planar_ratio``: inlier centres whose smallest/largest singular value is
    below it count as coplanar and the camera orientations join the final fit
    (:func:`_pose_refine`). None when fewer than two cameras are common."""
    names = [n for n in src if n in ref]
    if len(names) < 2:
        return None
    A = np.array([src[n][:3, 3] for n in names])
    B = np.array([ref[n][:3, 3] for n in names])
    spread = float(np.sqrt(np.mean(np.sum((B - B.mean(0)) ** 2, axis=1)))) or 1.0
    thr = max_error_ratio * spread
    best: tuple[float, F64, F64] | None = None
    ninl = 0
    if len(names) >= 3:
        opts = pycolmap.RANSACOptions()
        opts.max_error = thr
        opts.random_seed = seed
        sim = pycolmap.estimate_sim3d_robust(A, B, opts)
        if sim is not None:
            M = np.asarray(sim["tgt_from_src"].matrix()) if isinstance(sim, dict) else \
                np.asarray(sim.matrix())
            s = float(np.cbrt(np.linalg.det(M[:3, :3])))
            cand = (s, M[:3, :3] / s, M[:3, 3].copy())
            res = np.linalg.norm(cand[0] * A @ cand[1].T + cand[2] - B, axis=1)
            inl = res <= thr
            if inl.sum() >= 3:
                ref_fit = _umeyama(A[inl], B[inl])
                cand = ref_fit or cand
            best, ninl = cand, int(inl.sum())
    # Pose hypotheses: each camera's rotation, scale from the spreads, best by inliers
    # (then Umeyama on its inliers when there are three or more).
    sA = float(np.sqrt(np.mean(np.sum((A - A.mean(0)) ** 2, axis=1))))
    if sA > 0:
        for n in names:
            R = ref[n][:3, :3] @ src[n][:3, :3].T
            s = spread / sA
            t = B.mean(0) - s * R @ A.mean(0)
            inl = np.linalg.norm(s * A @ R.T + t - B, axis=1) <= thr
            k = int(inl.sum())
            if best is None or k > ninl:
                fit = _umeyama(A[inl], B[inl]) if k >= 3 else None
                best, ninl = fit or (s, R, t), k
    if best is None:
        return None
    best = _pose_refine(best, src, ref, names, A, B, thr, planar_ratio)
    return Sim3(best[0], best[1], best[2], ninl, len(names))


def align_sim3_poses(src: dict[str, F64], ref: dict[str, F64]) -> Sim3 | None:
    """GTSfM's ``align_poses_sim3``: gtsam's ``Similarity3.Align`` over the common pose
    pairs — the rotation the mean of ref_R_i · src_R_iᵀ over the cameras, then scale and
    translation from the centres. A second view of the same comparison: the centre fit of
    :func:`align_sim3` takes its rotation from the centres' layout, which a kite's or a
    single line's few metres of spread leave loose (odm_data_lewis: ours 2.18° from COLMAP
    after the centre fit, 0.47° after this one). None with fewer than two common poses."""
    import gtsam

    names = [n for n in src if n in ref]
    if len(names) < 2:
        return None
    pairs = gtsam.Pose3Pairs([(gtsam.Pose3(np.asarray(ref[n], float)),
                               gtsam.Pose3(np.asarray(src[n], float))) for n in names])
    S = gtsam.Similarity3.Align(pairs)
    s = float(S.scale())
    # gtsam's transformFrom(p) = s·(R·p + t): our t is s·t
    return Sim3(s, np.asarray(S.rotation().matrix()),
                s * np.asarray(S.translation(), float).reshape(3), len(names), len(names))


def _pose_refine(fit: tuple[float, F64, F64], src: dict[str, F64], ref: dict[str, F64],
                 names: list[str], A: F64, B: F64, thr: float,
                 planar_ratio: float) -> tuple[float, F64, F64]:
    """When the inlier centres are (nearly) coplanar or collinear — a nadir survey at one
    altitude — a Sim(3) fitted on centres leaves the rotation about the in-plane axes set
    by centre noise (0.2 m over 85 m ≈ 0.3°). Then refit with the camera orientations too:
    Umeyama on each inlier centre plus virtual points one spread along each camera axis
    (ref at s× that length, so the scale of ``fit`` is kept). ``A``/``B``: the centres of
    ``names`` in ``src``/``ref``."""
    s, R, t = fit
    inl = np.linalg.norm(s * A @ R.T + t - B, axis=1) <= thr
    if inl.sum() < 2:
        return fit
    sv = np.linalg.svd(B[inl] - B[inl].mean(0), compute_uv=False)
    if sv[0] <= 0 or (len(sv) == 3 and sv[2] / sv[0] >= planar_ratio):
        return fit
    L = float(np.sqrt(np.mean(np.sum((A[inl] - A[inl].mean(0)) ** 2, axis=1)))) or 1.0
    P, Q = [], []
    for n, a, b in zip(np.array(names)[inl], A[inl], B[inl], strict=True):
        P.append(a)
        Q.append(b)
        for k in range(3):
            P.append(a + L * src[n][:3, k])
            Q.append(b + s * L * ref[n][:3, k])
    out = _umeyama(np.array(P), np.array(Q))
    return out or fit
