"""The landing map's candidate sites (DESIGN §7): the distance transform (metres to the
nearest unsafe cell), non-maximum suppression of its peaks, and the mean shift that moves
each peak by roughness, uncertainty and size. Kernels kept bit for bit: the distance
transform's output buffer sits at a fixed address alignment, the mean shift sums
pairwise in a fixed order (``lorna_geo.lsd.detect`` composes them).
"""

from __future__ import annotations

import threading

import cv2
import numpy as np
from numba import njit
from numpy.typing import NDArray

from lorna_geo.lsd.hazards import _scratch
from lorna_geo.lsd.hazards_dilate import _copy, _max2, _max3


def _distance_m(safe: NDArray[np.bool_], res: float) -> NDArray[np.float32]:
    """Exact Euclidean distance (m) from each cell centre to the nearest unsafe cell centre;
    the outside of the grid counts as unsafe.

    OpenCV's precise transform rounds its last float32 bit differently depending on where
    the output buffer lies (its SIMD rows start on other boundaries), so the output goes
    into a buffer at one fixed address alignment: the same map gives the same bits in
    every run (ties in the non-maximum suppression, and so the sites, are reproducible)."""
    H, W = safe.shape
    padded, d = _dt_buffers((H + 2, W + 2))
    padded[1:-1, 1:-1] = safe
    cv2.distanceTransform(padded, cv2.DIST_L2, cv2.DIST_MASK_PRECISE, dst=d)
    return np.multiply(d[1:-1, 1:-1], np.float32(res), out=np.empty((H, W), np.float32))


_DT_ALIGN = 64   # the transform's results repeat with the address modulo 32 bytes
_DT_OFFSET = 16  # the offset of a large fresh allocation (malloc'd pages + 16)


_dt_local = threading.local()


def _dt_buffers(shape: tuple[int, int]) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
    """Per-thread work buffers of the transform, kept between calls (fresh pages cost a
    fault each): the input (zero border) and the output, whose data start _DT_OFFSET bytes
    past a _DT_ALIGN-byte boundary."""
    got = getattr(_dt_local, "bufs", None)
    if got is None or got[0].shape != shape:
        n = shape[0] * shape[1]
        raw = np.empty(4 * n + _DT_ALIGN, np.uint8)
        start = (_DT_OFFSET - raw.ctypes.data) % _DT_ALIGN
        got = (np.zeros(shape, np.uint8), raw[start:start + 4 * n].view(np.float32).reshape(shape))
        _dt_local.bufs = got
    return got


def release_dt_buffers() -> None:
    """Drop this thread's distance-transform buffers."""
    _dt_local.bufs = None


def _nms(dist: NDArray[np.float32], res: float, radius_m: float, min_size_m: float,
         n_keep: int) -> list[tuple[int, int]]:
    """Local maxima of the distance map, greedily at least ``radius_m`` apart, largest first."""
    w = max(1, int(round(radius_m / res)))
    # (cells ≥ every cell of their (2w+1)² window: as dist ≥ cv2.dilate(dist, that box),
    # maxima being exact; the row maxima live in a work array)
    rowmax = _scratch("nms_rowmax", dist.shape, np.float32)
    idx = _scratch("nms_peaks", dist.size, np.int64)
    n = _box_peaks(dist, w, np.float32(min_size_m), rowmax, idx)
    flat = idx[:n]  # (row-major, like np.flatnonzero of the peak mask)
    if flat.size == 0:
        return []
    ii, jj = np.divmod(flat, dist.shape[1])
    order = np.argsort(-dist[ii, jj], kind="stable")[: max(50 * n_keep, 2000)]
    ii, jj = ii[order], jj[order]
    kept: list[tuple[int, int]] = []
    ki = np.empty(0)
    kj = np.empty(0)
    r2 = (radius_m / res) ** 2
    for i, j in zip(ii, jj, strict=True):
        if ki.size and np.min((ki - i) ** 2 + (kj - j) ** 2) < r2:
            continue
        kept.append((int(i), int(j)))
        ki = np.append(ki, i)
        kj = np.append(kj, j)
        if len(kept) >= n_keep:
            break
    return kept


@njit(cache=True, nogil=True)
def _box_peaks(dist, w, min_size, rowmax, idx):  # noqa: ANN001, ANN201
    """Flat indices (ascending, into ``idx``; returns their number) of the cells with
    dist > 0, dist ≥ ``min_size`` and dist ≥ the maximum of ``dist`` over the centred
    (2w+1) × (2w+1) box inside the grid: the row maxima of width 2w + 1 by doubling
    (into ``rowmax``), then per candidate the rows of its box until one holds a larger
    value. The same comparisons of the same floats as against a box dilation."""
    H, W = dist.shape
    zero = np.float32(0.0)
    ninf = np.float32(-np.inf)
    P = w
    L = W + 2 * P
    a = np.empty(L, np.float32)
    b = np.empty(L, np.float32)
    Wu = np.uint64(W)
    for i in range(H):
        # the row padded with -inf (in a), its half-width-1 maxima, then the half-width c
        # doubled (at most to w) until it is w, ping-ponging between a and b; the maxima
        # of half-width c are valid for x in [c, L - c)
        x_, y_ = a, b
        x_[:P] = ninf
        x_[P + W:] = ninf
        _copy(x_[P:P + W], dist[i], Wu)
        _max3(y_[1:L - 1], x_[:L - 2], x_[1:L - 1], x_[2:], np.uint64(L - 2))
        c = 1
        while c < w:
            sh = min(c, w - c)
            _max2(x_[c + sh:L - c - sh], y_[c:], y_[c + 2 * sh:], np.uint64(L - 2 * (c + sh)))
            x_, y_ = y_, x_
            c += sh
        _copy(rowmax[i], y_[P:P + W], Wu)
    n = 0
    flag = np.empty(W, np.uint8)
    for i in range(H):
        i0 = max(0, i - w)
        i1 = min(H, i + w + 1)
        own = rowmax[i]
        src = dist[i]
        for x in range(Wu):  # (vectorised: most cells fail on their own row)
            d = src[x]
            flag[x] = (d > zero) & (d >= min_size) & (own[x] <= d)
        for j in range(W):
            if not flag[j]:
                continue
            d = src[j]
            peak = True
            for r in range(i0, i1):
                if rowmax[r, j] > d:
                    peak = False
                    break
            if peak:
                idx[n] = i * W + j
                n += 1
    return n


@njit(cache=True, nogil=True, inline="always")
def _weight(r, d, u, rlim, dmax, umax, use_unc):  # noqa: ANN001, ANN202
    """Mean-shift weight of a cell (room, low roughness, low uncertainty) in float32, as
    numpy's (d / dmax) · clip(1 − max(nan_to_num(r, nan=rlim), 0) / rlim, 0, 1)
    [· clip(1 − u / umax, 0, 1)] (clip NaN-propagating, the bound on ties)."""
    fmax = np.float32(3.4028234663852886e38)
    one = np.float32(1.0)
    zero = np.float32(0.0)
    if r != r:
        r = rlim
    elif r > fmax:
        r = fmax
    elif r < -fmax:
        r = -fmax
    r = r if r >= zero else zero
    f = one - r / rlim
    if f == f:
        f = f if f > zero else zero
        f = f if f < one else one
    wt = (d / dmax) * f
    if use_unc:
        g = one - u / umax
        if g == g:
            g = g if g > zero else zero
            g = g if g < one else one
        wt = wt * g
    return wt


@njit(cache=True, nogil=True)
def _weights_tile(rough, dist, unc, rlim, dmax, umax, use_unc, out):  # noqa: ANN001, ANN201
    """:func:`_weight` of every cell of a tile."""
    for i in range(rough.shape[0]):
        for j in range(rough.shape[1]):
            out[i, j] = _weight(rough[i, j], dist[i, j], unc[i, j], rlim, dmax, umax, use_unc)


@njit(cache=True, nogil=True, inline="always")
def _pairwise_block(a, lo, n, zero):  # noqa: ANN001, ANN202
    """numpy's pairwise sum of a block of n ≤ 128 (8 running sums, then the tail)."""
    if n < 8:
        res = zero
        for k in range(n):
            res += a[lo + k]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    k = 8
    while k < n - n % 8:
        r0 += a[lo + k]
        r1 += a[lo + k + 1]
        r2 += a[lo + k + 2]
        r3 += a[lo + k + 3]
        r4 += a[lo + k + 4]
        r5 += a[lo + k + 5]
        r6 += a[lo + k + 6]
        r7 += a[lo + k + 7]
        k += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while k < n:
        res += a[lo + k]
        k += 1
    return res


@njit(cache=True, nogil=True)
def _pairwise(a, n):  # noqa: ANN001, ANN202
    """numpy's pairwise sum of a[:n] in a's dtype (blocks of ≤ 128 by :func:`_pairwise_block`,
    larger ranges halved at a multiple of 8, the halves' sums added), so ``np.sum`` of a
    contiguous array is 0 + this, bit for bit. Iterative: numba cannot cache a recursive
    function."""
    zero = a.dtype.type(0)
    los = np.empty(64, np.int64)
    ns = np.empty(64, np.int64)
    st = np.zeros(64, np.uint8)
    vals = np.empty(64, a.dtype)
    sp, vp = 1, 0
    los[0], ns[0], st[0] = 0, n, 0
    while sp > 0:
        lo, m = los[sp - 1], ns[sp - 1]
        if m <= 128:
            sp -= 1
            vals[vp] = _pairwise_block(a, lo, m, zero)
            vp += 1
        elif st[sp - 1] == 0:
            st[sp - 1] = 1
            h = m // 2
            h -= h % 8
            los[sp], ns[sp], st[sp] = lo + h, m - h, 0  # (the right half, taken second)
            los[sp + 1], ns[sp + 1], st[sp + 1] = lo, h, 0
            sp += 2
        else:
            sp -= 1
            vals[vp - 2] = vals[vp - 2] + vals[vp - 1]
            vp -= 1
    return vals[0]


@njit(cache=True, nogil=True, inline="always")
def _round_even(x):  # noqa: ANN001, ANN202
    """Python's round(x) of a float: the nearest integer, ties to even."""
    f = np.floor(x)
    d = x - f
    k = np.int64(f)
    if d > 0.5 or (d == 0.5 and k % 2 != 0):
        k += 1
    return k


@njit(cache=True, nogil=True)
def _mean_shift_all(cands, safe, dist, rough, unc, rlim, dmax, umax, use_unc, res, factor,  # noqa: ANN001, ANN201
                    iters, out):
    """Refine each candidate (rows of ``cands``, into ``out``) towards the weighted centre
    (:func:`_weight` + 1e-6) of the safe cells within round(max(d, res) · factor / res)
    cells of it, d its distance; a step that would leave the safe area, or not move, ends
    it. The arithmetic of the numpy formulation: the radius in float32 when d ≥ res
    (numpy scalars with Python floats), else float64; the weight sum in float32 and the
    moments in float64, both numpy's pairwise sums over the window in row order; Python's
    rounding. So the same cells."""
    H, W = safe.shape
    eps = np.float32(1e-6)
    res32 = np.float32(res)
    fac32 = np.float32(factor)
    # the weights, computed once per 64 × 64 tile that a window reaches (windows overlap)
    T = 64
    wmap = np.empty((H, W), np.float32)
    done = np.zeros((-(-H // T), -(-W // T)), np.bool_)
    cap = 0
    wt = np.empty(0, np.float32)
    my = np.empty(0, np.float64)
    mx = np.empty(0, np.float64)
    for c in range(cands.shape[0]):
        i, j = cands[c, 0], cands[c, 1]
        for _ in range(iters):
            d = dist[i, j]
            v = res * factor / res if res32 > d else np.float64((d * fac32) / res32)
            w = max(1, _round_even(v))
            i0, i1 = max(0, i - w), min(H, i + w + 1)
            j0, j1 = max(0, j - w), min(W, j + w + 1)
            n = (i1 - i0) * (j1 - j0)
            if n > cap:
                cap = n
                wt = np.empty(cap, np.float32)
                my = np.empty(cap, np.float64)
                mx = np.empty(cap, np.float64)
            for ti in range(i0 // T, (i1 - 1) // T + 1):
                for tj in range(j0 // T, (j1 - 1) // T + 1):
                    if not done[ti, tj]:
                        done[ti, tj] = True
                        r0, q0 = ti * T, tj * T
                        _weights_tile(rough[r0:r0 + T, q0:q0 + T], dist[r0:r0 + T, q0:q0 + T],
                                      unc[r0:r0 + T, q0:q0 + T], rlim, dmax, umax, use_unc,
                                      wmap[r0:r0 + T, q0:q0 + T])
            any_in = False
            nw = j1 - j0
            nwu = np.uint64(nw)
            zero32 = np.float32(0.0)
            for r in range(i0, i1):
                # the circle's columns on this row: (q − j)² ≤ w² − (r − i)²
                rem = w * w - (r - i) * (r - i)
                h = np.int64(np.sqrt(np.float64(rem)))
                while h * h > rem:
                    h -= 1
                while (h + 1) * (h + 1) <= rem:
                    h += 1
                qa, qb = max(j0, j - h), min(j1, j + h + 1)
                row = wt[(r - i0) * nw:(r - i0 + 1) * nw]
                for x in range(nwu):
                    row[x] = zero32
                sr, wr = safe[r], wmap[r]
                for q in range(qa, qb):
                    if sr[q]:
                        any_in = True
                        row[q - j0] = wr[q] + eps
                yr = my[(r - i0) * nw:(r - i0 + 1) * nw]
                xr = mx[(r - i0) * nw:(r - i0 + 1) * nw]
                fr = np.float64(r)
                for x in range(nwu):
                    v = np.float64(row[x])
                    yr[x] = v * fr
                    xr[x] = v * np.float64(j0 + np.int64(x))
            if not any_in:
                break
            tot = np.float64(np.float32(0.0) + _pairwise(wt, n))
            ni = _round_even((0.0 + _pairwise(my, n)) / tot)
            nj = _round_even((0.0 + _pairwise(mx, n)) / tot)
            if not safe[ni, nj] or (ni == i and nj == j):
                break
            i, j = ni, nj
        out[c, 0] = i
        out[c, 1] = j
