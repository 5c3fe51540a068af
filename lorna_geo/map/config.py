"""Configuration of the map stage (composed into LornaConfig)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class MapConfig:
    """Settings of the map stage. Units SI, angles in degrees (DESIGN §3)."""
