"""Configuration of the sim stage (composed into LornaConfig)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SimConfig:
    """Settings of the sim stage. Units SI, angles in degrees (DESIGN §3)."""
