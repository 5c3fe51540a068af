"""What the keyframe SfM (:mod:`lorna_geo.sfm.pipeline`) keeps and hands back: a keyframe
of the buffer, a planned dense pair, the result of one frame and of the run's global pass,
and the run's counts. Plain records: the SfM's logic lives in the pipeline, the
bundle-adjustment inputs in :mod:`lorna_geo.sfm.priors`, the global pass in
:mod:`lorna_geo.sfm.global_pass`."""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from lorna_geo.core.pointcloud import PointCloud
from lorna_geo.sfm.ba import BAResult, PosePrior
from lorna_geo.sfm.dense import DenseResult

F64 = NDArray[np.float64]


@dataclass(eq=False)
class FrameResult:
    """What :meth:`KeyframeSfM.add_frame` did with one frame.

    cloud: world cloud of the dense pair made at this frame, or None (``reason`` says why).
    wTc: refined pose (the prior when the frame was skipped); pose_cov: its (6, 6) marginal
    covariance (GTSAM order) or None. pair_index: frame index of the keyframe paired with.
    seconds: wall time per step ("track", "ba", "dense", "total").
    """

    index: int
    timestamp: float
    wTc_prior: F64
    wTc: F64
    cloud: PointCloud | None = None
    reason: str = ""
    skipped: bool = False
    is_keyframe: bool = False
    pose_cov: F64 | None = None
    n_tracked: int = 0
    pair_index: int | None = None
    baseline_ratio: float = float("nan")
    ba: BAResult | None = None
    dense: DenseResult | None = None
    seconds: dict[str, float] = field(default_factory=dict)


@dataclass(eq=False)
class Keyframe:
    """A keyframe of the buffer: its image, input prior, latest refined pose and the
    tracks it observes (ids, pixels)."""

    index: int
    timestamp: float
    image: NDArray[np.uint8]
    prior: F64
    wTc: F64
    ids: NDArray[np.int64]
    uv: NDArray[np.float32]
    # prior "drift": the estimate and marginal covariance this keyframe had when the
    # keyframe before it left the buffer; replaces its input prior as the window's oldest
    anchor: PosePrior | None = None
    # range-finder return at this keyframe: (track id of the laser spot, range m, 1-σ m)
    laser: tuple[int, float, float] | None = None


@dataclass(frozen=True)
class PairPlan:
    """A dense pair chosen while tracking: keyframe ``index`` with keyframe ``pair_index``,
    expected depth range (m)."""

    index: int
    pair_index: int
    timestamp: float
    depth_range_m: tuple[float, float]


@dataclass(eq=False)
class GlobalResult:
    """:meth:`KeyframeSfM.finalize`: a bundle adjustment over every keyframe of the run.

    wTc: refined pose per keyframe index; clouds: (keyframe index, DenseResult) of the
    pairs made with these poses; ba: the solve (None with fewer than two keyframes)."""

    wTc: dict[int, F64]
    ba: BAResult | None
    clouds: list[tuple[int, DenseResult]] = field(default_factory=list)
    reasons: list[str] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)


@dataclass
class SfmStats:
    """Counts over a run of :class:`KeyframeSfM`."""

    n_frames: int = 0
    n_skipped: int = 0
    n_keyframes: int = 0
    n_clouds: int = 0
    n_points: int = 0
    n_restarts: int = 0
    n_ranges: int = 0  # range factors in the last global BA (finalize)
    n_laser_keyframes: int = 0  # keyframes that started a laser-spot track
    reasons: collections.Counter = field(default_factory=collections.Counter)
    seconds: dict[str, float] = field(default_factory=lambda: collections.defaultdict(float))
