"""The least-squares planes of the hazard maps: disk moments by DFT correlation
(:func:`_disk_moments`, :func:`_moment_stream`), the plane from them (:func:`_div_rows`,
:func:`_hypot_rows`), and the footpad planes
(:func:`_footpad_planes`)."""

from __future__ import annotations

import functools
import math
from collections.abc import Iterator

import cv2
import numpy as np
from numba import njit
from numpy.typing import NDArray

from lorna_geo.core.lander import Lander
from lorna_geo.lsd._work import _NEG, _scratch
from lorna_geo.lsd.hazards_dilate import _disk_dilate, _kernel


def disk_offsets(radius_m: float, resolution: float) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(di, dj) offsets of the cells whose centres lie within ``radius_m`` of a centre
    (the convention of the ground truth: a relative tolerance of 1e-9 on the circle)."""
    m = int(math.floor(radius_m / resolution + 1e-9))
    di, dj = np.mgrid[-m:m + 1, -m:m + 1]
    inside = (di * resolution) ** 2 + (dj * resolution) ** 2 <= radius_m * radius_m * (1 + 1e-9)
    return di[inside].astype(np.int64), dj[inside].astype(np.int64)


def _disk_moments(img: NDArray[np.float32], di: NDArray[np.int64], dj: NDArray[np.int64],
                  weights: tuple[NDArray[np.floating], ...], scratch: str | None = None,
                  padded: bool = False) -> list[NDArray[np.float32]]:
    """Correlations Σ_d w(d)·img(c+d) over the offsets, zero outside the grid, one per
    weight vector: one real DFT of the image (``cv2.dft``), one spectrum product and
    inverse DFT per weight (the grid is zero-padded by the kernel radius, so nothing
    wraps around). Kernel spectra are cached per grid size and kernel.

    ``scratch``: the padded grid, the spectra and the results live in this thread's work
    arrays of that prefix (:func:`_scratch`: the results are valid until the next call
    with the same prefix) instead of fresh pages, ≈ 2k page faults per 1000 × 1000 map
    (the transforms give the same bits at any buffer address).

    ``padded``: return the whole (C-ordered) padded grids, the results in their first H
    rows and W columns."""
    H, W = img.shape
    out = []
    for _, r in _moment_stream(img, di, dj, weights, scratch, shared=False):
        out.append(r if padded else r[:H, :W])  # (a view: rows of the padded grid)
    return out


def _moment_stream(img: NDArray[np.float32], di: NDArray[np.int64], dj: NDArray[np.int64],
                   weights: tuple[NDArray[np.floating], ...], scratch: str | None = None,
                   shared: bool = True) -> Iterator[tuple[int, NDArray[np.float32]]]:
    """(k, padded correlation with weights[k]) of :func:`_disk_moments`, one at a time.
    ``shared``: every result in the same output buffer, valid until the next one is
    yielded (a caller that uses each at once saves the cache-cold buffers of the others)."""
    H, W = img.shape
    m = int(max(np.abs(di).max(), np.abs(dj).max()))
    NH = cv2.getOptimalDFTSize(H + m)
    NW = cv2.getOptimalDFTSize(W + m)

    def buf(name: str) -> NDArray[np.float32] | None:
        return None if scratch is None else _scratch(f"{scratch}_{name}", (NH, NW), np.float32)

    P = cv2.copyMakeBorder(img, 0, NH - H, 0, NW - W, cv2.BORDER_CONSTANT, dst=buf("pad"), value=0.0)
    F = cv2.dft(P, dst=buf("spec"), nonzeroRows=H)
    for k, w in enumerate(weights):
        w32 = np.ascontiguousarray(w, dtype=np.float32)
        K = _kernel_spectrum(NH, NW, di.tobytes(), dj.tobytes(), w32.tobytes())
        yield k, cv2.idft(cv2.mulSpectrums(F, K, 0, c=buf("prod")), dst=buf("out0" if shared else f"out{k}"),
                          flags=cv2.DFT_REAL_OUTPUT | cv2.DFT_SCALE)


@functools.lru_cache(maxsize=12)
def _kernel_spectrum(NH: int, NW: int, di_b: bytes, dj_b: bytes, w_b: bytes) -> NDArray[np.float32]:
    di = np.frombuffer(di_b, dtype=np.int64)
    dj = np.frombuffer(dj_b, dtype=np.int64)
    k = np.zeros((NH, NW), np.float32)
    k[(-di) % NH, (-dj) % NW] = np.frombuffer(w_b, dtype=np.float32)
    K = cv2.dft(k)
    K.setflags(write=False)
    return K


def _footpad_planes(hm: NDArray[np.float32], lander: Lander, res: float, yaws_deg: tuple[float, ...]
                    ) -> list[tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]]:
    """(a, gx, gy) of the plane through the resting footpads, one per yaw. A pad rests on
    the highest terrain under its disk; pad centres on the footprint circle."""
    pdi, pdj = disk_offsets(max(lander.footpad_radius_m, 0.5 * res), res)
    pm = int(max(np.abs(pdi).max(), np.abs(pdj).max()))
    pad_max = _disk_dilate(hm, _kernel(pdi, pdj, pm, dtype=np.uint8), float(_NEG))
    H, W = hm.shape
    jj, ii = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    R = lander.footprint_radius_m
    n = lander.n_footpads
    out = []
    for yaw in yaws_deg:
        th = math.radians(yaw + lander.footpad_angle_deg) + 2 * math.pi * np.arange(n) / n
        a = np.zeros((H, W), np.float32)
        sx = np.zeros((H, W), np.float32)
        sy = np.zeros((H, W), np.float32)
        for t in th:
            ux, uy = math.cos(t), math.sin(t)
            hk = cv2.remap(pad_max, jj + np.float32(R * ux / res), ii + np.float32(R * uy / res),
                           cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=float(_NEG))
            a += hk
            sx += hk * np.float32(ux)
            sy += hk * np.float32(uy)
        # Pads equally spaced on a circle: Σ u uᵀ = n/2·I, so the LS gradient is 2/(nR)·Σ h u.
        out.append((a / n, sx * np.float32(2.0 / (n * R)), sy * np.float32(2.0 / (n * R))))
    return out


@njit(cache=True, nogil=True)
def _div_rows(src, c, dst):  # noqa: ANN001, ANN201
    """dst = src[:H, :W] / c (float32), ``src`` a padded moment grid (C-ordered, the values
    in its first rows and columns, :func:`_moment_stream`), ``dst`` (H, W): one plane
    coefficient, a = Σz / n or g = Σ d·z / Σ d². One pass over contiguous rows, so the
    loop is vectorised."""
    H, W = dst.shape
    for i in range(H):
        s, d = src[i, :W], dst[i]
        for j in range(W):
            d[j] = s[j] / c


@njit(cache=True, nogil=True)
def _hypot_rows(gx, gy, gn):  # noqa: ANN001, ANN201
    """|g| = sqrt(gx² + gy²) (float32, rounded step by step)."""
    H, W = gn.shape
    for i in range(H):
        rx, ry, dst = gx[i], gy[i], gn[i]
        for j in range(W):
            x = rx[j]
            y = ry[j]
            dst[j] = np.sqrt(x * x + y * y)
