"""Configuration of the lsd stage (composed into LornaConfig)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class LsdConfig:
    """Settings of the lsd stage. Units SI, angles in degrees (DESIGN §3).

    Hazards (``hazards.py``):
        plane_model: ``disk`` = least-squares plane over the lander's envelope disk;
            ``footpads`` = additionally the plane through the footpads (each pad resting on
            the highest terrain under it) for every yaw of ``footpad_yaws_deg``; a cell is
            a hazard if any yaw is.
        footpad_yaws_deg: lander orientations evaluated by the footpad model.
        exact_band_m: roughness is evaluated exactly wherever its conservative bounds do
            not decide ``roughness < limit − band`` or ``> limit + band``; a band > 0 keeps
            the roughness map exact near the limit.
        max_filled_fraction: share of the envelope's cells that may be filled from a parent
            map layer (finite height and σ, not observed); the rest must be observed.
        sectors: angular sectors (× 2 rings) of an optional bound level after the whole disk
            (0 = skip it: on the benchmark maps it costs more than it saves).
        block_splits: largest rectangle side (a power of two) of the rectangles that cover
            each of the 3 × 3 disk blocks in the roughness piece tree (4 → sides 4, 2, 1).
    Layer choice (list of map layers):
        min_cells_per_radius: a layer must resolve the footprint radius with this many
            cells (hazard size).
        altitude_cell_ratio: a layer cell must not be finer than altitude × this (what the
            camera resolves from that altitude: 1/f for a focal length f px).
        min_observed_fraction: a layer needs this share of observed cells to be used.
    Sites:
        max_sites: sites reported, best first.
        min_size_m: smallest accepted site size (radius of the largest safe circle).
        nms_radius_factor: non-maximum-suppression separation, × footprint radius.
        mean_shift_iterations / mean_shift_radius_factor: refinement window, × site size.
        candidates_factor: candidates kept after NMS = max_sites × this.
        obstacle_radius_factor: obstacle altitude is searched within this × footprint radius.
        ransac_top_k: the top candidates re-checked by Open3D plane RANSAC.
        ransac_distance_m / ransac_iterations: segment_plane settings.
        ransac_seed: seed of Open3D's RANSAC (reproducible runs).
        sigma_floor_m: height 1-σ assumed for cells without one (p_safe of a truth DEM).
        min_p_safe: sites with a lower p_safe are not reported as sites; they are listed as
            candidates to verify (``candidates.json``).
    p_safe's prior for hazards below the map's resolution (``psafe.py``; used when the
    caller gives the ground pixel, as ``reconstruct`` does):
        rock_abundance_k: Golombek rock abundance k of the terrain. 0.15 (about the
            rockiest Viking/Pathfinder sites) is conservative for an unknown site;
            ``reconstruct`` takes the scenario's k for a simulated dataset.
        rock_height_ratio: rock height / diameter (Golombek: about 0.5).
        resolved_px: a rock this many ground pixels wide is resolved by the map (its
            relief reaches the roughness test); narrower ones enter the prior.
        rock_retention: share of a small rock's height the map keeps (10th percentile):
            only a rock of height ≥ the detector's roughness limit / this is sure to
            trip it; lower ones enter the prior too.
    Challenge:
        challenge_border_px: border of the 0.1 m challenge grid that is always hazard.
    """

    plane_model: Literal["disk", "footpads"] = "disk"
    footpad_yaws_deg: tuple[float, ...] = (0.0, 22.5, 45.0, 67.5)
    exact_band_m: float = 0.0
    max_filled_fraction: float = 0.25
    block_splits: int = 4
    sectors: int = 0
    min_cells_per_radius: float = 4.0
    altitude_cell_ratio: float = 1.0 / 256.0
    min_observed_fraction: float = 0.02
    max_sites: int = 10
    min_size_m: float = 0.0
    nms_radius_factor: float = 2.0
    mean_shift_iterations: int = 10
    mean_shift_radius_factor: float = 1.0
    candidates_factor: int = 3
    obstacle_radius_factor: float = 3.0
    ransac_top_k: int = 5
    ransac_distance_m: float = 0.05
    ransac_iterations: int = 200
    ransac_seed: int = 0
    sigma_floor_m: float = 0.0
    min_p_safe: float = 0.9
    rock_abundance_k: float = 0.15
    rock_height_ratio: float = 0.5
    resolved_px: float = 4.0
    rock_retention: float = 0.35
    challenge_border_px: int = 21

    def __post_init__(self) -> None:
        if not 0 <= self.min_p_safe <= 1:
            raise ValueError(f"lsd.min_p_safe must be in [0, 1], got {self.min_p_safe}")
        if not 0 <= self.rock_abundance_k < 0.5:
            raise ValueError(f"lsd.rock_abundance_k must be in [0, 0.5), got {self.rock_abundance_k}")
        if not self.rock_height_ratio > 0:
            raise ValueError(f"lsd.rock_height_ratio must be > 0, got {self.rock_height_ratio}")
        if not 0 < self.rock_retention <= 1:
            raise ValueError(f"lsd.rock_retention must be in (0, 1], got {self.rock_retention}")
        if not self.resolved_px > 0:
            raise ValueError(f"lsd.resolved_px must be > 0, got {self.resolved_px}")
