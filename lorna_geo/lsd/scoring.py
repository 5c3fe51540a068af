"""Scores of a detection (DESIGN §10).

- Site precision: share of reported sites whose whole footprint is safe in ground truth,
  i.e. the true safe mask holds at the site's cell (the true mask already means "the
  lander centred here is safe") and, with ``tolerance_m`` > 0, at every cell centre within
  that distance too (position error).
- Safe-area recall: share of the true safe footprint centres that the detection marks safe
  (the same grid; or a detected map on another grid, sampled at the true cell centres).
- Challenge: per-pixel accuracy, safe precision, safe recall and safe F1 of a safe image
  against ``invHazard`` (both image orientation, same size).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from lorna_geo.core.dem import Dem
from lorna_geo.core.landing_site import LandingSite


def _mask_at(grid: Dem, mask: NDArray[np.bool_], x: NDArray[np.floating], y: NDArray[np.floating]
             ) -> NDArray[np.bool_]:
    i, j = grid.world_to_cell(x, y)
    H, W = mask.shape
    inside = (i >= 0) & (j >= 0) & (i < H) & (j < W)
    out = np.zeros(np.shape(x), bool)
    out[inside] = mask[i[inside], j[inside]]
    return out


def site_precision(sites: Sequence[LandingSite], truth: Dem, true_safe: NDArray[np.bool_] | None = None,
                   tolerance_m: float = 0.0) -> float:
    """Share of ``sites`` that are safe in truth (NaN for no sites). ``true_safe``
    defaults to ``truth.safe``."""
    mask = truth.safe if true_safe is None else true_safe
    if mask is None:
        raise ValueError("site_precision needs a true safe mask (truth.safe or true_safe)")
    if not sites:
        return math.nan
    good = 0
    r = truth.resolution
    n = int(math.floor(tolerance_m / r + 1e-9))
    di, dj = np.mgrid[-n:n + 1, -n:n + 1]
    near = (di * r) ** 2 + (dj * r) ** 2 <= tolerance_m ** 2 + 1e-12
    for s in sites:
        xs = s.position[0] + dj[near] * r
        ys = s.position[1] + di[near] * r
        good += bool(_mask_at(truth, mask, xs, ys).all())
    return good / len(sites)


def safe_area_recall(detected: Dem | NDArray[np.bool_], truth: Dem,
                     true_safe: NDArray[np.bool_] | None = None) -> float:
    """Share of true safe cell centres inside the detected safe area (NaN if none is
    truly safe). ``detected`` is a boolean map on the truth grid or a Dem with ``safe``."""
    mask = truth.safe if true_safe is None else true_safe
    if mask is None:
        raise ValueError("safe_area_recall needs a true safe mask")
    n = int(mask.sum())
    if n == 0:
        return math.nan
    if isinstance(detected, Dem):
        if detected.safe is None:
            raise ValueError("detected Dem has no safe mask")
        ii, jj = np.nonzero(mask)
        x = truth.x0 + (jj + 0.5) * truth.resolution
        y = truth.y0 + (ii + 0.5) * truth.resolution
        return float(_mask_at(detected, detected.safe, x, y).sum()) / n
    det = np.asarray(detected, bool)
    if det.shape != mask.shape:
        raise ValueError(f"detected map {det.shape} and truth {mask.shape} differ in shape")
    return float((det & mask).sum()) / n


def safe_area_precision(detected: NDArray[np.bool_], true_safe: NDArray[np.bool_]) -> float:
    """Share of detected safe cells that are truly safe (same grid)."""
    n = int(np.sum(detected))
    return float(np.sum(detected & true_safe)) / n if n else math.nan


def challenge_scores(safe: NDArray[np.bool_], truth: NDArray[np.bool_]) -> dict[str, float]:
    """Per-pixel accuracy, safe precision, safe recall and safe F1 of a safe image."""
    if safe.shape != truth.shape:
        raise ValueError(f"safe image {safe.shape} and truth {truth.shape} differ in shape")
    tp = float(np.sum(safe & truth))
    ns, nt = float(np.sum(safe)), float(np.sum(truth))
    p = tp / ns if ns else math.nan
    r = tp / nt if nt else math.nan
    f1 = 2 * p * r / (p + r) if ns and nt and (p + r) > 0 else math.nan
    return {"accuracy": float(np.mean(safe == truth)), "safe_precision": p, "safe_recall": r,
            "safe_f1": f1}
