"""Configuration of the sim stage (composed into LornaConfig)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SimConfig:
    """Settings of the sim stage. Units SI, angles in degrees (DESIGN §3).

    scenario: preset name (``lorna_geo/data/scenarios``) or a scenario YAML/TOML path.
    n_frames / altitude_m: override the scenario's trajectory when set.
    write_depth: write the true depth maps into ``ground_truth/depth/``.
    rangefinder: fly the scenario's laser range finder (``rangefinder.csv``) even where
    the scenario leaves it off.
    """

    scenario: str = "jezero"
    n_frames: int | None = None
    altitude_m: float | None = None
    write_depth: bool = True
    rangefinder: bool = False
