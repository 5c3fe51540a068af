"""The lens our SfM calibrates on a photo set (:class:`~lorna_geo.sfm.config.LensPrior`):
whether it does (``OursConfig.lens``), the fit against the nominal camera, and the
calibration of a working view carried back to the photos' own size."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
from numpy.typing import NDArray

from lorna_geo.colmap.config import OursConfig
from lorna_geo.core.camera import Camera
from lorna_geo.dataset.contract import Dataset
from lorna_geo.dataset.photos import recorded_nominal_camera
from lorna_geo.sfm.config import LensPrior

log = logging.getLogger(__name__)
F64 = NDArray[np.float64]


def _at_image_size(cal: Camera, view: Camera, full: Camera) -> Camera:
    """The calibration ``cal`` of the ``view`` camera (``full`` scaled) as ``full``'s:
    the focal lengths scaled back, the distortion (of normalised coordinates) as is."""
    if cal is view:
        return full
    return dataclasses.replace(full, fx=full.fx * cal.fx / view.fx,
                               fy=full.fy * cal.fy / view.fy, dist=cal.dist)


def calibrates_lens(ds: Dataset, mode: str) -> bool:
    """Whether a lens setting ``mode`` ("auto", "calibrate", "fixed"; ``OursConfig.lens``
    and ``PycolmapConfig.lens`` alike) fits f, k1, k2 on ``ds``: "auto" when import-photos
    took the camera from EXIF; never a camera with tangential terms (the fitted model is
    radial)."""
    if mode == "fixed" or (mode == "auto" and not recorded_nominal_camera(ds.root)):
        return False
    if ds.camera.dist[2:] != (0.0, 0.0):
        log.warning("the camera has tangential distortion; held as given, not calibrated "
                    "(the lens model fitted is radial)")
        return False
    return True


def lens_prior(ds: Dataset, cfg: OursConfig) -> LensPrior | None:
    """The self-calibration the BA does on ``ds`` (``cfg.lens``), None to hold the camera."""
    return cfg.lens_prior if calibrates_lens(ds, cfg.lens) else None


def _corner_shift(x: F64, half_diagonal_px: float) -> float:
    """Pixels the radial lens (f, k1, k2) = ``x`` moves the image corner by."""
    f, k1, k2 = x
    r = half_diagonal_px / f
    return float(f * r * (k1 * r * r + k2 * r ** 4))


def lens_summary(cal: Camera, nominal: Camera, cov: F64 | None = None) -> dict[str, float]:
    """The calibrated lens against the nominal camera: f (px of ``cal``'s width), its
    change, k1, k2, how far the lens moves the image corners (px) and, from the BA's
    marginal covariance ``cov`` of (f, k1, k2), the 1-σ of that shift and of f."""
    x = np.array([cal.fx, cal.dist[0], cal.dist[1]])
    h = np.hypot(nominal.width, nominal.height) / 2
    out = {"width_px": cal.width, "f_px": cal.fx, "nominal_f_px": nominal.fx,
           "f_change": cal.fx / nominal.fx - 1, "k1": cal.dist[0], "k2": cal.dist[1],
           "corner_shift_px": abs(_corner_shift(x, h))}
    if cov is not None and np.isfinite(cov).all():
        step = np.array([1e-3 * cal.fx, 1e-6, 1e-6])
        g = np.array([(_corner_shift(x + e, h) - _corner_shift(x - e, h)) / (2 * e[k])
                      for k, e in enumerate(np.diag(step))])
        out["corner_shift_sigma_px"] = float(np.sqrt(max(g @ cov @ g, 0.0)))
        out["f_sigma_px"] = float(np.sqrt(max(cov[0, 0], 0.0)))
    return out


def lens_text(lens: dict[str, float]) -> str:
    """One line of :func:`lens_summary`'s figures."""
    sf = f" ± {lens['f_sigma_px']:.1f}" if "f_sigma_px" in lens else ""
    ss = f" ± {lens['corner_shift_sigma_px']:.1f}" if "corner_shift_sigma_px" in lens else ""
    return (f"f {lens['f_px']:.1f}{sf} px (nominal {lens['nominal_f_px']:.1f}, "
            f"{100 * lens['f_change']:+.1f} %), k1 {lens['k1']:+.4f}, k2 {lens['k2']:+.4f}: "
            f"{lens['corner_shift_px']:.1f}{ss} px at the corners at {lens['width_px']:.0f} px")
