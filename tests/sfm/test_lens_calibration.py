"""Self-calibration of the lens in the bundle adjustment (LensPrior): a survey photographed
through a known radial lens, given to the BA with a nominal pinhole camera."""

from __future__ import annotations

import numpy as np
import pytest

from lorna_geo.core.camera import Camera
from lorna_geo.core.poses import rotation_angle_deg
from lorna_geo.sfm.ba import bundle_adjust
from lorna_geo.sfm.config import BAConfig, LensPrior
from tests.sfm.synth import look_at, observe, perturbed_priors

CFG = BAConfig(compute_covariance=False)

TRUE = Camera(1000, 750, 720.0, 720.0, 499.5, 374.5, (-0.06, 0.02, 0.0, 0.0))
NOMINAL = Camera(1000, 750, 760.0, 760.0, 499.5, 374.5)  # EXIF's focal length, no lens


def _survey(rng: np.random.Generator) -> tuple[np.ndarray, list[np.ndarray]]:
    """Ground with 3 m of relief under two flight lines flown at 45–55 m, the cameras
    tilted up to 12° (a drone without a gimbal): heights and tilts make f observable."""
    xy = rng.uniform(-45, 45, (1500, 2))
    z = 1.5 * np.sin(xy[:, 0] / 9.0) * np.cos(xy[:, 1] / 13.0) + rng.normal(0, 0.2, len(xy))
    pts = np.column_stack([xy, z])
    wTcs = []
    for line, y in enumerate((-12.0, 12.0)):
        for k in range(7):
            c = np.array([-30.0 + 10.0 * k, y, 45.0 + 10.0 * ((k + line) % 2)])
            tilt = np.array([np.radians(12) * np.sin(1.3 * k + line), np.radians(8) * np.cos(k)])
            target = c + np.array([c[2] * np.tan(tilt[0]), c[2] * np.tan(tilt[1]), -c[2]])
            wTcs.append(look_at(c, target, up=np.array([0.0, 1.0, 0.0])))
    return pts, wTcs


def _rot_err(est: list[np.ndarray], true: list[np.ndarray]) -> float:
    """Median error (deg) of the relative rotations of consecutive frames (the absolute
    attitude is the priors' gauge, metres of GPS over a 90 m survey)."""
    def rel(T: list[np.ndarray], i: int) -> np.ndarray:
        return T[i][:3, :3].T @ T[i + 1][:3, :3]
    return float(np.median([rotation_angle_deg(rel(est, i).T @ rel(true, i))
                            for i in range(len(est) - 1)]))


def test_the_ba_recovers_focal_length_and_radial_distortion() -> None:
    rng = np.random.default_rng(7)
    pts, wTcs = _survey(rng)
    tr = observe(pts, wTcs, [TRUE] * len(wTcs), rng, noise_px=0.3)
    pri = perturbed_priors(wTcs, rng, sigma_pos=1.0, sigma_rot_deg=2.0)
    fixed = bundle_adjust(NOMINAL, pri, tr, None, CFG)
    cal = bundle_adjust(NOMINAL, pri, tr, None, CFG, lens=LensPrior())
    assert fixed.camera is None
    c = cal.camera
    assert c is not None and (c.width, c.height, c.cx, c.cy) == (1000, 750, 499.5, 374.5)
    assert c.fx == pytest.approx(TRUE.fx, rel=0.01) and c.fy == pytest.approx(c.fx)
    # the lens itself: the distortion at the image corners (r ≈ 0.87) within 0.5 px
    corner = np.array([[0.0, 0.0], [999.0, 749.0]])
    assert np.abs(c.undistort_pixels(corner) - TRUE.undistort_pixels(corner)).max() < 0.5
    assert c.dist[2:] == (0.0, 0.0)
    # the lens the nominal camera ignores costs pixels and poses; calibrated, neither
    assert cal.reproj_rmse_px < 0.5  # 0.3 px per axis → 0.42 px RMS norm
    assert fixed.reproj_rmse_px > 1.5 * cal.reproj_rmse_px
    assert _rot_err(cal.wTc, wTcs) < 0.2 * _rot_err(fixed.wTc, wTcs)
    assert _rot_err(cal.wTc, wTcs) < 0.1


def test_a_camera_without_a_lens_stays_without_one() -> None:
    rng = np.random.default_rng(8)
    pts, wTcs = _survey(rng)
    pin = Camera(1000, 750, 720.0, 720.0, 499.5, 374.5)
    tr = observe(pts, wTcs, [pin] * len(wTcs), rng, noise_px=0.3)
    pri = perturbed_priors(wTcs, rng, sigma_pos=1.0, sigma_rot_deg=2.0)
    c = bundle_adjust(pin, pri, tr, None, CFG, lens=LensPrior()).camera
    assert c is not None
    assert c.fx == pytest.approx(720.0, rel=0.005)
    assert np.abs(c.undistort_pixels([[0.0, 0.0]]) - [[0.0, 0.0]]).max() < 0.5


def test_lens_calibration_bad_input() -> None:
    rng = np.random.default_rng(9)
    pts, wTcs = _survey(rng)
    tr = observe(pts, wTcs, [NOMINAL] * len(wTcs), rng)
    pri = perturbed_priors(wTcs, rng, sigma_pos=1.0, sigma_rot_deg=1.0)
    tangential = Camera(1000, 750, 760.0, 760.0, 499.5, 374.5, (0.0, 0.0, 0.001, 0.0))
    with pytest.raises(ValueError, match="radial k1, k2 only"):
        bundle_adjust(tangential, pri, tr, None, lens=LensPrior())
    two = [NOMINAL] * (len(wTcs) - 1) + [TRUE]
    with pytest.raises(ValueError, match="one camera shared"):
        bundle_adjust(two, pri, tr, None, lens=LensPrior())
    for bad in ({"sigma_f_rel": 0.0}, {"sigma_k1": -1.0}, {"sigma_k2": float("nan")}):
        with pytest.raises(ValueError, match="LensPrior"):
            LensPrior(**bad)
