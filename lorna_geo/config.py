"""The one config of a run: each stage's frozen dataclass, composed. Read strictly from
YAML or TOML (:func:`load_config`); the resolved config is saved in every run folder."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lorna_geo.colmap.config import CompareConfig
from lorna_geo.core import config as _cfg
from lorna_geo.flight.config import FlightConfig
from lorna_geo.lsd.config import LsdConfig
from lorna_geo.map.config import MapConfig
from lorna_geo.pipeline.config import RunnerConfig
from lorna_geo.sfm.config import SfmConfig
from lorna_geo.sim.config import SimConfig


@dataclass(frozen=True)
class LornaConfig:
    """All settings of a run. ``seed`` seeds every random generator of the run.
    ``photos``: the photo-set path of ``reconstruct`` (sets made by import-photos, and
    sparse nadir photos): ``photos.ours`` is our SfM of them (e.g. ``photos.ours.lens``),
    the rest the COLMAP reference and comparison that ``compare-colmap`` runs."""

    seed: int = 0
    sim: SimConfig = field(default_factory=SimConfig)
    sfm: SfmConfig = field(default_factory=SfmConfig)
    map: MapConfig = field(default_factory=MapConfig)
    lsd: LsdConfig = field(default_factory=LsdConfig)
    flight: FlightConfig = field(default_factory=FlightConfig)
    runner: RunnerConfig = field(default_factory=RunnerConfig)
    photos: CompareConfig = field(default_factory=CompareConfig)


def load_config(path: str | Path | None = None,
                overrides: dict[str, Any] | None = None) -> LornaConfig:
    """Defaults, then the file at ``path`` (YAML/TOML), then ``overrides``; strict."""
    return _cfg.load(LornaConfig, path, overrides)
