"""Configuration of the map stage (composed into LornaConfig)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal


@dataclass(frozen=True)
class DepthSensorConfig:
    """Height uncertainty of a real depth sensor's ``depth/`` maps: σ = const + quad·z²
    (metres, z the depth in metres) — a stereo/ToF-like model."""

    sigma_const_m: float = 0.02
    sigma_quadratic_per_m: float = 0.001


@dataclass(frozen=True)
class FuseConfig:
    """How ``lorna-geo fuse`` turns depth maps into clouds."""

    true_depth: bool = False         # fuse ground_truth/depth with the true poses
    depth_noise_m: float = 0.0       # Gaussian noise added to true depth (1-σ, m)
    pixel_stride: int = 1            # use every n-th pixel in u and v
    true_depth_sigma_m: float = 0.01  # σ given to noise-free true depth (must be > 0);
    #                                   with depth_noise_m > 0 the points get σ = depth_noise_m
    follow_vehicle: bool = True      # recenter the rolling map on every camera position
    max_depth_m: float = 1.0e4       # depths beyond this are ignored
    sensor: DepthSensorConfig = field(default_factory=DepthSensorConfig)


@dataclass(frozen=True)
class MapConfig:
    """Settings of the map stage. Units SI, angles in degrees (DESIGN §3).

    Layers 0 (coarsest, ``finest_resolution_m``·2^(L−1)) … L−1 (finest); every layer spans
    the same square window of about ``size_m`` (rounded up to whole coarsest cells).
    """

    n_layers: int = 4
    finest_resolution_m: float = 0.1
    size_m: float = 100.0
    gate: bool = True
    gate_sigmas: float = 3.0          # reject (x−μ)² > gate_sigmas²·σ² ...
    gate_min_fusions: int = 3         # ... once the cell holds this many measurements
    fill_variance_factor: float = 4.0  # σ² of a child filled from its parent = factor·σ²_parent
    # Exported Dem.sigma: "mean" = √(σ²/n), the uncertainty of the cell's height μ;
    # "mixture" = √σ², the OMG mixture's spread (measurement noise + disagreement).
    sigma_export: Literal["mean", "mixture"] = "mean"
    voxel_size_m: float = 0.0         # > 0: Open3D voxel downsampling of incoming clouds
    outlier_nb_neighbors: int = 0     # > 0: Open3D statistical outlier removal ...
    outlier_std_ratio: float = 2.0    # ... with this std ratio
    default_sigma_m: float = 0.05     # σ of Open3D cloud points without a 'sigma' attribute
    export_layer: int = -1            # layer written as cloud.ply (−1 = finest)
    # Clearance statistic of the finest layer (0 = off): per fusion call, the
    # ``upper_quantile`` of the heights of a cell's points (a cell needs at least
    # ``upper_min_points`` of them in that call), averaged over calls with the points'
    # summed inverse variances as weights. A cell mean flattens relief narrower than the
    # cell (a rock top one cell wide keeps 25-56 % of its height); this statistic keeps
    # it, for belly clearance (``MultiResMap.upper_dem``). Points with σ above
    # ``upper_max_sigma_m`` do not enter it (e.g. stereo from too high up).
    upper_quantile: float = 0.0  # > 0 turns the statistic on (also for "centre")
    upper_min_points: int = 4
    upper_max_sigma_m: float = 1.0e9  # only points this certain (σ, m) enter the statistic
    upper_subcells: int = 1  # > 1: quantile per sub-cell (n × n), the cell takes the highest
    # "centre" instead of the quantile: the inverse-variance mean of the points within
    # ±upper_centre_half_width × the cell side of the cell centre. A DEM cell is a sample of
    # the surface at its centre (DESIGN §4, the simulator's mesh vertex), and a cell mean of
    # a convex rock top lies below that sample (by 2-3 cm for 0.2-0.5 m rocks at 0.1 m
    # cells); the centre points estimate the sample itself, without a quantile's noise bias.
    upper_statistic: Literal["quantile", "centre"] = "quantile"
    upper_centre_half_width: float = 0.25
    fuse: FuseConfig = field(default_factory=FuseConfig)
