"""The ground pixel of tilted photos: slant range and incidence at the image centres.

Why: the resolution-aware choice (:mod:`lorna_geo.sfm.resolution`) takes the ground
pixel as altitude / f, true for a nadir camera over level ground. A camera tilted off the
ground's normal sees the ground at its image centre from the slant range R along its axis,
at an incidence θ (axis to normal): a pixel there covers R/f across the line of sight and
R/(f·cos θ) along it. odm_data_lewis (64° off the ground's normal, cameras ~30 m above
the median sparse point on a 19° hillside): R ≈ 138 m, so 4.8 cm × 11.0 cm at 4000 px,
against the "4.0 cm" of the nadir formula at 3200 px. The resolution-aware choice takes
the side of the square of the pixel's ground area, R/(f·√cos θ) (7.3 cm there): on a
rendered flight 75° off nadir (15 × 57 cm at the centres) the long side's 0.8 m map cell
put the swept heights 0.83 m off the truth, the area's 0.4 m cell 0.06 m
(tests/sfm/test_sweep.py).

:func:`centre_view` measures R and θ from an SfM's sparse points and poses (no ground
model assumed): R = where each camera's axis meets the plane through the points it sees in
the central half of its image, θ = the angle of its axis to the normal of the plane through all points
(least squares); the survey's figures are the medians over the cameras.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from lorna_geo.core.camera import Camera

F64 = NDArray[np.float64]

#: photos whose axes are further than this from the ground's normal are treated as oblique
#: (ground pixel from the slant range and incidence); nearer, the nadir formula stands
#: (cos 30° = 0.87: under 15 % of the along-track pixel)
OBLIQUE_MIN_DEG = 30.0
#: fewest sparse points in a camera's central window for its slant range to count
MIN_CENTRE_POINTS = 5
#: the central window: this share of the image's width and height either side of the centre
CENTRE_HALF = 0.25


@dataclass(frozen=True)
class CentreView:
    """A survey's view of the ground at its image centres (medians over the cameras)."""

    slant_range_m: float
    incidence_deg: float
    cameras: int

    @property
    def oblique(self) -> bool:
        return self.incidence_deg > OBLIQUE_MIN_DEG

    def pixel_across_m(self, focal_px: float) -> float:
        return self.slant_range_m / focal_px

    def pixel_along_m(self, focal_px: float) -> float:
        """R/(f·cos θ), θ capped at 85° (grazing views have no finite footprint)."""
        c = math.cos(math.radians(min(self.incidence_deg, 85.0)))
        return self.slant_range_m / (focal_px * c)

    def pixel_m(self, focal_px: float) -> float:
        """The side of the square of the same ground area as the pixel at the image
        centres, R/(f·√cos θ): the ground pixel of the resolution-aware choice."""
        return math.sqrt(self.pixel_across_m(focal_px) * self.pixel_along_m(focal_px))

    def nadir_equivalent_altitude_m(self) -> float:
        """The height from which a nadir camera's pixel covers the same ground area,
        R/√cos θ (resolve_config's ground pixel is altitude / f)."""
        return self.pixel_m(1.0)

    def text(self, focal_px: float) -> str:
        return (f"slant range {self.slant_range_m:.0f} m at {self.incidence_deg:.0f}° from the "
                f"ground's normal at the image centres ({self.cameras} photos): ground pixel "
                f"{100 * self.pixel_across_m(focal_px):.1f} cm across × "
                f"{100 * self.pixel_along_m(focal_px):.1f} cm along the line of sight, "
                f"{100 * self.pixel_m(focal_px):.1f} cm the square of its area")


def centre_view(camera: Camera, wTcs: Mapping[str, F64], points: F64) -> CentreView | None:
    """:class:`CentreView` of the cameras ``wTcs`` (name → camera→world) over the sparse
    ``points`` (N, 3, the same frame; ``camera``: their lens); None with fewer than 20
    points or no camera that sees ``MIN_CENTRE_POINTS`` in its central window."""
    P = np.asarray(points, np.float64).reshape(-1, 3)
    P = P[np.isfinite(P).all(axis=1)]
    if len(P) < 20 or not wTcs:
        return None
    c = P.mean(axis=0)
    n = np.linalg.svd(P - c, full_matrices=False)[2][2]
    ranges, incid = [], []
    for T in wTcs.values():
        T = np.asarray(T, np.float64)
        pc = (P - T[:3, 3]) @ T[:3, :3]
        front = pc[:, 2] > 0
        if not front.any():
            continue
        uv = camera.project(pc[front])
        du = np.abs(uv[:, 0] - camera.cx) <= CENTRE_HALF * camera.width
        dv = np.abs(uv[:, 1] - camera.cy) <= CENTRE_HALF * camera.height
        Q = P[front][du & dv]
        if len(Q) < MIN_CENTRE_POINTS:
            continue
        # the axis meets the plane through the window's points (the points' median depth
        # leans to the window's far side, where a pixel covers more ground)
        q0 = np.median(Q, axis=0)
        nq = np.linalg.svd(Q - q0, full_matrices=False)[2][-1]
        den = float(nq @ T[:3, 2])
        t = float(nq @ (q0 - T[:3, 3])) / den if abs(den) > 1e-3 else float("nan")
        zmed = float(np.median(pc[front][du & dv, 2]))
        # (a window of trees or too few points to hold a plane: the median depth)
        ranges.append(t if math.isfinite(t) and 0.5 * zmed < t < 2.0 * zmed else zmed)
        axis = T[:3, 2]
        incid.append(math.degrees(math.acos(min(1.0, abs(float(axis @ n))))))
    if not ranges:
        return None
    return CentreView(float(np.median(ranges)), float(np.median(incid)), len(ranges))


__all__ = ["OBLIQUE_MIN_DEG", "CentreView", "centre_view"]
