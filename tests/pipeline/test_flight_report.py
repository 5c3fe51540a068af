"""Where a flight against a real autopilot touched down (``touchdown_point``): judged on our
terrain at first contact, not where the autopilot's estimate slid to afterwards."""

from __future__ import annotations

import numpy as np
import pytest

from lorna_geo.core.dem import Dem
from lorna_geo.pipeline.flight_report import touchdown_point

# a 20 m square at 0.1 m: flat at z = 0 west of x = 10, a 1 m step up east of it
H = np.zeros((200, 200), dtype=np.float32)
H[:, 100:] = 1.0
DEM = Dem(H, 0.0, 0.0, 0.1)


def _descent(x0: float, z_top: float, z_end: float, slide: float) -> list[tuple[float, float, float]]:
    """Hover at z_top, descend to z_end at 0.5 m/s sampled at 10 Hz while drifting east
    0.02 m per sample, then ``slide`` m more east on the ground (an estimate that slides)."""
    pts = [(x0, 5.0, 0.0), (x0, 5.0, z_top + 3.0)]  # take-off, cruise
    z, x = z_top, x0
    while z > z_end:
        pts.append((x, 5.0, z))
        z -= 0.05
        x += 0.02
    for k in range(10):
        pts.append((x + slide * (k + 1) / 10, 5.0, z_end))
    return pts


def test_first_contact_with_our_terrain_is_the_touchdown() -> None:
    track = _descent(4.0, 1.6, -0.5, slide=1.3)  # the autopilot's ground lies below ours
    x, y, z = touchdown_point(track, DEM, [(9.9, 5.0, -0.5)], (9.9, 5.0, -0.5))
    assert z <= 0.0 and z > -0.06  # the first sample at or below the terrain (z = 0)
    assert x == pytest.approx(4.0 + 0.02 * 32, abs=0.03)  # not the 1.3 m slide after it
    assert y == 5.0


def test_autopilot_ground_above_our_terrain_lands_where_it_reported_on_ground() -> None:
    # our terrain at 0 here, the autopilot's ground at +0.3: it never reaches ours
    track = _descent(4.0, 1.6, 0.3, slide=0.8)
    on_ground = (4.5, 5.0, 0.3)
    assert touchdown_point(track, DEM, [on_ground], (5.2, 5.0, 0.3)) == on_ground


def test_no_track_and_no_report_fall_back_to_the_last_position() -> None:
    assert touchdown_point([], DEM, [], (1.0, 2.0, 3.0)) == (1.0, 2.0, 3.0)


def test_contact_counts_only_in_the_final_descent() -> None:
    """Ground contact before the flight (standing at home) is not a touchdown; a step up
    onto higher terrain mid-descent is (the 1 m step east of x = 10)."""
    track = _descent(9.5, 2.0, 0.6, slide=0.0)  # crosses x = 10 at z ≈ 0.75, over the step
    x, _, z = touchdown_point(track, DEM, [], track[-1])
    assert x >= 10.0 and z <= 1.0


def test_the_autopilots_own_ground_counts_where_it_is_higher() -> None:
    """SITL's ground lies flat at home's height (+0.3 here) above our terrain (0): the
    vehicle meets it first, and that is the touchdown, not the slide after it."""
    track = _descent(4.0, 1.6, 0.3, slide=0.8)
    x, _, z = touchdown_point(track, DEM, [(5.5, 5.0, 0.3)], (5.5, 5.0, 0.3), ground_floor_z=0.3)
    assert 0.25 < z <= 0.3
    assert x == pytest.approx(4.0 + 0.02 * 26, abs=0.1)  # within one sample, not the 0.8 m slide
