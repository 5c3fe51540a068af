"""What a keyframe bundle adjustment is told beyond its tracks (DESIGN §5): the pose
priors of the frames (prior_model "absolute" or "drift"), the motion priors between
consecutive frames of a drifting walk, the anchor a keyframe inherits when the one before
it leaves the buffer, and the range finder's observations of the laser spots."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from lorna_geo.sfm.ba import BAResult, MotionPrior, PosePrior, RangeObservation
from lorna_geo.sfm.config import KeyframeConfig
from lorna_geo.sfm.records import Keyframe

F64 = NDArray[np.float64]

# prior_model "drift": variances (m², rad²) of the position and yaw of frames whose
# absolute pose only the motion priors tie down — no information, numerically safe
_FREE_POS_VAR = 1.0e4
_FREE_ROT_VAR = 1.0e2


class WindowPriors:
    """The prior model of ``keyframes`` (KeyframeConfig): priors, motion priors, anchors."""

    def __init__(self, kc: KeyframeConfig) -> None:
        self.kc = kc
        t, y = np.radians(kc.prior_sigma_tilt_deg), np.radians(kc.prior_sigma_yaw_deg)
        self._rot_cov_world = np.diag([t * t, t * t, y * y])
        self._sig_pos = np.full(3, kc.prior_sigma_pos_m)
        # prior_model "drift": covariance (rad², world axes) of the walk's rotation per frame
        t, y = np.radians(kc.drift_sigma_tilt_deg), np.radians(kc.drift_sigma_yaw_deg)
        self._drift_rot_step = np.diag([t * t, t * t, y * y])

    def prior(self, T: F64, index: int, first: bool) -> PosePrior:
        """The input prior of frame ``index`` (its position in the sequence).

        prior_model "absolute": the configured sigmas. "drift": the priors are a random
        walk, so given the motion priors between consecutive frames only the first frame
        of a graph (``first``) carries absolute position and yaw, with the initial sigmas
        grown by the walk, σ_k² = σ_0² + k·σ_step²; every other frame keeps only its
        tilt (gravity: absolute in every frame) — further absolute priors would count the
        same walk twice and make the solve overconfident."""
        # rotation covariance given about world axes (tilt, tilt, yaw), moved to the body
        # frame of GTSAM's Pose3 tangent: ω_world = R·ω_body
        kc = self.kc
        rot, sp2 = self._rot_cov_world.copy(), self._sig_pos**2
        if kc.prior_model == "drift":
            if first:
                rot = rot + index * self._drift_rot_step
                sp2 = sp2 + index * kc.drift_sigma_pos_m**2
            else:
                rot[2, 2] = _FREE_ROT_VAR
                sp2 = np.full(3, _FREE_POS_VAR)
        R = T[:3, :3]
        cov = np.zeros((6, 6))
        cov[:3, :3] = R.T @ rot @ R
        cov[3:, 3:] = np.diag(sp2)
        sr = np.sqrt(np.clip(np.diag(cov[:3, :3]), 1e-12, None))
        return PosePrior(T, sr, np.sqrt(sp2), cov=cov)

    def window_prior(self, k: Keyframe, first: bool) -> PosePrior:
        """A buffered keyframe's prior: its anchor when it is the window's oldest, else
        its input prior."""
        if first and k.anchor is not None:
            return k.anchor
        return self.prior(k.prior, k.index, first)

    def anchor_next(self, ba: BAResult, kfs: list[Keyframe], buffer_full: bool) -> None:
        """Before the oldest keyframe leaves a full buffer (prior_model "drift"), the next
        one keeps its refined pose and marginal covariance as its prior: the information
        of the keyframes that leave (heading, position) stays in the window, as a
        fixed-lag smoother's marginalisation would keep it (cross-correlations dropped)."""
        if self.kc.prior_model != "drift" or len(kfs) < 2 or not buffer_full:
            return
        C = ba.marginal(1)
        if not np.isfinite(C).all() or np.linalg.eigvalsh(0.5 * (C + C.T)).min() <= 0:
            return
        d = np.sqrt(np.diag(C))
        kfs[1].anchor = PosePrior(ba.wTc[1], d[:3], d[3:], cov=C)

    def motion(self, frames: list[tuple[int, F64]]) -> list[MotionPrior] | None:
        """Motion priors between consecutive entries of ``frames`` ((frame index, prior
        wTc) in graph order) when keyframes.prior_model is "drift"; else None."""
        kc = self.kc
        if kc.prior_model != "drift":
            return None
        step = self._drift_rot_step
        out = []
        for a in range(len(frames) - 1):
            (ia, Ta), (ib, Tb) = frames[a], frames[a + 1]
            n = max(1, abs(ib - ia))
            out.append(MotionPrior(a, a + 1, Ta, Tb, kc.drift_sigma_pos_m * np.sqrt(n), step * n))
        return out


def range_observations(kfs: list[Keyframe], kept_ids: NDArray[np.int64]
                       ) -> list[RangeObservation]:
    """Range observations of the keyframes ``kfs`` (graph order) whose laser track is
    among ``kept_ids`` (sorted: the graph's track ids)."""
    out = []
    for i, k in enumerate(kfs):
        if k.laser is None:
            continue
        j = int(np.searchsorted(kept_ids, k.laser[0]))
        if j < kept_ids.size and kept_ids[j] == k.laser[0]:
            out.append(RangeObservation(i, j, k.laser[1], k.laser[2]))
    return out
