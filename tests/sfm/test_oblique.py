"""The ground pixel of tilted photos (sfm/oblique.py) against the geometry it measures."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lorna_geo.core.camera import Camera
from lorna_geo.sfm.oblique import centre_view

CAM = Camera(4000, 3000, 2880.0, 2880.0, 1999.5, 1499.5)


def _tilted(tilt_deg: float, x: float, height: float) -> np.ndarray:
    """A camera ``height`` above z = 0 tilted ``tilt_deg`` from nadir towards +y."""
    th = math.radians(tilt_deg)
    xc = np.array([1.0, 0.0, 0.0])
    zc = np.array([0.0, math.sin(th), -math.cos(th)])
    T = np.eye(4)
    T[:3, :3] = np.column_stack([xc, np.cross(zc, xc), zc])
    T[:3, 3] = [x, 0.0, height]
    return T


@pytest.mark.parametrize("tilt", [0.0, 45.0, 64.0])
def test_slant_range_and_incidence_of_tilted_cameras_over_a_plane(tilt: float) -> None:
    rng = np.random.default_rng(1)
    h = 70.0
    P = np.column_stack([rng.uniform(-300, 300, 20000), rng.uniform(-100, 500, 20000),
                         rng.normal(0.0, 0.05, 20000)])
    poses = {f"{k}": _tilted(tilt, 5.0 * k, h) for k in range(6)}
    v = centre_view(CAM, poses, P)
    assert v is not None and v.cameras == 6
    assert v.incidence_deg == pytest.approx(tilt, abs=0.5)
    # the centre ray meets the plane at h / cos(tilt); the central window's median depth
    # is within a few per cent of it
    assert v.slant_range_m == pytest.approx(h / math.cos(math.radians(tilt)), rel=0.05)
    along = v.pixel_along_m(CAM.focal_px)
    assert along == pytest.approx(h / math.cos(math.radians(tilt)) ** 2 / CAM.focal_px, rel=0.06)
    assert v.pixel_across_m(CAM.focal_px) <= v.pixel_m(CAM.focal_px) <= along
    assert v.nadir_equivalent_altitude_m() / CAM.focal_px == pytest.approx(v.pixel_m(CAM.focal_px))
    assert v.oblique == (tilt > 30.0)


def test_bad_input_gives_no_view() -> None:
    T = {"a": _tilted(60.0, 0.0, 50.0)}
    assert centre_view(CAM, T, np.zeros((10, 3))) is None  # too few points
    assert centre_view(CAM, {}, np.zeros((100, 3))) is None  # no camera
    behind = np.column_stack([np.zeros(50), np.full(50, -500.0), np.full(50, 100.0)])
    assert centre_view(CAM, T, behind) is None  # nothing in front in the central window
