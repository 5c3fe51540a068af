"""The dense clouds' figures for reconstruct's report: the σ_z medians of the sfm summary
and, with true depth, the depth error against it (eq. 5.3's check). Figures only: nothing
downstream reads them, so :func:`lorna_geo.pipeline.reconstruct.reconstruct` computes them
beside the map and the detection."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lorna_geo.core.run import StageTimer
from lorna_geo.dataset.contract import Dataset

F64 = NDArray[np.float64]


# below this many values a median is np.median's (the bracket's sample would be most of them)
_BRACKET_SAMPLE = 1 << 16


def median_of_parts(parts: Sequence[F64]) -> float:
    """``float(np.median(np.concatenate(parts)))`` of 1-D float arrays, without the copy
    and the partition of all of them: a sorted sample (every k-th value, ~65 k) brackets
    the middle ranks, one pass per part counts the values below the bracket and takes out
    those inside it (~1 % of them), and only those are partitioned. The two middle values
    are the same order statistics np.median finds and are averaged the way it averages
    them (np.mean of the pair), so the result is its, bit for bit. When the sample misled
    (the middle fell outside the bracket) or a value is NaN, it is np.median's own.
    A ×2 flight's ~8 M σ or errors: ~35 ms against ~125 ms (copy and introselect)."""
    n = sum(int(p.size) for p in parts)
    if n < 4 * _BRACKET_SAMPLE:
        return float(np.median(np.concatenate(parts)))
    lo_k, hi_k = (n - 1) // 2, n // 2  # the middle ranks (equal for odd n)
    step = n // _BRACKET_SAMPLE
    sample = np.sort(np.concatenate([p[::step] for p in parts]))
    m = sample.size
    # ±4√m sample ranks: ~8 standard deviations of the middle's rank in a random sample
    c, d = int(m * (lo_k + 0.5) / n), 4 * math.isqrt(m) + 16
    lo, hi = sample[max(c - d, 0)], sample[min(c + d, m - 1)]
    below, inside = 0, []
    if lo <= hi:  # (NaN in the sample: not)
        for p in parts:
            ge, le = p >= lo, p <= hi
            n_ge, n_le = int(np.count_nonzero(ge)), int(np.count_nonzero(le))
            np.logical_and(ge, le, out=ge)
            inside.append(p[ge])
            if n_ge + n_le - inside[-1].size != p.size:  # a value neither ≥ lo nor ≤ hi: NaN
                break
            below += p.size - n_ge
        else:
            mid = np.concatenate(inside)
            a, b = lo_k - below, hi_k - below
            if a >= 0 and b < mid.size:
                mid.partition([a, b] if a != b else a)
                return float(np.mean(mid[a:b + 1]))
    return float(np.median(np.concatenate(parts)))


def _depth_stats(errs: list[F64], sig: list[F64], sig_d: list[F64],
                 true_z: list[F64] | None = None,
                 sigma_medians: tuple[float, float] | None = None) -> dict[str, float]:
    """Depth error of dense points against the true depth of their reference frame.

    With ``true_z`` (each cloud's true depths, the same points as ``errs``) also a
    DIAGNOSTIC that is not the issue's measure: the ratio to the eq. 5.3 σ_z after each
    pair's common-mode scale (median estimated/true depth of the pair) is divided out —
    how much of the error is the flight's scale, which images cannot observe (the scale
    of a pair's baseline comes from the drifting priors). ``sigma_medians``: the medians
    of the concatenated ``sig`` and ``sig_d`` when the caller has them already.

    A ×2 flight has ~8 M points: the figures are those of the concatenated arrays, but
    the medians are :func:`median_of_parts`' and one buffer holds |error| and then the
    diagnostic's errors (every fresh array of that size costs as much as a median)."""
    if not errs:
        return {}
    a = np.concatenate(errs)
    n, mean_e = int(a.size), float(a.mean())
    np.abs(a, out=a)
    # shares within σ: counts per cloud (exact integers) over the total
    within = within_d = 0
    o = 0
    for s_i, sd_i in zip(sig, sig_d, strict=True):
        ai = a[o:o + len(s_i)]
        within += int(np.count_nonzero(ai <= s_i))
        within_d += int(np.count_nonzero(ai <= sd_i))
        o += len(s_i)
    m_a = median_of_parts([a])
    if sigma_medians is None:
        m_s, m_sd = median_of_parts(sig), median_of_parts(sig_d)
    else:
        m_s, m_sd = sigma_medians
    out = {"n_points": n, "median_abs_error_m": m_a, "mean_error_m": mean_e,
           "median_sigma_z_m": m_s, "median_sigma_z_disparity_m": m_sd,
           "ratio_median_error_to_sigma": m_a / m_s,
           "ratio_median_error_to_sigma_disparity": m_a / m_sd,
           "share_within_sigma": within / n, "share_within_sigma_disparity": within_d / n}
    if true_z is not None:
        scales = []
        o = 0
        ratio = np.empty(max(len(tz) for tz in true_z))  # (e + z) / z, pair after pair
        for ei, tz in zip(errs, true_z, strict=True):
            if not len(tz):
                continue
            u = ei + tz
            sc = median_of_parts([np.divide(u, tz, out=ratio[:len(tz)])])
            scales.append(sc)
            # |(e + z) / scale − z| into the buffer
            np.divide(u, sc, out=u)
            np.subtract(u, tz, out=u)
            np.abs(u, out=a[o:o + len(u)])
            o += len(u)
        out["pair_scale_error_median_abs"] = float(np.median(np.abs(np.array(scales) - 1.0)))
        out["diagnostic_ratio_to_sigma_disparity_pair_scale_removed"] = float(
            median_of_parts([a[:o]]) / m_sd)
    return out


def _dense_figures(ds: Dataset, clouds: list[tuple[int, Any]], plans: list[Any],
                   timer: StageTimer) -> dict[str, Any]:
    """The dense clouds' figures for the report: the σ_z medians of the sfm summary and,
    with true depth, the depth error (:func:`_depth_stats`); ``clouds``: (keyframe index,
    DenseResult) of the SfM, ``plans``: its pair plans. Reads the clouds, changes nothing."""
    from lorna_geo.sfm.dense import true_depth_at

    out: dict[str, Any] = {}
    with timer("dense_figures"):
        if not clouds:
            return out
        sigma_medians = (median_of_parts([d.sigma_z for _, d in clouds]),
                         median_of_parts([d.sigma_z_disparity for _, d in clouds]))
        out["median_sigma_z_m"], out["median_sigma_z_disparity_m"] = sigma_medians
        if not ds.has_true_depth:
            return out
        errs, sig, sig_d, tzs = [], [], [], []
        every_point = True  # then the σ medians are the sfm summary's
        for idx, d in clouds:
            plan = next(p for p in plans if p.index == idx)
            ref = idx if d.ref == 0 else plan.pair_index
            # one lookup of the truth for the errors and both σ_z (with / without pose)
            tz, ok = true_depth_at(d, ds.camera, ds.load_depth(ref, true=True))
            if ok.all():  # the usual case: no gathers over the pair's ~1 M points
                errs.append(d.points_cam[:, 2] - tz)
                tzs.append(tz)
                sig.append(d.sigma_z)
                sig_d.append(d.sigma_z_disparity)
            else:
                every_point = False
                errs.append(d.points_cam[ok, 2] - tz[ok])
                tzs.append(tz[ok])
                sig.append(d.sigma_z[ok])
                sig_d.append(d.sigma_z_disparity[ok])
        out["depth_error"] = _depth_stats(errs, sig, sig_d, tzs,
                                          sigma_medians if every_point else None)
    return out
