"""Configuration of the sfm stage (composed into LornaConfig)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal


@dataclass(frozen=True)
class BAConfig:
    """Bundle adjustment (GTSAM factor graph, Levenberg–Marquardt).

    pixel_sigma_px: 1-σ of a feature measurement (px). huber_k_px: Huber threshold in
    pixels (converted to whitened units inside). min_track_length: observations a track
    needs to enter the graph. min_triangulation_angle_deg: smallest ray angle of a track
    for it to be triangulated. max_reproj_px: after the solve, a point whose RMS
    reprojection error exceeds this is marked invalid. compute_covariance: marginal pose
    covariances (gtsam.Marginals) — turn off for speed when they are not needed.
    range_huber_k: Huber threshold of a range-finder factor, in units of its σ.
    """

    pixel_sigma_px: float = 1.0
    huber_k_px: float = 2.0
    max_iterations: int = 50
    relative_error_tol: float = 1e-5
    absolute_error_tol: float = 1e-5
    min_track_length: int = 2
    min_triangulation_angle_deg: float = 0.5
    max_reproj_px: float = 4.0
    compute_covariance: bool = True
    range_huber_k: float = 3.0

    def __post_init__(self) -> None:
        if not self.range_huber_k > 0:
            raise ValueError(f"ba.range_huber_k must be > 0, got {self.range_huber_k}")
        if not self.pixel_sigma_px > 0:
            raise ValueError(f"ba.pixel_sigma_px must be > 0, got {self.pixel_sigma_px}")
        if not self.huber_k_px > 0:
            raise ValueError(f"ba.huber_k_px must be > 0, got {self.huber_k_px}")
        if self.min_track_length < 2:
            raise ValueError(f"ba.min_track_length must be >= 2, got {self.min_track_length}")
        if self.max_iterations < 1:
            raise ValueError(f"ba.max_iterations must be >= 1, got {self.max_iterations}")


@dataclass(frozen=True)
class LensPrior:
    """Self-calibration of the camera all frames share: f, k1 and k2 free in the solve.

    sigma_f_rel: 1-σ of the focal length as a share of the camera's own (EXIF's nominal
    focal length is good to a few per cent). sigma_k1, sigma_k2: 1-σ of the radial terms
    around the camera's own (0 for a camera without a known lens). The aspect fy/fx and
    the principal point are held: over a survey they are barely observable and trade
    against the poses.
    """

    sigma_f_rel: float = 0.1
    sigma_k1: float = 0.2
    sigma_k2: float = 0.2

    def __post_init__(self) -> None:
        for k in ("sigma_f_rel", "sigma_k1", "sigma_k2"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"LensPrior.{k} must be a positive number, got {v}")


@dataclass(frozen=True)
class FeatureConfig:
    """OpenCV features tracked across the keyframe buffer.

    Corners (cv2.goodFeaturesToTrack) tracked by pyramidal Lucas–Kanade from each
    keyframe, with a forward–backward check (px). When too few survive a step (photos,
    dropped frames), match_fallback matches SIFT features of the latest keyframe and the
    new frame instead (ratio test, mutual best, within match_gate_px of the motion the
    priors predict, fundamental-matrix RANSAC).
    """

    max_features: int = 800
    quality_level: float = 0.005
    min_distance_px: float = 8.0
    block_size: int = 7
    lk_window_px: int = 21
    lk_levels: int = 3
    fb_max_px: float = 1.0
    min_features: int = 40
    match_fallback: bool = True
    match_features: int = 3000
    match_ratio: float = 0.8
    match_gate_px: float = 150.0


@dataclass(frozen=True)
class DenseConfig:
    """Rectification + cv2.StereoSGBM and the depth → cloud conversion.

    sigma_d_px: disparity error σ_d of eq. 5.3 (px). num_disparities is rounded up to a
    multiple of 16. uniqueness/speckle/disp12 are the OpenCV parameters of the same name
    (disp12_max_diff is the left-right check in px). SGBM's smoothness penalties are
    P1 = p1_per_area·block², P2 = p2_per_area·block²; far below OpenCV's customary 8/32, with
    a 3×3 block: slanted ground does not lock to whole pixels (sub-pixel errors halve) and
    rocks a few pixels wide keep ~65 % of their height instead of ~35 % (5×5, 8/32).
    min_disparity_px rejects far, poorly
    resolved depths. downscale: process images scaled by this factor (1 = full size).
    max_points: keep at most this many points per pair (evenly spaced; 0 = all).
    sigma_model: the cloud's per-point sigma — "disparity" = eq. 5.3 (DESIGN §5);
    "disparity+pose" adds the BA uncertainty of the pair's relative pose, which is the
    same for every point of the pair (see DenseResult.sigma_z).
    band_prepass_margin_px: when > 0 and the SGBM search band of a pair is wider than
    4 × this, SGBM first runs on the rectified pair at half size (3 × 3 block) and the
    full-size search band shrinks to the disparities it found (0.05–99.95 percentiles)
    widened by this margin (full-size px) each side: the band from the sparse depths is
    ±20–25 % of the depth, the ground in view spans far less, and SGBM's cost grows with
    the band (at ×2 images most of a pair's time). 0 = off.
    """

    sigma_d_px: float = 0.25
    num_disparities: int = 128
    block_size: int = 3
    uniqueness_ratio: int = 10
    speckle_window: int = 100
    speckle_range: int = 2
    disp12_max_diff: int = 1
    pre_filter_cap: int = 31
    p1_per_area: float = 0.5
    p2_per_area: float = 2.0
    min_disparity_px: float = 2.0
    downscale: float = 1.0
    max_points: int = 0
    sigma_model: Literal["disparity", "disparity+pose"] = "disparity"
    band_prepass_margin_px: float = 0.0

    def __post_init__(self) -> None:
        if not 0 <= self.band_prepass_margin_px < float("inf"):
            raise ValueError("sfm.dense.band_prepass_margin_px must be a finite value >= 0, "
                             f"got {self.band_prepass_margin_px}")


@dataclass(frozen=True)
class KeyframeConfig:
    """Keyframe buffer and pair selection.

    buffer_size: keyframes kept (N of DESIGN §5). A frame becomes a keyframe when its
    baseline/depth to the latest keyframe reaches keyframe_ratio, or the share of that
    keyframe's features still tracked drops below min_retention, or the image overlap
    below min_overlap. A dense pair needs baseline/depth in [min_baseline_ratio,
    max_baseline_ratio], overlap ≥ pair_min_overlap and a share ≥ pair_min_retention of
    the keyframe's features still tracked; among those the ratio closest to
    pair_target_ratio wins. max_ba_tracks: tracks per sliding-window solve (the longest).
    ground_z_guess_m: world height of the ground assumed to predict where features move
    before any structure is known (big steps between frames, e.g. photos).
    prior_sigma_*: 1-σ of the input pose priors (the dataset
    carries no covariance): position (isotropic), tilt (roll/pitch about the world's
    horizontal axes — a gravity-aligned IMU knows these well) and yaw (about world up).
    prior_model: "absolute" = one independent prior per pose (the sigmas above);
    "drift" = the priors come from a drifting estimator (dead reckoning, a random walk), so
    besides those absolute priors the graph holds the priors' motion between consecutive
    frames (MotionPrior: world displacement and relative rotation) with the walk's
    increment covariance: per frame step drift_sigma_pos_m (per world axis),
    drift_sigma_tilt_deg and drift_sigma_yaw_deg, times √(frame steps); the absolute
    priors then grow from prior_sigma_* (the initial error) as σ_k² = σ_0² + k·σ_step² for
    frame k, and a keyframe that becomes the oldest of a full buffer keeps its refined pose
    and marginal covariance as its prior (what the keyframes leaving knew). Independent
    absolute priors on such input wrongly treat the drift as independent per frame and
    leave the scale between keyframes to the (scale-free) images.
    use_rangefinder: a keyframe with a range-finder return (boresighted: range along the
    optical axis) starts a track at its principal point — the laser spot — whose range
    from that keyframe enters the bundle adjustment: the metric scale the images lack.
    """

    buffer_size: int = 6
    keyframe_ratio: float = 0.1
    min_retention: float = 0.5
    min_overlap: float = 0.6
    pair_min_overlap: float = 0.5
    pair_min_retention: float = 0.03
    min_baseline_ratio: float = 0.03
    max_baseline_ratio: float = 0.5
    pair_target_ratio: float = 0.25
    max_ba_tracks: int = 400
    ground_z_guess_m: float = 0.0
    prior_sigma_pos_m: float = 0.5
    prior_sigma_tilt_deg: float = 0.3
    prior_sigma_yaw_deg: float = 1.0
    prior_model: Literal["absolute", "drift"] = "absolute"
    drift_sigma_pos_m: float = 0.02
    drift_sigma_tilt_deg: float = 0.01
    drift_sigma_yaw_deg: float = 0.05
    use_rangefinder: bool = True

    def __post_init__(self) -> None:
        for k in ("drift_sigma_pos_m", "drift_sigma_tilt_deg", "drift_sigma_yaw_deg"):
            if not getattr(self, k) > 0:
                raise ValueError(f"keyframes.{k} must be > 0, got {getattr(self, k)}")
        if self.buffer_size < 1:
            raise ValueError(f"keyframes.buffer_size must be >= 1, got {self.buffer_size}")
        if not 0 < self.min_baseline_ratio < self.max_baseline_ratio:
            raise ValueError("keyframes: need 0 < min_baseline_ratio < max_baseline_ratio")


@dataclass(frozen=True)
class StereoRigConfig:
    """Fixed stereo rig node. max_depth_error_m: Δz_max of eq. 5.4 (0.3 m puts the thesis
    rig, b = 0.10 m, f = 256 px, Δd = 0.25 px, at z_max ≈ 5.5 m: its verification altitude)."""

    max_depth_error_m: float = 0.3


@dataclass(frozen=True)
class MultiViewConfig:
    """Multi-view check of candidate landing sites (after detection, before reporting).

    enabled: run the check in ``reconstruct`` (monocular flights; see
        :mod:`lorna_geo.sfm.multiview`).
    cell_gsd: height-field cell as a share of the ground pixel (altitude / f).
    window_cells: side of the box the per-cell cost is averaged over (odd, ≥ 1).
    min_offset_m / max_offset_m: the height sweep, relative to the fused map's surface.
    step_px: sweep step as the parallax it causes in the widest view (px).
    min_views: fewest views that must see the whole patch for the check to decide.
    keep_undecided: keep a site fewer than ``min_views`` views see, as the map found it
        (else, the default, it is dropped: every reported site passed the check); counted
        either way.
    max_views: the views used, spread evenly over those that see the patch.
    margin_m: ground added around the lander's envelope (the plane fit reads only the
        envelope; the margin keeps the box average at its edge inside the patch).
    min_contrast: a cell's least cost must be below this share of its mean cost over the
        sweep, else the cell keeps the base height.
    median_cells: side of the median filter over the heights (1 = none; 3 or 5).
    align_iterations: rounds of registering each view's footprint to the mean of all
        (phase correlation on the base surface) before the sweep; 0 = trust the poses.
    retention: share of a rock's height the height field keeps (10th percentile over the
        calibration rocks); the site limit is max_roughness_m × retention. Measured on
        the calibration flights (jezero 30 m, seeds 7 and 8: 0.32 and 0.36, 0.34 pooled
        over 1004 rocks 0.08–0.15 m tall, 3.5 px wide; the fused map keeps 0.29 of them):
        ``tools/bench_sfm.py --accept DIR --seeds 7 8 --altitudes 30`` then
        ``tools/bench_sfm.py --mv-retention DIR --seeds 7 8``.
    """

    enabled: bool = False
    cell_gsd: float = 0.5
    window_cells: int = 3
    min_offset_m: float = -0.15
    max_offset_m: float = 0.30
    step_px: float = 0.05
    min_views: int = 5
    keep_undecided: bool = False
    max_views: int = 24
    margin_m: float = 0.3
    min_contrast: float = 0.8
    retention: float = 0.34
    align_iterations: int = 2
    median_cells: int = 5

    def __post_init__(self) -> None:
        if not self.cell_gsd > 0:
            raise ValueError(f"multiview.cell_gsd must be > 0, got {self.cell_gsd}")
        if self.window_cells < 1 or self.window_cells % 2 == 0:
            raise ValueError(f"multiview.window_cells must be odd and >= 1, got {self.window_cells}")
        if not self.min_offset_m < 0 < self.max_offset_m:
            raise ValueError("multiview: need min_offset_m < 0 < max_offset_m, got "
                             f"{self.min_offset_m}, {self.max_offset_m}")
        if not self.step_px > 0:
            raise ValueError(f"multiview.step_px must be > 0, got {self.step_px}")
        if self.min_views < 2 or self.max_views < self.min_views:
            raise ValueError("multiview: need 2 <= min_views <= max_views, got "
                             f"{self.min_views}, {self.max_views}")
        if not 0 < self.min_contrast <= 1:
            raise ValueError(f"multiview.min_contrast must be in (0, 1], got {self.min_contrast}")
        if not 0 < self.retention <= 1:
            raise ValueError(f"multiview.retention must be in (0, 1], got {self.retention}")
        if self.median_cells < 1 or self.median_cells % 2 == 0 or self.median_cells > 5:
            raise ValueError(f"multiview.median_cells must be 1, 3 or 5, got {self.median_cells}")
        if self.align_iterations < 0:
            raise ValueError(f"multiview.align_iterations must be >= 0, got {self.align_iterations}")


@dataclass(frozen=True)
class SfmConfig:
    """Settings of the sfm stage. Units SI, angles in degrees (DESIGN §3)."""

    ba: BAConfig = field(default_factory=BAConfig)
    features: FeatureConfig = field(default_factory=FeatureConfig)
    dense: DenseConfig = field(default_factory=DenseConfig)
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    stereo: StereoRigConfig = field(default_factory=StereoRigConfig)
    multiview: MultiViewConfig = field(default_factory=MultiViewConfig)
