"""A landing site (DESIGN §7) and the ``sites.json`` format (DESIGN §4)."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from lorna_geo.core.io import atomic_write_text


@dataclass(frozen=True)
class LandingSite:
    """A candidate touchdown point.

    position: (x, y, z) world ENU metres, z = terrain height at the site.
    size_m: radius of the largest safe circle around the site (m).
    roughness_m: highest terrain above the fitted plane inside the footprint (m).
    slope_deg: slope of that plane (deg).
    uncertainty_m: map height 1-σ at the site (m).
    obstacle_altitude_m: height of the highest terrain near the site above the site (m).
    p_safe: probability that the footprint is safe given the map's uncertainty, in [0, 1].
    layer: map layer index it was detected on (0 = coarsest).
    detection_altitude_m: vehicle altitude above the site when detected (m).
    timestamp: detection time (s).
    """

    position: tuple[float, float, float]
    size_m: float
    roughness_m: float
    slope_deg: float
    uncertainty_m: float
    obstacle_altitude_m: float
    p_safe: float
    layer: int
    detection_altitude_m: float
    timestamp: float

    def __post_init__(self) -> None:
        pos = tuple(float(v) for v in self.position)
        if len(pos) != 3 or not all(math.isfinite(v) for v in pos):
            raise ValueError(f"LandingSite.position must be 3 finite numbers, got {self.position}")
        object.__setattr__(self, "position", pos)
        if not 0.0 <= float(self.p_safe) <= 1.0:
            raise ValueError(f"LandingSite.p_safe must be in [0, 1], got {self.p_safe}")
        if float(self.size_m) < 0:
            raise ValueError(f"LandingSite.size_m must be >= 0, got {self.size_m}")
        object.__setattr__(self, "layer", int(self.layer))

    def to_dict(self) -> dict[str, object]:
        d = asdict(self)
        d["position"] = list(self.position)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, object]) -> LandingSite:
        names = {f.name for f in fields(cls)}
        missing = names - set(d)
        if missing:
            raise ValueError(f"landing site is missing field(s) {sorted(missing)}")
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"landing site has unknown field(s) {sorted(unknown)}")
        return cls(**{k: d[k] for k in names})  # type: ignore[arg-type]

    def distance_xy(self, x: float, y: float) -> float:
        return math.hypot(self.position[0] - x, self.position[1] - y)


def sites_to_json(sites: list[LandingSite]) -> str:
    """``sites.json`` text: ``{"frame": "enu", "sites": [...]}`` best first."""
    return json.dumps({"frame": "enu", "sites": [s.to_dict() for s in sites]}, indent=2)


def sites_from_json(text: str) -> list[LandingSite]:
    data = json.loads(text)
    if data.get("frame") != "enu":
        raise ValueError(f"sites.json frame must be 'enu', got {data.get('frame')!r}")
    return [LandingSite.from_dict(s) for s in data["sites"]]


def save_sites(path: str | Path, sites: list[LandingSite]) -> None:
    atomic_write_text(path, sites_to_json(sites))


def load_sites(path: str | Path) -> list[LandingSite]:
    return sites_from_json(Path(path).read_text())
