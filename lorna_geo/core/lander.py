"""The lander a landing site must suit (DESIGN §7): footprint, footpads, clearance, slope.

Presets live in ``lorna_geo/data/landers/NAME.yaml``; ``default`` is DESIGN §7's lander
(footprint radius 1.0 m, slope ≤ 10°, roughness ≤ 0.10 m), ``jpl2015`` the 2015 JPL/UIUC
hazard challenge's (3.4 m base plate, four 0.5 m footpads at 90°, belly 0.39 m, 10°).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from lorna_geo.core import config as cfg
from lorna_geo.core.errors import ConfigError


@dataclass(frozen=True)
class Lander:
    """Geometry and limits of a lander. Lengths in metres, angles in degrees.

    footprint_radius_m: radius of the disk the lander occupies (the plane is fitted over
        it and every cell in it must be clear).
    max_slope_deg: steepest plane it can stand on.
    max_roughness_m: highest terrain above that plane it tolerates under the belly
        (belly clearance).
    footpad_radius_m / n_footpads / footpad_angle_deg: footpad layout (pads on the
        footprint circle, the first at ``footpad_angle_deg`` from +x); 0 pads = a flat base.
    max_uncertainty_m: map 1-σ above which a cell is not trusted as safe.
    slope_margin_deg / roughness_margin_m: detector margins (≥ 0) for relief the map
        cannot resolve (e.g. a DEM coarser than the footpads): the detector uses
        max_slope_deg − slope_margin_deg and max_roughness_m − roughness_margin_m; ground
        truth uses the physical limits.
    """

    name: str = "default"
    footprint_radius_m: float = 1.0
    max_slope_deg: float = 10.0
    max_roughness_m: float = 0.10
    footpad_radius_m: float = 0.0
    n_footpads: int = 0
    footpad_angle_deg: float = 45.0
    max_uncertainty_m: float = 0.10
    slope_margin_deg: float = 0.0
    roughness_margin_m: float = 0.0

    def __post_init__(self) -> None:
        for k in ("footprint_radius_m", "max_roughness_m", "max_uncertainty_m"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{k} must be positive, got {v}")
        if not 0 < self.max_slope_deg < 90:
            raise ValueError(f"max_slope_deg must be in (0, 90), got {self.max_slope_deg}")
        if self.n_footpads < 0 or self.footpad_radius_m < 0:
            raise ValueError("n_footpads and footpad_radius_m must be >= 0")
        if not (0 <= self.slope_margin_deg < self.max_slope_deg):
            raise ValueError(f"slope_margin_deg must be in [0, max_slope_deg), got {self.slope_margin_deg}")
        if not (0 <= self.roughness_margin_m < self.max_roughness_m):
            raise ValueError("roughness_margin_m must be in [0, max_roughness_m), "
                             f"got {self.roughness_margin_m}")

    @property
    def footprint_diameter_m(self) -> float:
        return 2.0 * self.footprint_radius_m

    @property
    def envelope_radius_m(self) -> float:
        """Radius of everything that may touch the ground: the footprint circle plus the
        footpads centred on it (= footprint_radius_m without pads)."""
        return self.footprint_radius_m + (self.footpad_radius_m if self.n_footpads > 0 else 0.0)

    @property
    def detector_max_slope_deg(self) -> float:
        return self.max_slope_deg - self.slope_margin_deg

    @property
    def detector_max_roughness_m(self) -> float:
        return self.max_roughness_m - self.roughness_margin_m


def _preset_dir() -> Path:
    return Path(str(resources.files("lorna_geo") / "data" / "landers"))


def lander_presets() -> list[str]:
    return sorted(p.stem for p in _preset_dir().glob("*.yaml"))


def load_lander(name_or_path: str | Path) -> Lander:
    """A lander preset by name (``default``, ``jpl2015``) or from a YAML/TOML file."""
    p = Path(name_or_path)
    if p.suffix.lower() in (".yaml", ".yml", ".toml") and p.is_file():
        return cfg.load(Lander, p)
    preset = _preset_dir() / f"{name_or_path}.yaml"
    if not preset.is_file():
        raise ConfigError("lander", f"unknown lander {str(name_or_path)!r}; presets: "
                          f"{', '.join(lander_presets())} (or a .yaml/.toml file)")
    return cfg.load(Lander, preset)
