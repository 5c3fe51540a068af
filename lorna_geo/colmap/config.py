"""Settings of the COLMAP comparison (``lorna-geo compare-colmap``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from lorna_geo.sfm.config import LensPrior


@dataclass(frozen=True)
class IncrementalConfig:
    """Settings of :func:`incremental_poses` (pixels of the working image, degrees)."""

    min_init_angle_deg: float = 3.0
    min_angle_deg: float = 1.5
    max_reproj_px: float = 4.0
    min_pnp_points: int = 15
    min_pnp_inlier_ratio: float = 0.25
    pnp_iterations: int = 1000
    align_max_error_ratio: float = 0.3
    align_line_ratio: float = 0.1
    refine_growth: float = 1.5
    refine_iterations: int = 10
    refine_points_per_image: int = 150
    max_models: int = 4
    min_model_images: int = 3


@dataclass(frozen=True)
class PycolmapConfig:
    """The pycolmap reference run (COLMAP defaults unless said otherwise).

    matching: "auto" = exhaustive up to ``exhaustive_max_images`` images, else sequential
    (overlap ``sequential_overlap``) — or "spatial" when the priors are trusted.
    max_num_features: SIFT features per image (COLMAP default 8192). Intrinsics are the
    dataset's camera.yaml (PINHOLE) and are held fixed in the mapper's bundle adjustment
    (``refine_intrinsics``: its focal length refined), unless ``lens`` calibrates them:
    "auto" (photos whose camera import-photos took from EXIF, as ``OursConfig.lens``),
    "calibrate" or "fixed"; calibrated, the camera is RADIAL with f, k1 and k2 refined.
    """

    matching: Literal["auto", "exhaustive", "sequential", "spatial"] = "auto"
    exhaustive_max_images: int = 30
    sequential_overlap: int = 10
    spatial_max_neighbors: int = 20
    max_num_features: int = 8192
    num_threads: int = -1
    refine_intrinsics: bool = False
    min_num_matches: int = 15
    lens: Literal["auto", "calibrate", "fixed"] = "auto"

    def __post_init__(self) -> None:
        if self.lens not in ("auto", "calibrate", "fixed"):
            raise ValueError(f"colmap.lens must be 'auto', 'calibrate' or 'fixed', got "
                             f"{self.lens!r}")


@dataclass(frozen=True)
class OursConfig:
    """Our pipeline on the same images: OpenCV SIFT features, ratio-test matching of the
    pairs chosen from the priors (exhaustive up to ``exhaustive_max_images``, else a
    sequential window plus the ``spatial_neighbors`` nearest priors; FLANN k-d tree with
    ``flann_checks`` > 0, else brute force), essential-matrix
    RANSAC (known K), union-find tracks, then the GTSAM bundle adjustment with pose priors
    (:func:`lorna_geo.sfm.ba.bundle_adjust`).

    prior_sigma_rot_deg / prior_sigma_pos_m: used when the dataset has no
    ``priors_sigma.csv``. ransac_px: the essential-matrix RANSAC threshold, px of the
    working image (COLMAP's is 4); ``ransac_px_unknown_attitude`` instead when a prior's
    rotation σ is ≥ ``image_attitude_min_sigma_deg`` (photos without gimbal data, whose
    views are oblique to each other): at 1 px the pairs of odm_data_lewis kept too few of
    their true matches (ours 1.16° / 0.62 m from COLMAP after Sim(3), 0.79° / 0.48 m at
    2 px), while brighton_beach's DJI nadir set is better at 1 px (0.07° / 0.04 m against
    0.08° / 0.06 m). min_inliers: verified matches a pair needs (15, COLMAP's
    min_num_matches; 30 dropped the tree-covered pairs of brighton_beach and left two
    images prior-dominated, 1.8° from COLMAP). min_points_registered:
    valid BA points an image needs to count as registered (otherwise it only keeps its prior).
    detect_scale: SIFT runs on the image scaled by this (OpenCV's SIFT upsamples ×2 first,
    so its finest octave is at 2 × this scale), but never below ``detect_min_width_px``
    columns (at 512 px the scaled detection lost accuracy): 1000-px photos detect at
    768 px, fountain-P11's 3072 px at 1152. There, against the true poses: 0.75 →
    0.036°, 14.6 s CPU; 0.5 → 0.027°, 8.8 s; 0.375 → 0.027°, 7.6 s (one run each). refine_lk:
    optional Lucas–Kanade refinement of each observation against its track's first one
    (off: it did not help consistently). first_pass_*/last_pass_tol: LM stopping of the
    outlier-exposing pass and of the final pass; ``first_pass_iterations_incremental``
    replaces ``first_pass_iterations`` when the BA starts from the incremental
    reconstruction. detector "orb" exists for experiments
    (0.2° on fountain vs 0.03° for SIFT).
    usac_screen: a pair's matches first go through OpenCV's USAC essential matrix, and
    only pairs with ``min_inliers`` USAC inliers on to the RANSAC that verifies them (the
    same inliers as without the screen; see :func:`lorna_geo.colmap.matching._usac_verifies`):
    half of lewis's matching time was RANSAC on pairs that then failed.
    min_triangulation_angle_deg: points whose rays meet at a smaller angle are dropped after
    the BA (COLMAP's filter_min_tri_angle), and those deeper than ``max_depth_ratio`` × the
    median depth or shallower than its inverse (0 = no depth test).
    fix_prior_yaw: on nadir sets, correct prior yaws that the essential matrices contradict
    by ≥ ``yaw_fix_min_deg`` (a flipped DJI gimbal yaw) before the BA; listed in the notes.
    warm_start_sigma_rot_deg: the first (outlier-exposing) BA pass holds the rotations
    within this σ of their priors, the last one starts from its poses with the priors' own
    sigmas (0: every pass with the priors' sigmas); that last pass is also solved from the
    priors and the lower error kept, except when the incremental start placed every
    image with a loose attitude prior (then those priors' rotations are its own), unless
    ``cold_start_when_placed``.
    incremental_init: when some priors' rotation σ is at least
    ``image_attitude_min_sigma_deg`` (photos without gimbal data: the nadir guess), the
    BA starts from an incremental reconstruction of the images
    (:mod:`lorna_geo.colmap.incremental`, settings ``incremental``) Sim(3)-placed on the
    prior centres, not from the priors, and those priors take that reconstruction's
    rotation, keeping their σ (sets with a known attitude start from their priors as
    before). Off, the BA starts from the priors:
    odm_data_lewis (a kite, tilts 7–100°) then registered 10/17 at 5.7° from COLMAP.
    guided_pairs: after that reconstruction, the pairs whose views overlap by
    ``guided_min_share`` of one image's points (up to ``guided_per_image`` per image) and
    the pairs of an image it could not place with its 2 × ``guided_per_image`` nearest
    priors are matched too, and it is rebuilt
    (:func:`lorna_geo.colmap.incremental.overlap_pairs`).
    max_width_px: the width the SfM sees the images at
    (:meth:`~lorna_geo.dataset.contract.Dataset.at_width`; every pixel threshold above is
    of that view, the run's observations are returned in the images' own pixels). None
    takes the width import-photos recorded (``--sfm-width``, 1000 px by default) or,
    without one, the images' own (fountain-P11's 3072 px); 0 the images' own always.
    lens: calibrate the camera's focal length and radial distortion (k1, k2) in the BA,
    with the priors ``lens_prior`` around its own values
    (:class:`~lorna_geo.sfm.config.LensPrior`): "auto" when import-photos took the camera
    from the photos' EXIF (a nominal focal length and an unknown lens), "calibrate"
    always, "fixed" never (a camera.yaml of calibrated intrinsics is held as given, as is
    every non-photo dataset under "auto"). The calibration is kept when the photos
    determine it: the corner shift of the fitted lens at least ``lens_min_significance``
    times its σ from the BA's marginal covariance (brighton's 18 photos: 5.0 ± 1.5 px at
    1000 px, seneca's 27: 9.5 ± 0.7 px; six of brighton's at 640 px: 2.4 ± 2.9 px, held).
    A lens that moves the image corners by ``lens_rematch_px`` (working-view px) or more
    has the pairs matched and the SfM run once more through it: the first round verified
    them through the pinhole, 5–10 times the RANSAC threshold off at the corners.
    """

    seed: int = 0
    detector: Literal["sift", "orb"] = "sift"
    max_features: int = 3000
    detect_scale: float = 0.375
    detect_min_width_px: int = 768
    max_width_px: int | None = None
    refine_lk: bool = False
    lk_window_px: int = 15
    ratio: float = 0.8
    flann_trees: int = 1
    flann_checks: int = 32
    usac_screen: bool = True
    ransac_px: float = 1.0
    ransac_px_unknown_attitude: float = 2.0
    min_inliers: int = 15
    exhaustive_max_images: int = 0
    sequential_overlap: int = 2
    spatial_neighbors: int = 4
    prior_sigma_rot_deg: float = 2.0
    prior_sigma_pos_m: float = 0.5
    min_points_registered: int = 20
    outlier_px: float = 3.0
    min_triangulation_angle_deg: float = 1.5
    max_depth_ratio: float = 3.0
    refine_passes: int = 2
    first_pass_tol: float = 1e-3
    first_pass_iterations: int = 10
    first_pass_iterations_incremental: int = 5
    last_pass_tol: float = 1e-3
    fix_prior_yaw: bool = True
    yaw_fix_min_deg: float = 20.0
    warm_start_sigma_rot_deg: float = 1.0
    cold_start_when_placed: bool = False
    incremental_init: bool = True
    image_attitude_min_sigma_deg: float = 10.0
    guided_pairs: bool = True
    guided_min_share: float = 0.2
    guided_per_image: int = 6
    incremental: IncrementalConfig = field(default_factory=IncrementalConfig)
    lens: Literal["auto", "calibrate", "fixed"] = "auto"
    lens_prior: LensPrior = field(default_factory=LensPrior)
    lens_min_significance: float = 2.0
    lens_rematch_px: float = 10.0

    def __post_init__(self) -> None:
        if self.lens not in ("auto", "calibrate", "fixed"):
            raise ValueError(f"ours.lens must be 'auto', 'calibrate' or 'fixed', got "
                             f"{self.lens!r}")


@dataclass(frozen=True)
class CompareConfig:
    """The comparison. align_max_error_ratio: RANSAC inlier threshold of the Sim(3) fit on
    camera centres, as a share of the reference's camera spread. align_planar_ratio: when
    COLMAP is aligned onto ours and the centres are coplanar to this share (smallest/largest
    singular value), the camera orientations join the fit (0 = centres only; the alignments
    to ground truth always use the centres, GTSfM's protocol). dem_resolution_m: grid of
    the DEM differences. auc_thresholds_deg: pose AUC thresholds (GTSfM's)."""

    seed: int = 0
    colmap: PycolmapConfig = field(default_factory=PycolmapConfig)
    ours: OursConfig = field(default_factory=OursConfig)
    align_max_error_ratio: float = 0.1
    align_planar_ratio: float = 0.02
    dem_resolution_m: float = 0.5
    auc_thresholds_deg: tuple[float, ...] = (1.0, 2.5, 5.0, 10.0, 20.0)
    max_cloud_points: int = 200_000
    run_ours: bool = True
    run_colmap: bool = True
    write_refined_dataset: bool = True
