"""Self-calibration of a shared camera's lens in :func:`lorna_geo.sfm.ba.bundle_adjust`
(:class:`~lorna_geo.sfm.config.LensPrior`): the state of the ``Cal3Bundler`` variable
and a guard for the C++ messages of its factor."""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass

import gtsam
import numpy as np
from numpy.typing import NDArray

from lorna_geo.core.camera import Camera
from lorna_geo.sfm.config import LensPrior

F64 = NDArray[np.float64]


@dataclass(eq=False)
class LensState:
    """The self-calibration's state: the camera the prior is centred on, the current
    estimate, the prior's σ (f px, k1, k2) and the raw pixels with v scaled to fx's
    aspect (Cal3Bundler has one focal length)."""

    prior: Camera
    current: Camera
    sigmas: F64
    uv_raw: F64

    @staticmethod
    def start(nominal: Camera, c: Camera, lp: LensPrior, uv: F64) -> LensState:
        for k in (nominal, c):
            if k.dist[2] != 0.0 or k.dist[3] != 0.0:
                raise ValueError("bundle_adjust: lens self-calibration models radial k1, k2 "
                                 f"only; the camera has tangential terms p1, p2 = {k.dist[2:]}")
        if (nominal.width, nominal.height, nominal.cx, nominal.cy) != (c.width, c.height, c.cx,
                                                                       c.cy):
            raise ValueError("bundle_adjust: lens_nominal must be the camera's size and "
                             "principal point")
        raw = np.asarray(uv, float).copy()
        raw[:, 1] = c.cy + (raw[:, 1] - c.cy) * (c.fx / c.fy)
        return LensState(nominal, c, np.array([lp.sigma_f_rel * nominal.fx, lp.sigma_k1,
                                           lp.sigma_k2]), raw)

    @staticmethod
    def cal(c: Camera) -> gtsam.Cal3Bundler:
        return gtsam.Cal3Bundler(float(c.fx), c.dist[0], c.dist[1], float(c.cx), float(c.cy))

    def camera_of(self, cal: gtsam.Cal3Bundler) -> Camera:
        c = self.current
        f = float(cal.fx())
        return Camera(c.width, c.height, f, f * c.fy / c.fx, c.cx, c.cy,
                      (float(cal.k1()), float(cal.k2()), 0.0, 0.0), c.stereo)


@contextlib.contextmanager
def quiet_stdout(on: bool) -> Iterator[None]:
    """File descriptor 1 to /dev/null while ``on``: GeneralSFMFactor2 prints a line to
    C++'s stdout for every point an LM step puts behind a camera (it then gives the
    observation no error: the point leaves the solve, which is what the BA wants of it,
    and the validity check after the solve drops it)."""
    if not on:
        yield
        return
    sys.stdout.flush()
    try:
        saved = os.dup(1)
    except OSError:  # no stdout to quieten
        yield
        return
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 1)
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
