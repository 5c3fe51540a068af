"""Grey dilations of the hazard maps: centred disk kernels as chains of rectangle
dilations (:func:`_disk_dilate`), the top-left box maxima of the piece tree
(:func:`_box_maxima`) and the dilation that also tells where the maximum is
(:func:`_argmax_dilate`). Maxima are exact, so every formulation gives the same bits."""

from __future__ import annotations

import functools

import cv2
import numpy as np
from numba import njit, types
from numba.extending import intrinsic
from numpy.typing import NDArray

from lorna_geo.lsd._work import _NEG, _fma32, _scratch


def _kernel(di: NDArray[np.int64], dj: NDArray[np.int64], m: int,
            weights: NDArray[np.floating] | None = None, dtype: type = np.float32) -> NDArray:
    k = np.zeros((2 * m + 1, 2 * m + 1), dtype=dtype)
    k[di + m, dj + m] = 1 if weights is None else weights
    return k


def _disk_dilate(img: NDArray, kernel: NDArray[np.uint8], border: float) -> NDArray:
    """Grey dilation of ``img`` with a centred kernel (cv2.dilate, constant border), as
    the maximum of centred rectangle dilations when the kernel is a union of them (a
    lattice disk is: row half-widths fall off from the centre) — the same maximum over
    the same cells, for a fraction of the cost of a non-rectangular kernel.

    The rectangles (a_k, b_k) (half height, half width; a up as b goes down) are done as
    one chain of row dilations h_b (each the last one widened) and one nest of column
    dilations, since dilation distributes over the maximum:
    max_k V_{a_k}(h_{b_k}) = V_{a_1}(h_{b_1} ∨ V_{a_2 − a_1}(h_{b_2} ∨ …)). Max is exact,
    so this equals the direct union. The intermediate maps live in this thread's work
    arrays (:func:`_scratch`); the result is a new C-ordered array."""
    rects = _centred_rects(kernel.tobytes(), kernel.shape[0], kernel.shape[1])
    bc = dict(borderType=cv2.BORDER_CONSTANT, borderValue=border)
    if rects is None:
        return cv2.dilate(img, kernel, **bc)
    if img.ndim == 2 and img.dtype in _RING_TYPES:
        widths, steps, slot = _ring_plan(kernel.tobytes(), kernel.shape[0], kernel.shape[1])
        out = np.empty(img.shape, img.dtype)
        _disk_max(np.ascontiguousarray(img), img.dtype.type(border), widths, steps, slot, out)
        return out
    by_a = sorted(rects)               # a ascending, so b descending
    rows: dict[int, NDArray] = {}
    cur, wid = img, 0
    for b in sorted({b for _, b in rects}):
        if b > wid:
            cur = cv2.dilate(cur, np.ones((1, 2 * (b - wid) + 1), np.uint8),
                             dst=_scratch(f"dd_row{len(rows)}", img.shape, img.dtype), **bc)
            wid = b
        rows[b] = cur
    a_in, b_in = by_a[-1]
    out = rows[b_in]
    steps = list(reversed(by_a[:-1]))
    final: NDArray | None = None
    for s, (a, b) in enumerate(steps):
        last = s == len(steps) - 1 and a == 0
        dst = np.empty(img.shape, img.dtype) if last else _scratch(f"dd_col{s % 2}", img.shape, img.dtype)
        out = cv2.dilate(out, np.ones((2 * (a_in - a) + 1, 1), np.uint8), dst=dst, **bc)
        np.maximum(out, rows[b], out=out)
        a_in = a
        if last:
            final = out
    if a_in > 0:
        final = cv2.dilate(out, np.ones((2 * a_in + 1, 1), np.uint8),
                           dst=np.empty(img.shape, img.dtype), **bc)
    return final if final is not None else out.copy()


def _width_plan(half: tuple[int, ...]) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """Row-maximum widths for :func:`_disk_max`: (widths, steps, width slot per kernel row).
    Width slot 0 is half-width 0 (the row itself); a step (dst, src, shift) makes the
    half-width w_dst = w_src + shift map as max(R_src[x − shift], R_src[x + shift]), which
    covers [x − w_dst, x + w_dst] when shift ≤ w_src (half-width 1 is three-wide from the
    row). Helper widths double until the needed ones are reachable."""
    need = sorted({h for h in half if h >= 0})
    widths = [0]
    steps: list[tuple[int, int, int]] = []
    for b in need:
        while b not in widths:
            p = max(widths)
            nb = 1 if p == 0 else min(b, 2 * p)
            steps.append((len(widths), widths.index(p), nb - p))
            widths.append(nb)
    slot = [widths.index(h) if h >= 0 else -1 for h in half]
    return (np.array(widths, np.int64), np.array(steps, np.int64).reshape(-1, 3), np.array(slot, np.int64))


@njit(cache=True, nogil=True)
def _disk_max(img, border, widths, steps, slot, out):  # noqa: ANN001, ANN201
    """Grey dilation of ``img`` (H, W) with a centred kernel whose row dy (= −m … m) is
    the run of half-width ``widths[slot[dy + m]]`` about the centre column (none where the
    slot is −1), cells outside the grid holding ``border``; into ``out`` (H, W). Per input
    row the row maxima of every width (``steps``, :func:`_width_plan`) go to a ring of the
    last 2m + 1 rows, then each output row is the maximum of its kernel rows' maxima: the
    maximum over the same cells as the direct dilation, so the same bits (no NaN in
    ``img``), in cache instead of one full-grid pass per rectangle."""
    H, W = img.shape
    K = slot.size
    m = K // 2
    nw = widths.size
    P = int(widths.max())
    L = W + 2 * P
    ring = np.empty((K, nw, L), img.dtype)
    pend = np.empty((4, 2), np.int64)  # kernel rows waiting to be maxed into the output row
    Wu = np.uint64(W)
    for r in range(H + m):
        if r < H:
            s = r % K
            row = ring[s, 0]
            _fill(row[:P], border)
            _fill(row[P + W:], border)
            _copy(row[P:P + W], img[r], Wu)
            for k in range(steps.shape[0]):
                d, q, sh = steps[k, 0], steps[k, 1], steps[k, 2]
                wd = widths[d]
                a = ring[s, q]
                # R_w is defined where its window lies in the padded row: x ∈ [w, L − w)
                n = np.uint64(L - 2 * wd)
                dst = ring[s, d, wd:L - wd]
                if widths[q] == 0:
                    _max3(dst, a[wd - 1:], a[wd:], a[wd + 1:], n)
                else:
                    _max2(dst, a[wd - sh:], a[wd + sh:], n)
        y = r - m
        if y < 0:
            continue
        o = out[y]
        first = True
        # (kernel rows inside the grid four at a time in one loop: the same maxima in the
        # same order as one pass per row, without re-reading and re-writing o for each)
        npend = 0
        for dy in range(-m, m + 1):
            w_slot = slot[dy + m]
            if w_slot < 0:
                continue
            yy = y + dy
            if yy < 0 or yy >= H:
                if first:
                    _fill(o, border)
                else:
                    if npend:
                        _flush_rows(o, ring, pend, npend, P, Wu)
                        npend = 0
                    _max_scalar(o, border, Wu)
            elif first:
                _copy(o, ring[yy % K, w_slot, P:P + W], Wu)
            else:
                pend[npend, 0] = yy % K
                pend[npend, 1] = w_slot
                npend += 1
                if npend == 4:
                    _flush_rows(o, ring, pend, 4, P, Wu)
                    npend = 0
            first = False
        if npend:
            _flush_rows(o, ring, pend, npend, P, Wu)


@njit(cache=True, nogil=True, inline="always")
def _flush_rows(o, ring, pend, npend, P, Wu):  # noqa: ANN001, ANN202
    """o = max(…max(max(o, r_1), r_2)…, r_npend) over the ring rows ``pend[:npend]``
    (ring index, width slot), in that order, in one loop over the row."""
    W = np.int64(Wu)
    a = ring[pend[0, 0], pend[0, 1], P:P + W]
    if npend == 1:
        _max2(o, o, a, Wu)
        return
    b = ring[pend[1, 0], pend[1, 1], P:P + W]
    if npend == 2:
        for x in range(Wu):
            u = o[x]
            v = a[x]
            u = u if u > v else v
            v = b[x]
            o[x] = u if u > v else v
        return
    c = ring[pend[2, 0], pend[2, 1], P:P + W]
    if npend == 3:
        for x in range(Wu):
            u = o[x]
            v = a[x]
            u = u if u > v else v
            v = b[x]
            u = u if u > v else v
            v = c[x]
            o[x] = u if u > v else v
        return
    d = ring[pend[3, 0], pend[3, 1], P:P + W]
    for x in range(Wu):
        u = o[x]
        v = a[x]
        u = u if u > v else v
        v = b[x]
        u = u if u > v else v
        v = c[x]
        u = u if u > v else v
        v = d[x]
        o[x] = u if u > v else v


@njit(cache=True, nogil=True, inline="always")
def _fill(dst, v):  # noqa: ANN001, ANN202
    for x in range(np.uint64(dst.size)):
        dst[x] = v


@njit(cache=True, nogil=True, inline="always")
def _copy(dst, a, n):  # noqa: ANN001, ANN202
    for x in range(n):  # (n unsigned: no negative-index checks, so the loop vectorises)
        dst[x] = a[x]


@njit(cache=True, nogil=True, inline="always")
def _max2(dst, a, b, n):  # noqa: ANN001, ANN202
    for x in range(n):
        u = a[x]
        v = b[x]
        dst[x] = u if u > v else v


@njit(cache=True, nogil=True, inline="always")
def _max3(dst, a, b, c, n):  # noqa: ANN001, ANN202
    for x in range(n):
        u = a[x]
        v = b[x]
        u = u if u > v else v
        v = c[x]
        dst[x] = u if u > v else v


@njit(cache=True, nogil=True, inline="always")
def _max_scalar(dst, v, n):  # noqa: ANN001, ANN202
    for x in range(n):
        u = dst[x]
        dst[x] = u if u > v else v


_RING_TYPES = (np.dtype(np.float32), np.dtype(np.int32), np.dtype(np.uint8))


@functools.lru_cache(maxsize=16)
def _ring_plan(kb: bytes, kh: int, kw: int) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """:func:`_width_plan` of a kernel of centred rows (read-only arrays)."""
    k = np.frombuffer(kb, dtype=np.uint8).reshape(kh, kw) != 0
    n = kw // 2
    half = tuple(int(np.flatnonzero(r)[-1]) - n if r.any() else -1 for r in k)
    plan = _width_plan(half)
    for x in plan:
        x.setflags(write=False)
    return plan


@functools.lru_cache(maxsize=16)
def _centred_rects(kb: bytes, kh: int, kw: int) -> tuple[tuple[int, int], ...] | None:
    """Half sizes (a, b) of centred rectangles whose union is the kernel, or None when it
    is not such a union (or is even-sized)."""
    k = np.frombuffer(kb, dtype=np.uint8).reshape(kh, kw) != 0
    if kh % 2 == 0 or kw % 2 == 0 or not k.any():
        return None
    m, n = kh // 2, kw // 2
    half = np.full(kh, -1)
    for i in range(kh):
        js = np.flatnonzero(k[i])
        if js.size:
            if js.size != js[-1] - js[0] + 1 or js[0] - n != -(js[-1] - n):
                return None  # not a symmetric run about the centre column
            half[i] = js[-1] - n
    ii = np.abs(np.arange(kh) - m)
    for i in range(kh):  # half-widths must not grow away from the centre row, symmetrically
        if half[i] != half[kh - 1 - i] or (ii[i] > 0 and half[i] > half[i + (1 if i < m else -1)]):
            return None
    rects = []
    for b in sorted({int(v) for v in half if v >= 0}, reverse=True):
        rects.append((int(ii[half >= b].max()), b))
    return tuple(rects)


_Shape = tuple[int, int]


def _box_maxima(hm: NDArray[np.float32], shapes: set[_Shape], scratch: str | None = None
                ) -> tuple[dict[_Shape, NDArray[np.float32]], NDArray[np.float32], dict[_Shape, int]]:
    """For each (h, w) of ``shapes`` the map of the maximum of ``hm`` over the box
    [i, i + h) × [j, j + w) inside the grid (``cv2.dilate`` with a top-left anchor and a
    −inf border, bit for bit: a maximum is exact). A box is the maximum of two overlapping
    boxes of an already made map (h0, w0), h0 ≤ h ≤ 2·h0 and w0 ≤ w ≤ 2·w0 (one shifted
    maximum per axis), the largest such map first; the rest come from the halves. The
    maps are made row by row together (:func:`_box_rows`), so each row's sources are
    still in cache, instead of one pass over the grid per map.

    Returns (maps by shape, the stack (K, H, W) holding every map — slot 0 a copy of
    ``hm`` —, the slot of each shape). ``scratch``: the stack lives in this thread's work
    array of that name (:func:`_scratch`: valid until the next call with the same name),
    else in a new array."""
    order, ops = _box_plan(frozenset(shapes))
    slot = {k: n for n, k in enumerate(order)}
    stack = (np.empty((len(order), *hm.shape), np.float32) if scratch is None
             else _scratch(scratch, (len(order), *hm.shape), np.float32))
    _box_rows(np.ascontiguousarray(hm, dtype=np.float32), ops, stack)
    maps: dict[tuple[int, int], NDArray[np.float32]] = {(1, 1): hm}
    for k in order[1:]:
        maps[k] = stack[slot[k]]
    return maps, stack, slot


@functools.lru_cache(maxsize=16)
def _box_plan(shapes: frozenset[_Shape]) -> tuple[tuple[_Shape, ...], NDArray[np.int64]]:
    """(map shapes in slot order, ops): each op (dst slot, src slot, shift, axis, lag)
    makes a map as the maximum of a made one and itself shifted along an axis; ``lag``:
    the row pass in which :func:`_box_rows` makes row 0 of dst (a row of dst along axis 0
    needs the source rows up to ``shift`` further down)."""
    plan: dict[tuple[int, int], None] = {(1, 1): None}
    grows: list[tuple[_Shape, int, int, _Shape]] = []

    def make(h: int, w: int) -> None:
        if (h, w) in plan:
            return
        base = [k for k in plan if k[0] <= h <= 2 * k[0] and k[1] <= w <= 2 * k[1] and k != (h, w)]
        h0, w0 = max(base, key=lambda k: k[0] * k[1]) if base else ((h + 1) // 2, (w + 1) // 2)
        make(h0, w0)
        src = (h0, w0)
        if w > w0:
            if (h0, w) not in plan:
                grows.append((src, w - w0, 1, (h0, w)))
                plan[(h0, w)] = None
            src = (h0, w)
        if h > h0:
            grows.append((src, h - h0, 0, (h, w)))
        plan[(h, w)] = None

    for kk in sorted(shapes, key=lambda k: k[0] * k[1]):
        make(*kk)
    order: list[_Shape] = [(1, 1)] + [g[3] for g in grows]
    slot = {k: n for n, k in enumerate(order)}
    lag = {(1, 1): 0}
    ops = []
    for src, sh, axis, dst in grows:
        lag[dst] = lag[src] + (sh if axis == 0 else 0)
        ops.append((slot[dst], slot[src], sh, axis, lag[dst]))
    arr = np.array(ops, np.int64).reshape(-1, 5)
    arr.setflags(write=False)
    return tuple(order), arr


@njit(cache=True, nogil=True)
def _box_rows(hm, ops, stack):  # noqa: ANN001, ANN201
    """The maps of :func:`_box_plan`'s ops into ``stack`` (slot 0: ``hm``), row by row:
    pass t makes row t − lag of every op's map, its source rows being made in earlier
    passes (or earlier in this one). Per cell the maximum of the same two values, in the
    same operand order, as the whole-map ``np.maximum`` (x > y ? x : y), or the source
    itself where the shifted box leaves the grid."""
    H, W = hm.shape
    Wu = np.uint64(W)
    nlag = 0
    for k in range(ops.shape[0]):
        nlag = max(nlag, ops[k, 4])
    for t in range(H + nlag):
        if t < H:
            _copy(stack[0, t], hm[t], Wu)
        for k in range(ops.shape[0]):
            d, sr, sh, axis, lag = ops[k, 0], ops[k, 1], ops[k, 2], ops[k, 3], ops[k, 4]
            i = t - lag
            if i < 0 or i >= H:
                continue
            src = stack[sr, i]
            dst = stack[d, i]
            if axis == 0:
                if i + sh < H:
                    _max2(dst, src, stack[sr, i + sh], Wu)
                else:
                    _copy(dst, src, Wu)
            else:
                n = max(W - sh, 0)
                _max2(dst, src, src[sh:], np.uint64(n))
                _copy(dst[n:], src[n:], np.uint64(W - n))


def _argmax_dilate(hm: NDArray[np.float32], disk: NDArray[np.uint8], m: int
                   ) -> tuple[NDArray[np.float32], NDArray[np.int32], int, float] | None:
    """Grey dilation with the disk that also tells where the maximum is: heights are
    quantised (q = range / 2^k) and packed with the cell's flat index modulo 2^b into a
    positive float32 bit pattern (ordered like the integer), so one ``cv2.dilate`` gives
    the quantised maximum and a cell holding it (unique in the window as 2^b exceeds the
    span of the window's flat offsets). Returns (an upper bound of the true maximum, < 4.5q
    above it; the packed maxima; b), or None when the window is too large to encode.
    Unknown cells (``_NEG``) never beat a known one. (:func:`_argmax_keys` and
    :func:`_key_bound`, the bound read from the keys.)"""
    enc = _argmax_keys(hm, disk, m)
    if enc is None:
        return None
    Mk, b, q, gamma = enc
    return _key_bound(Mk, b, q, gamma), Mk, b, q


def _argmax_keys(hm: NDArray[np.float32], disk: NDArray[np.uint8], m: int,
                 extremes: tuple[float, float] | None = None
                 ) -> tuple[NDArray[np.int32], int, float, float] | None:
    """The packed maxima of :func:`_argmax_dilate` and how to read the bound from them:
    (keys, b, q, γ), the bound being (keys >> b)·q + γ (:func:`_key_bound`); None when the
    window is too large to encode. ``extremes``: (max, min) of ``hm`` when known."""
    H, W = hm.shape
    b = int(2 * (m * W + m)).bit_length()
    kbits = 30 - b
    if kbits < 10:
        return None
    hi, lo = extremes if extremes is not None else (float(hm.max()), float(hm.min()))
    if hi <= _NEG / 2:
        return None
    unknown = lo <= _NEG / 2
    if unknown:
        lo = float(hm[hm > np.float32(_NEG / 2)].min())
    top = max(abs(lo), abs(hi))
    # ≥ 8 float32 ulps, so that rounding in the packing stays inside the 2-quanta margin
    q = max((hi - lo) / float(1 << kbits) * (1 + 1e-6), 8 * float(np.spacing(np.float32(top))), 1e-30)
    key = _scratch("am_key", hm.shape, np.int32)
    _pack_keys(hm.ravel(), np.float32(1.0 / q), np.float32(-lo / q), unknown, b, key.ravel())
    Mk = _disk_dilate(key.view(np.float32), disk, 0.0).view(np.int32)
    return Mk, b, q, lo + q * (2.5 - (1 << (23 - b)))


def _key_bound(Mk: NDArray[np.int32], b: int, q: float, gamma: float) -> NDArray[np.float32]:
    """The upper bound (Mk >> b)·q + γ of :func:`_argmax_keys`' maxima (``cv2.addWeighted``,
    whose arithmetic :func:`_key_bound_at` repeats cell by cell)."""
    hq = np.right_shift(Mk, b, out=_scratch("am_hq", Mk.shape, np.int32))
    return cv2.addWeighted(hq, q, hq, 0.0, gamma, dtype=cv2.CV_32F)


@intrinsic
def _fma64(typingctx, x, y, z):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
    """float64 x·y + z rounded once (LLVM ``fma``)."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):  # noqa: ANN001, ANN202
        return builder.fma(args[0], args[1], args[2])

    return sig, codegen


@njit(cache=True, nogil=True, inline="always")
def _key_bound_at(key, b, q, gamma):  # noqa: ANN001, ANN202
    """One cell of :func:`_key_bound`, ``cv2.addWeighted(hq, q, hq, 0, γ)`` of the int32
    hq = key >> b into float32, as (fused, plain): OpenCV evaluates it in float64, in its
    SIMD loop with fused multiply-adds, fma(hq, q, fma(hq, 0, γ)), in its scalar loop (short
    rows, tails) as (hq·q + hq·0) + γ, then rounds to float32. Where the two agree that is
    the value whichever loop made it; they differ only where the float64 results straddle
    a float32 rounding boundary (about 2^-29 of the cells) or cancel to near 0."""
    x = np.float64(key >> b)
    fused = np.float32(_fma64(x, q, _fma64(x, 0.0, gamma)))
    plain = np.float32(x * q + x * 0.0 + gamma)
    return fused, plain


@njit(cache=True, nogil=True)
def _pack_keys(hm, alpha, gamma, unknown, b, key):  # noqa: ANN001, ANN201
    """The argmax keys of :func:`_argmax_dilate`: the height quantised (x = hm·α + γ rounded
    once, :func:`_fma32`; unknown cells 0, the lowest key; truncated)
    shifted by b bits, plus the flat index modulo 2^b, plus 2^23 (the packed keys stay
    normal floats)."""
    low = np.int64((1 << b) - 1)
    zero = np.float32(0.0)
    for k in range(hm.size):
        x = _fma32(hm[k], alpha, gamma)
        if unknown and not (x >= zero):
            x = zero
        key[k] = np.int32((np.int32(x) << b) + ((k & low) + (1 << 23)))
