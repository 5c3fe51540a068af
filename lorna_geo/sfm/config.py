"""Configuration of the sfm stage (composed into LornaConfig)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SfmConfig:
    """Settings of the sfm stage. Units SI, angles in degrees (DESIGN §3)."""
