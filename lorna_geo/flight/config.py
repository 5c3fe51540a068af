"""Configuration of the flight stage (composed into LornaConfig)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class FlightConfig:
    """Settings of the flight stage. Units SI, angles in degrees (DESIGN §3)."""
