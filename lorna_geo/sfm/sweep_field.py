"""One tile of the survey plane sweep (:mod:`lorna_geo.sfm.sweep`): heights by window NCC
across views seen at their own scale, for oblique photos as much as nadir ones.

Why not :func:`lorna_geo.sfm.multiview.height_field` (the site check's sweep): it is made
for a lander-sized patch of flat ground seen from above — one mean and deviation per view
over the whole patch, the images sampled as they are, and a height step from the cameras'
*vertical* distance. A survey tile of an oblique photo set (odm_data_lewis: 64° off the
ground's normal, ~160 m slant range from ~30–90 m up) breaks all three:

- a tile holds grass, a path and tree crowns lit and seen differently in each view: one
  normalisation over the tile leaves each window's brightness and contrast to the views'
  disagreement. Here each view's samples are normalised over each window (ZNCC-like:
  subtract the window mean, divide by its deviation plus a noise floor, so flat ground
  stays unresolved rather than matching its noise);
- a view sees the tile at ``range / f`` per pixel across its line of sight; sampling it at
  a cell several pixels wide aliases grass and leaves into noise. Each view is read from
  the level of an image pyramid (:class:`ViewPyramid`, built once per survey) whose pixel
  is not wider than the cell;
- the parallax of a height change falls with the square of the *slant* range: a step from
  the vertical distance (a fifth of it on lewis) is ~25× finer than needed, and ~25× the
  time, for the same least cost.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from lorna_geo.core.camera import Camera
from lorna_geo.sfm.multiview import HeightField, least_cost, views_seeing

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]


@dataclass(frozen=True)
class FieldConfig:
    """Settings of :func:`tile_height_field`. window_cells: the (odd) NCC window, cells;
    step_px: height step as parallax in the widest pair of views (px at full size);
    min_views / max_views: views that see the whole tile; min_contrast: a cell is resolved
    where its least cost is below this share of its mean cost over the sweep;
    median_cells: median filter of the result (removes one- or two-cell spikes);
    noise_grey: the images' noise floor (grey levels) added to each window's deviation;
    max_steps: the most height steps of one tile (a wider span is sampled coarser)."""

    window_cells: int = 5
    step_px: float = 0.5
    min_views: int = 3
    max_views: int = 8
    min_contrast: float = 0.8
    median_cells: int = 3
    noise_grey: float = 2.0
    max_steps: int = 160


class ViewPyramid:
    """The views' grey images as pyramids (level L: 2^L times coarser), built once and read
    by every tile: level 0 as given (uint8 photos stay uint8: 17 photos of 12 Mpx), the
    coarser levels float32."""

    def __init__(self, images: Sequence[NDArray[Any]], levels: int = 4) -> None:
        self.levels: list[list[NDArray[Any]]] = []
        for im in images:
            a = np.asarray(im)
            if a.ndim == 3:
                a = cv2.cvtColor(a, cv2.COLOR_BGR2GRAY)
            if a.dtype not in (np.uint8, np.float32):
                a = a.astype(np.float32)
            lv = [a]
            for _ in range(levels - 1):
                if min(lv[-1].shape) < 32:
                    break
                lv.append(cv2.pyrDown(lv[-1].astype(np.float32, copy=False)))
            self.levels.append(lv)

    def __len__(self) -> int:
        return len(self.levels)

    def level(self, k: int, want: int) -> tuple[NDArray[Any], int]:
        L = int(min(max(want, 0), len(self.levels[k]) - 1))
        return self.levels[k][L], L


def _box(a: F32, win: tuple[int, int]) -> F32:
    return cv2.boxFilter(a, -1, win, borderType=cv2.BORDER_REFLECT)


def tile_height_field(pyr: ViewPyramid, wTcs: Sequence[F64], camera: Camera, x: F64, y: F64,
                      base: F64, min_offset_m: float, max_offset_m: float,
                      cfg: FieldConfig | None = None) -> tuple[HeightField, list[int]]:
    """Heights of the cells (x[j], y[i]) within [base + min_offset_m, base + max_offset_m]
    at which the views that see the whole tile agree; and those views' indices.

    pyr: the views' pyramids; wTcs: their poses (camera → world); camera: the lens of the
    level-0 images (its distortion applied); base: (H, W) finite world heights."""
    cfg = cfg or FieldConfig()
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    base = np.asarray(base, np.float64)
    H, W = base.shape
    if (len(y), len(x)) != (H, W):
        raise ValueError(f"base must be (len(y), len(x)) = {(len(y), len(x))}, got {base.shape}")
    if not np.isfinite(base).all():
        raise ValueError("base heights must be finite")
    if not max_offset_m > min_offset_m:
        raise ValueError(f"sweep span [{min_offset_m}, {max_offset_m}] m is empty")
    lo, hi = base.min() + min_offset_m, base.max() + max_offset_m
    corners = np.array([[x[a], y[b], z] for a in (0, -1) for b in (0, -1) for z in (lo, hi)])
    seen = views_seeing(camera, wTcs, corners)
    if len(seen) > cfg.max_views:
        seen = [seen[int(round(t))] for t in np.linspace(0, len(seen) - 1, cfg.max_views)]
    nv = len(seen)
    if nv < cfg.min_views:
        return HeightField(base.copy(), np.zeros(base.shape, bool), nv), seen
    cell = float(abs(x[1] - x[0])) if len(x) > 1 else 1.0
    centre = np.array([x.mean(), y.mean(), float(np.median(base))])
    cams = np.array([wTcs[k][:3, 3] for k in seen])
    rng = np.linalg.norm(cams - centre, axis=1)
    # the step: the parallax of a height change in the widest pair, at the slant range
    spread = float(np.max(np.linalg.norm(cams[:, None, :] - cams[None, :, :], axis=-1)))
    px_per_m = camera.focal_px * max(spread, 1e-3) / float(np.median(rng)) ** 2
    step = cfg.step_px / px_per_m
    step = max(step, (max_offset_m - min_offset_m) / cfg.max_steps)
    offsets = np.arange(min_offset_m, max_offset_m + 0.5 * step, step)
    X, Y = np.meshgrid(x, y)
    P0 = np.column_stack([X.ravel(), Y.ravel(), base.ravel()])
    win = (cfg.window_cells, cfg.window_cells)
    imgs, scale, pcs, rzs = [], [], [], []
    for k, r in zip(seen, rng, strict=True):
        # the pyramid level whose pixel (r / f · 2^L across the line of sight) is not wider
        # than the cell: coarser levels alias less, finer ones would alias grass into noise
        L = int(math.floor(math.log2(max(cell / (r / camera.focal_px), 1.0))))
        img, L = pyr.level(k, L)
        imgs.append(img)
        scale.append(2.0 ** L)
        cTw = np.linalg.inv(wTcs[k])
        pcs.append(P0 @ cTw[:3, :3].T + cTw[:3, 3])
        rzs.append(cTw[:3, 2].copy())
    eps2 = np.float32(cfg.noise_grey ** 2)
    cost = np.empty((len(offsets), H, W), np.float32)
    samples = np.empty((nv, H, W), np.float32)
    for d, h in enumerate(offsets):
        for v in range(nv):
            uv = camera.project(pcs[v] + h * rzs[v])
            s = scale[v]
            # (cv2.pyrDown centres its pixel i on the finer level's pixel 2i)
            mu = (uv[:, 0] / s).astype(np.float32).reshape(H, W)
            mv = (uv[:, 1] / s).astype(np.float32).reshape(H, W)
            a = cv2.remap(imgs[v], mu, mv, cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE).astype(np.float32, copy=False)
            m = _box(a, win)
            var = np.maximum(_box(a * a, win) - m * m, 0.0)
            samples[v] = (a - m) / np.sqrt(var + eps2)
        s1 = samples.sum(axis=0)
        s2 = (samples * samples).sum(axis=0)
        cost[d] = _box((s2 - s1 * s1 / nv) / nv, win)
    best, resolved, inner, frac = least_cost(cost, cfg.min_contrast)
    # a least cost at either end of the span: the surface lies outside it
    resolved &= inner
    z = base + offsets[best] + np.clip(frac, -0.5, 0.5) * step
    z = np.where(resolved, z, base)
    if cfg.median_cells > 1:
        z = base + cv2.medianBlur((z - base).astype(np.float32), cfg.median_cells).astype(np.float64)
    return HeightField(z, resolved, nv), seen


__all__ = ["FieldConfig", "ViewPyramid", "tile_height_field"]
