"""Configuration of the lsd stage (composed into LornaConfig)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class LsdConfig:
    """Settings of the lsd stage. Units SI, angles in degrees (DESIGN §3)."""
