"""The perception interface the landing behaviours use (implemented by the live runner).

Behaviours never compute anything themselves: they *request* a (re-)detection and *poll*
for its result on later ticks. The live runner (issue 9) implements :class:`Perception`
with the real stereo/SfM → map → LSD chain; tests implement it with scripted detections.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

from lorna_geo.core.landing_site import LandingSite

Purpose = Literal["verify", "descent", "final", "search", "emergency"]


@dataclass(frozen=True)
class DetectionRequest:
    """What the autonomy asks perception for.

    purpose: "verify" (hovering at the verification altitude over ``target``), "descent"
    (watching for new hazards while descending onto ``target``), "final" (hovering at the
    final approach altitude over ``target``: the closest look before LAND), "search" (a waypoint of the
    search pattern), "emergency" (any spot near the vehicle; thresholds may be relaxed).
    vehicle_position: world ENU m; target: the site's ENU position or None;
    altitude_m: vehicle height above the target (or above home when no target);
    timestamp: autonomy clock (s).
    """

    purpose: Purpose
    vehicle_position: tuple[float, float, float]
    target: tuple[float, float, float] | None
    altitude_m: float
    timestamp: float


@runtime_checkable
class Perception(Protocol):
    def request_detection(self, request: DetectionRequest) -> None:
        """Start a detection (non-blocking). A new request replaces an unfinished one."""

    def poll_detection(self) -> list[LandingSite] | None:
        """None while the requested detection runs; then its sites (best first, possibly
        empty) exactly once."""
