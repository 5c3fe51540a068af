"""The roughness branch and bound over the piece tree of :mod:`hazards_tree`: level 0
over the whole grid (:func:`_level0_cells`), the optional sector level
(:func:`_sector_level`) and the levels ≥ 1 on the cells left undecided
(:func:`_bnb_cells`), driven by :func:`_clearance`."""

from __future__ import annotations

import functools

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.cpython.unsafe.numbers import trailing_zeros
from numba.extending import intrinsic
from numpy.typing import NDArray

from lorna_geo.lsd._work import _fma32, _max_sel, _scratch
from lorna_geo.lsd.hazards_dilate import _key_bound_at
from lorna_geo.lsd.hazards_tree import _DiskBlocks


@functools.lru_cache(maxsize=4)
def _offset_lut(W: int, m: int, b: int, res: float) -> tuple[int, NDArray[np.float32], NDArray[np.float32]]:
    """(o_max, dx, dy): metres of the flat offset o (|o| ≤ o_max = mW + m) at o + o_max."""
    omax = m * W + m
    o = np.arange(-omax, omax + 1, dtype=np.int64)
    d_i = np.floor_divide(o + W // 2, W)
    d_j = o - d_i * W
    return omax, (d_j * res).astype(np.float32), (d_i * res).astype(np.float32)


def _clearance(blocks: _DiskBlocks, a: NDArray[np.float32],
               gx: NDArray[np.float32], gy: NDArray[np.float32], consider: NDArray[np.bool_],
               limit: float, band: float, gn: NDArray[np.float32] | None = None
               ) -> tuple[NDArray[np.float32], NDArray[np.bool_], int]:
    """Coarse-to-fine max_d [z(c+d) − plane_c(d)] (see module doc). Cells outside
    ``consider`` keep the level-0 upper bound; ``gn`` = |g| if known. Returns (value, exact
    mask, n cells that reached single-cell pieces).

    Level 0 and the argmax lower bound run in one pass over the grid
    (:func:`_level0_cells`), the levels ≥ 1 then (:func:`_bnb_cells`: level 1 over runs
    of cells, the rest cell by cell) on the cells level 0 left undecided."""
    value = np.empty(a.shape, np.float32)
    vflat = value.ravel()
    exact = np.zeros(a.shape, dtype=bool)
    lo_t, up_t = np.float32(limit + band), np.float32(limit - band)
    above = np.nextafter(lo_t, np.float32(np.inf))
    cap = int(np.count_nonzero(consider))
    ic = _scratch("cells_ic", cap, np.int64)
    # (the level-0 lower bound on the grid, written at the cells of ic only)
    lo0 = _scratch("cells_lo0", a.size, np.float32)
    if blocks.Mbits is None:
        bits, omax, mask, kb, kq, kg = np.empty(0, np.int32), 0, 0, 0, 0.0, 0.0
        dxl = dyl = np.empty(0, np.float32)
        M = blocks.M.ravel()
    else:
        # (the whole-disk bound is read from the keys in the kernel, not made as a map)
        bits = blocks.Mbits.ravel()
        mask = (1 << blocks._pos_bits) - 1
        omax, dxl, dyl = _offset_lut(a.shape[1], blocks.m, blocks._pos_bits, blocks.res)
        kb, kq, kg = blocks._pos_bits, float(blocks.M_q), float(blocks.M_gamma)
        M = np.empty(0, np.float32)
    gnf = (np.hypot(gx, gy) if gn is None else gn).ravel()
    args = (consider.ravel(), a.ravel(), gx.ravel(), gy.ravel())
    tail = (blocks.hm.ravel(), dxl, dyl, omax, mask, np.float32(blocks.M_slack), up_t, lo_t, above, ic, lo0)
    n = _level0_cells(vflat, gnf, np.float32(blocks.rho_all), *args, M, bits, kb, kq, kg, *tail)
    if n < 0:
        # a cell where OpenCV's two ways of rounding the bound differ: its own map then
        n = _level0_cells(vflat, gnf, np.float32(blocks.rho_all), *args, blocks.M.ravel(), bits, kb, kq, kg,
                          *tail)
    ic = ic[:n]
    if blocks.sectors and n:
        sel_s = _sector_level(blocks, ic, a.ravel()[ic], gx.ravel()[ic], gy.ravel()[ic], vflat, up_t, lo_t)
        ic = np.compress(np.isin(ic, sel_s, assume_unique=True), ic)  # (still ascending)
    if ic.size == 0:
        return value, exact, 0
    n_leaf = _refine(blocks, ic, a.ravel(), gx.ravel(), gy.ravel(), lo0, up_t, lo_t, vflat, exact.ravel(),
                     above)
    return value, exact, n_leaf


@njit(cache=True, nogil=True)
def _level0_cells(vflat, gn, rho, consider, a, gx, gy, M, bits, kb, kq, kg, hm, dxl, dyl, omax,  # noqa: ANN001, ANN201
                  mask, slack, up_t, lo_t, above, ic, lo0):
    """Level 0 of the branch and bound at every cell (see :func:`_clearance`): the upper
    bound M − a + |g|ρ into ``vflat``; the cells the whole-disk bounds leave undecided go
    to ``ic`` (ascending) and their lower bound to ``lo0`` (flat over the grid, written
    there only); a cell whose
    lower bound exceeds the limit gets its upper bound raised above the limit. The lower
    bound is the exact value at the disk's highest cell (``bits``: the packed argmax keys,
    :func:`_argmax_dilate`; empty: M − |g|ρ). M: the whole-disk upper bound map, or
    (empty, with ``bits``) read from the keys, (key >> kb)·kq + kg (:func:`_key_bound_at`):
    then −1 is returned, nothing else done, if at a cell the two roundings OpenCV's map
    may have differ (the caller passes the map then). Returns the number of cells written."""
    N = vflat.size
    # Two vectorised passes (few arrays each, so the compiler vectorises them) give every
    # cell's upper bound and whether the whole-disk bounds leave it undecided; the argmax
    # lower bound is then read at those cells only. Same operations per cell as one pass.
    enc = bits.size > 0
    if M.size == 0:
        nd = 0
        for k in range(N):
            mf, mp = _key_bound_at(bits[k], kb, kq, kg)
            nd += mf != mp
            v = mf - a[k]
            vflat[k] = v + gn[k] * rho
        if nd:
            return -1
    else:
        for k in range(N):
            v = M[k] - a[k]
            vflat[k] = v + gn[k] * rho
    flag = np.empty(N, np.uint8)
    for k in range(N):
        rg = gn[k] * rho
        v = vflat[k]
        low = v - rg
        low = low - rg
        low = low - slack
        # (low > lo_t implies value > lo_t: value ≥ low in float arithmetic too)
        flag[k] = np.uint8(v > up_t and low <= lo_t) & consider[k]
    n = 0
    for k in range(N):
        if not flag[k]:
            continue
        v = vflat[k]
        if enc:
            # o + o_max, the offset of p from c shifted to [0, 2 o_max]
            o = (np.int64(bits[k]) - k + omax) & mask
            z = hm[np.uint64(k + o - omax)]  # (unsigned: no negative-index wraparound)
            z = z - gx[k] * dxl[np.uint64(o)]
            z = z - gy[k] * dyl[np.uint64(o)]
        else:
            z = M[k] - gn[k] * rho
        if not (z <= a[k] + lo_t):
            # a cell above the limit: unsafe, whatever the rounding of value
            vflat[k] = above if above > v else v
            continue
        ic[np.uint64(n)] = k
        lo0[np.uint64(k)] = z
        n += 1
    return n


_BNB_CHUNK = 512  # grid cells per level-1 pass at most: its work rows (22 KiB) stay in L1
_BNB_GAP = 8  # a run ends at a larger gap between cells (computing the cells between costs more)
_BNB_GAP_DENSE = 48  # the same for a run that is already _BNB_DENSE cells long
# rows of _bnb_cells' per-cell work array: plane gradient and its magnitudes, the upper and
# lower limits (absolute), cell active at level 2, best lower bound, cold maximum, exact
# maximum, largest level-1 bound
_W_GX, _W_GY, _W_AGX, _W_AGY, _W_TLO, _W_THI, _W_ACT, _W_LOB, _W_CD, _W_EXB, _W_UP1 = range(11)
_W_ROWS = 11
_BNB_DENSE = 24  # level 2 over the whole run from runs this long, else cell by cell


@intrinsic
def _prefetch(typingctx, arr, idx):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
    """Hint that ``arr[idx]`` is read soon (LLVM ``prefetch``, read, keep in all levels):
    no effect on any value, and no fault whatever the index."""
    sig = types.void(arr, idx)

    def codegen(context, builder, signature, args):  # noqa: ANN001, ANN202
        ary = context.make_array(signature.args[0])(context, builder, args[0])
        i8p = ir.IntType(8).as_pointer()
        i32 = ir.IntType(32)
        # (named from the pointer type: p0i8 with typed pointers, p0 with opaque ones)
        fn = builder.module.declare_intrinsic("llvm.prefetch", [i8p],
                                              ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32]))
        ptr = builder.bitcast(builder.gep(ary.data, [args[1]]), i8p)
        builder.call(fn, [ptr, ir.Constant(i32, 0), ir.Constant(i32, 3), ir.Constant(i32, 1)])
        return context.get_dummy_value()

    return sig, codegen


@njit(cache=True, nogil=True, inline="never")
def _prefetch_level2(flat, ic, c0, c1, k0, omin, go, hot, t_key, k_p0, k_p1, p_abs):  # noqa: ANN001, ANN201
    """Before a short run's cells go through levels ≥ 2 one by one (:func:`_bnb_cells`),
    ask for the map values of their hot blocks' pieces, which lie on up to 2m + 1 rows
    of several maps each (a cell at a time, each read waited for the memory in turn).
    Its own function: inside the kernel the hint's code made the compiler's other loops
    slower."""
    for c in range(c0, c1):
        k = ic[c]
        q = np.uint64(k - k0)
        if not go[q]:
            continue
        i0 = k + omin
        for r in range(t_key.size):
            if hot[r, q]:
                key = t_key[r]
                for p in range(k_p0[key], k_p1[key]):
                    _prefetch(flat, p_abs[p] + i0)


@njit(cache=True, nogil=True, inline="never")
def _prefetch_dense(flat, go, hot, ncu, t_key, k_p0, k_p1, p_abs, base, nc):  # noqa: ANN001, ANN201
    """Before a dense run's level 2 (:func:`_bnb_cells`), ask for the map rows it reads:
    the run's span of every piece of each block hot at one of its cells (each a new
    stretch of a map, on another row: the hardware prefetcher starts late on so many)."""
    for r in range(t_key.size):
        act = 0
        hr = hot[r]
        for q in range(ncu):
            act |= go[q] & hr[q]
        if act == 0:
            continue
        key = t_key[r]
        for p in range(k_p0[key], k_p1[key]):
            o = p_abs[p] + base
            for x in range(0, nc + 15, 16):  # (a 64-byte line holds 16 floats)
                _prefetch(flat, o + x)


@njit(cache=True, nogil=True, inline="never")
def _prefetch_spans(flat, starts, base, nc):  # noqa: ANN001, ANN201
    """Ask for flat[s + base : s + base + nc] for every s of ``starts``."""
    for r in range(starts.size):
        o = starts[r] + base
        for x in range(0, nc + 15, 16):
            _prefetch(flat, o + x)


@njit(cache=True, nogil=True, inline="always")
def _block_bound(t: np.float32, g_x: np.float32, g_y: np.float32, agx: np.float32,
                 agy: np.float32, cx: np.float32, ex: np.float32, cy: np.float32,
                 ey: np.float32) -> np.float32:
    """A level-1 block's upper bound at one cell: its tabled value plus the plane's tilt
    across the block (g·c + |g|·e per axis), rounded step by step in this order."""
    tx = g_x * cx
    tx = tx + agx * ex
    ty = g_y * cy
    ty = ty + agy * ey
    t = t + tx
    return t + ty


@njit(cache=True, nogil=True)
def _bnb_cells(maps, ic, a, gx, gy, lo0, up_t, lo_t, omin,  # noqa: ANN001, ANN202
               t_src, t_off, t_cx, t_ex, t_cy, t_ey, t_key,
               k_p0, k_p1, n_inst, p_src, p_rel, p_ncx, p_ncy, p_ex, p_ey, p_tbx, p_tby, p_child,
               vflat, exact, above):
    """Levels ≥ 1 of the branch and bound (see :func:`_refine`), level by level: each
    level evaluates every hot piece's children; a cell stops when a lower bound exceeds
    the limit or no hot piece is left. Writes the best lower bound, the max upper bound of
    the pieces not refined (cold), the max exact single-cell value and whether single
    cells were reached, per cell, and from them the cell's upper bound into ``vflat`` (the
    level-0 bound where lower) and whether it is exact into ``exact``; returns the number
    of cells that reached single cells. ``ic``: the cells (flat grid indices, ascending),
    whose disk lies inside the grid (reads are not clamped; :func:`_refine` checks).
    ``a``, ``gx``, ``gy`` (the plane) and ``lo0`` (the level-0 lower bound) are flat over
    the grid, read at ``ic`` only (other cells may hold anything). ``maps``: (K, N) map
    stack; maxima keep the running value on ties (as ``np.maximum(acc, x)``).

    Level 1 (the 3 × 3 blocks, every cell) runs over runs of consecutive grid cells (up
    to ``_BNB_CHUNK``, from one cell of ``ic`` to the last one within that span, cut
    where two cells of ``ic`` lie more than ``_BNB_GAP`` apart) with the
    cell innermost, so its map reads are contiguous and the loop is vectorised (cells of
    the span not in ``ic`` are computed and ignored); the levels ≥ 2 then go cell by
    cell from the hot blocks. A frontier entry below level 2 is a hot piece (its index,
    the origin and tilt of its parent): its children's origin and tilt are worked out when
    it is taken up, for hot pieces only, not for every piece evaluated. Every cell sees
    the same operations in the same order as one cell at a time would, so the results are
    the same bits."""
    n = ic.size
    inf = np.float32(np.inf)
    nreach = 0
    nmap = maps.shape[1]
    flat = maps.ravel()
    big = np.float32(1e30)
    zero = np.float32(0.0)
    ninf = np.float32(-np.inf)
    ntop = t_src.size
    cap = ntop + 1  # the frontier holds at most every piece instance of the tree (+1: see below)
    for r in range(ntop):
        cap += n_inst[t_key[r]]
    fk = np.empty(2 * cap, np.int64)
    fb = np.empty(2 * cap, np.int64)
    ft = np.empty(2 * cap, np.float32)
    t_abs = t_src * nmap + t_off + omin  # (read at the cell itself: ≥ 0 for cells of ic)
    p_abs = p_src * nmap + p_rel
    # keys with a single-cell piece: what a level cut short would still have reached
    leafy = np.zeros(k_p0.size, np.bool_)
    for key in range(k_p0.size):
        for p in range(k_p0[key], k_p1[key]):
            leafy[key] = leafy[key] or p_child[p] < 0
    C = _BNB_CHUNK
    # Per-cell work rows of a run in one array at fixed row offsets (_W_*·C): the
    # compiler sees their distances, so the run loops below vectorise (with one array
    # per row it gives up on the many overlap checks)
    wk = np.empty(_W_ROWS * C, np.float32)
    go = np.zeros(C, np.uint8)      # a cell of ic that level 1 leaves undecided
    hot = np.empty((ntop, C), np.uint8)
    # level 2 (the children of the hot blocks) runs over the run too: per level-2 piece
    # (the top keys' pieces come first) whether it is hot at the cell
    n2 = 0
    for r in range(ntop):
        n2 = max(n2, k_p1[t_key[r]])
    hot2 = np.zeros((n2, C), np.uint8)
    # With at most 64 blocks and level-2 pieces, a dense run's per-cell hot sets as bit
    # masks (built over the run, row by row): a cell then takes up its hot pieces only,
    # not every piece of its hot blocks (the same entries: the frontier's order does not
    # change any maximum, nor the stop)
    bits = n2 <= 64 and ntop <= 64
    hb = np.zeros(C, np.uint64)
    tb = np.zeros(C, np.uint64)
    leafy_top = np.uint64(0)
    for r in range(ntop):
        if leafy[t_key[r]]:
            leafy_top |= np.uint64(1) << np.uint64(r)
    blk = np.zeros(max(ntop, 1), np.bool_)
    c0 = 0
    while c0 < n:
        k0 = ic[c0]
        c1 = c0
        while c1 < n and ic[c1] < k0 + C:
            if c1 > c0:
                if ic[c1] <= ic[c1 - 1]:
                    raise ValueError("the cells must be strictly ascending")
                # (a run long enough for the dense level 2 bridges wider gaps)
                if ic[c1] - ic[c1 - 1] > (_BNB_GAP_DENSE if ic[c1 - 1] - k0 >= _BNB_DENSE else _BNB_GAP):
                    break
            c1 += 1
        nc = ic[c1 - 1] - k0 + 1
        ncu = np.uint64(nc)
        _prefetch_spans(flat, t_abs, k0, nc)
        g_xs = gx[k0:k0 + nc]
        g_ys = gy[k0:k0 + nc]
        a_s = a[k0:k0 + nc]
        lo_s = lo0[k0:k0 + nc]
        for q in range(ncu):
            x = g_xs[q]
            y = g_ys[q]
            wk[_W_GX * C + q] = x
            wk[_W_GY * C + q] = y
            wk[_W_AGX * C + q] = abs(x)
            wk[_W_AGY * C + q] = abs(y)
            wk[_W_TLO * C + q] = a_s[q] + up_t
            wk[_W_THI * C + q] = a_s[q] + lo_t
            wk[_W_LOB * C + q] = lo_s[q]
            wk[_W_EXB * C + q] = ninf
        for r in range(ntop):
            src = flat[t_abs[r] + k0:t_abs[r] + k0 + nc]
            cx = t_cx[r]
            exr = t_ex[r]
            cy = t_cy[r]
            eyr = t_ey[r]
            hr = hot[r]
            if r == 0:  # the first block row initialises the maxima the others update
                for q in range(ncu):
                    t = _block_bound(src[q], wk[_W_GX * C + q], wk[_W_GY * C + q], wk[_W_AGX * C + q],
                                     wk[_W_AGY * C + q], cx, exr, cy, eyr)
                    h = t > wk[_W_TLO * C + q]
                    wk[_W_UP1 * C + q] = t
                    wk[_W_CD * C + q] = -big if h else t
                    hr[q] = h
            else:
                for q in range(ncu):
                    t = _block_bound(src[q], wk[_W_GX * C + q], wk[_W_GY * C + q], wk[_W_AGX * C + q],
                                     wk[_W_AGY * C + q], cx, exr, cy, eyr)
                    h = t > wk[_W_TLO * C + q]
                    u = -big if h else t
                    x = wk[_W_UP1 * C + q]
                    wk[_W_UP1 * C + q] = t if t > x else x
                    x = wk[_W_CD * C + q]
                    wk[_W_CD * C + q] = u if u > x else x
                    hr[q] = h
        for q in range(ncu):
            up = wk[_W_UP1 * C + q]
            dec = not (up > wk[_W_TLO * C + q] and wk[_W_LOB * C + q] <= wk[_W_THI * C + q])
            x = wk[_W_CD * C + q]
            wk[_W_CD * C + q] = up if dec else x  # decided at level 1: every block's bound
            go[q] = not dec
        # Level 2 at every cell of the run, masked by its hot blocks (branch-free, so the
        # loop is vectorised; cells not in ic or decided at level 1 are masked out). Per
        # cell the same operations on the same values as one entry at a time, and maxima
        # are exact: the bounds, and so the cell's outcome, are the same (the sequential
        # stop at a lower bound over the limit only skips work whose results are unused).
        dense = nc >= _BNB_DENSE
        if dense:
            _prefetch_dense(flat, go, hot, ncu, t_key, k_p0, k_p1, p_abs, k0 + omin, nc)
        for r in range(ntop if dense else 0):
            hr = hot[r]
            na = 0
            for q in range(ncu):
                x = go[q] & hr[q]
                wk[_W_ACT * C + q] = np.float32(x)
                na += x
            key = t_key[r]
            blk[r] = na > 0
            if na == 0:  # (hot2 of these pieces is read at active cells only)
                continue
            for p in range(k_p0[key], k_p1[key]):
                src = flat[p_abs[p] + k0 + omin:p_abs[p] + k0 + omin + nc]
                ncx = p_ncx[p]
                ncy = p_ncy[p]
                if p_child[p] < 0:  # a single cell: exact
                    for q in range(ncu):
                        t = src[q]
                        t = _fma32(wk[_W_GX * C + q], ncx, t)
                        t = _fma32(wk[_W_GY * C + q], ncy, t)
                        tm = t if wk[_W_ACT * C + q] != zero else ninf
                        x = wk[_W_EXB * C + q]
                        wk[_W_EXB * C + q] = tm if tm > x else x
                        x = wk[_W_LOB * C + q]
                        wk[_W_LOB * C + q] = tm if tm > x else x
                        x = wk[_W_CD * C + q]
                        wk[_W_CD * C + q] = tm if tm > x else x
                    continue
                exp_ = p_ex[p]
                eyp = p_ey[p]
                hp = hot2[p]
                for q in range(ncu):
                    t = src[q]
                    t = _fma32(wk[_W_GX * C + q], ncx, t)
                    t = _fma32(wk[_W_GY * C + q], ncy, t)
                    e = _fma32(wk[_W_AGX * C + q], exp_, wk[_W_AGY * C + q] * eyp)
                    u = t - e
                    t = t + e
                    h = t > wk[_W_TLO * C + q]
                    a_ = wk[_W_ACT * C + q] != zero
                    um = u if a_ else ninf
                    x = wk[_W_LOB * C + q]
                    wk[_W_LOB * C + q] = um if um > x else x
                    hp[q] = np.uint8(a_ and h)
                    t = t - (big if h else zero)
                    tm = t if a_ else ninf
                    x = wk[_W_CD * C + q]
                    wk[_W_CD * C + q] = tm if tm > x else x
        if dense and bits:
            for q in range(ncu):
                hb[q] = 0
                tb[q] = 0
            for r in range(ntop):
                hr = hot[r]
                sr = np.uint64(r)
                for q in range(ncu):
                    tb[q] |= np.uint64(hr[q]) << sr
                if not blk[r]:
                    continue
                for p in range(k_p0[t_key[r]], k_p1[t_key[r]]):
                    if p_child[p] < 0:  # (single cells are never pushed)
                        continue
                    hp = hot2[p]
                    sp = np.uint64(p)
                    for q in range(ncu):
                        hb[q] |= np.uint64(hp[q]) << sp
        if not dense:
            # (a dense run's level-3 reads gained nothing from the same hint)
            _prefetch_level2(flat, ic, c0, c1, k0, omin, go, hot, t_key, k_p0, k_p1, p_abs)
        for c in range(c0, c1):
            k = ic[c]
            q = np.uint64(k - k0)
            g_x = wk[_W_GX * C + q]
            g_y = wk[_W_GY * C + q]
            agx = wk[_W_AGX * C + q]
            agy = wk[_W_AGY * C + q]
            tlo = wk[_W_TLO * C + q]
            thi = wk[_W_THI * C + q]
            lob = wk[_W_LOB * C + q]
            cd = wk[_W_CD * C + q]
            exb = wk[_W_EXB * C + q]
            i0 = k + omin
            nf = 0
            rch = False
            s = 0
            lev = 3 if dense else 2  # level-2 entries are blocks (key, base), deeper ones hot pieces
            if go[q] and not dense:
                for r in range(ntop):
                    w = np.uint64(nf)
                    fk[w] = t_key[r]
                    fb[w] = i0
                    ft[w] = zero
                    nf += hot[r, q]
            elif go[q] and bits:  # (level 2 done above: its hot pieces, as bits)
                rch = rch or (tb[q] & leafy_top) != 0
                if lob <= thi:
                    hq = hb[q]
                    while hq != 0:
                        w = np.uint64(nf)
                        fk[w] = trailing_zeros(hq)
                        fb[w] = i0
                        ft[w] = zero
                        nf += 1
                        hq &= hq - np.uint64(1)
                else:
                    nf = 0
            elif go[q]:  # (level 2 done above: its hot pieces)
                for r in range(ntop):
                    if hot[r, q]:
                        key = t_key[r]
                        rch = rch or leafy[key]
                        if lob <= thi:
                            for p in range(k_p0[key], k_p1[key]):
                                w = np.uint64(nf)
                                fk[w] = p
                                fb[w] = i0
                                ft[w] = zero
                                nf += hot2[p, q]
                if lob > thi:
                    nf = 0
            while nf > 0:
                o = cap - s
                nn = 0
                for qq in range(nf):
                    e0 = np.uint64(s + qq)  # (unsigned indices: no negative-index wraparound)
                    if lev == 2:
                        key = fk[e0]
                        base = fb[e0]
                        bt = zero
                    else:
                        # the entry is a hot piece of the level above: its children, the
                        # origin and tilt of its box (computed here, for hot pieces only)
                        pp = np.uint64(fk[e0])
                        key = p_child[pp]
                        base = fb[e0] + p_rel[pp]
                        bt = g_x * p_tbx[pp]
                        bt = bt - g_y * p_tby[pp]
                        if lev > 3:
                            bt = bt + ft[e0]
                    for p in range(np.uint64(k_p0[key]), np.uint64(k_p1[key])):
                        t = flat[np.uint64(p_abs[p] + base)]
                        if lev > 2:
                            t = t + bt
                        t = _fma32(g_x, p_ncx[p], t)
                        t = _fma32(g_y, p_ncy[p], t)
                        if p_child[p] < 0:  # a single cell: exact
                            rch = True
                            exb = t if t > exb else exb
                            lob = t if t > lob else lob
                            cd = _max_sel(t, cd)
                            continue
                        e = _fma32(agx, p_ex[p], agy * p_ey[p])
                        u = t - e
                        lob = u if u > lob else lob
                        t = t + e
                        h = t > tlo
                        # written always, kept when hot (the +1 of cap)
                        w = np.uint64(o + nn)
                        fk[w] = p
                        fb[w] = base
                        ft[w] = bt
                        nn += h
                        t = t - (big if h else zero)
                        cd = _max_sel(t, cd)
                    if lob > thi:
                        # unsafe: only whether this level reaches single cells is still
                        # output (n_exact); the rest of its entries need no map read
                        for q2 in range(qq + 1, nf):
                            kq = fk[s + q2] if lev == 2 else p_child[fk[s + q2]]
                            rch = rch or leafy[kq]
                        break
                nf = nn
                s = o
                lev += 1
                if lob > thi:
                    break
            # The tightest upper bound relative to the plane, kept on the side of the limit
            # the (absolute) comparisons chose whatever the rounding of the subtraction; a
            # cell found unsafe keeps its level-0 bound, raised above the limit. (Minima and
            # maxima as numpy's: NaN-propagating, the first operand on ties.)
            ku = np.uint64(k)
            ex = exb >= cd
            val = cd - a_s[q]
            if lob > thi:
                val = inf
                ex = False
            elif cd <= tlo:
                val = val if (val <= up_t or val != val) else up_t
            v0 = vflat[ku]
            vi = v0 if (v0 <= val or v0 != v0) else val
            if val == inf or val == -inf:
                vi = vi if (vi >= above or vi != vi) else above
            vflat[ku] = vi
            exact[ku] = ex
            nreach += rch
        c0 = c1
    return nreach


def _refine(blocks: _DiskBlocks, ic: NDArray[np.int64], a: NDArray[np.float32], gx: NDArray[np.float32],
            gy: NDArray[np.float32], lo0: NDArray[np.float32], up_t: np.float32, lo_t: np.float32,
            vflat: NDArray[np.float32], exact: NDArray[np.bool_], above: np.float32) -> int:
    """Branch and bound over the piece tree past level 0 at the cells ``ic`` (flat grid
    indices, strictly ascending) given the plane a, gx, gy and the level-0 lower bound lo0
    (each flat over the grid, read at ``ic``) (:func:`_bnb_cells`).
    Level 1 is the 3 × 3 blocks (upper bounds only); a piece's bounds are
    D − g·d_c ± (|gx|·ex + |gy|·ey) (its map value, the plane at its box centre and the
    largest change of the plane over its box). A piece whose upper bound is ≤ the limit
    cannot make the cell unsafe and is not refined; a cell is decided when a lower bound
    exceeds the limit or no piece above it is left. Single cells are exact. The level-0
    lower bound (absolute, like the maps) starts each cell's best lower bound. Writes the
    tightest upper bound (relative to the plane) into ``vflat`` where it is below the
    level-0 bound there, and whether it is exact into ``exact`` (both flat over the grid);
    returns how many cells reached single cells."""
    tb = blocks.tables
    # The kernel reads every piece unclamped: the cells must have their whole disk inside
    # the grid, as complete cells do (the box of offsets ±(m·W + m) inside the map).
    H, W = blocks.hm.shape
    if ic.size and (ic.min() < -blocks.omin or ic.max() >= H * W + blocks.omin):
        raise ValueError("branch and bound needs cells whose disk lies inside the grid")
    if not all(x.shape == (H * W,) for x in (a, gx, gy, lo0, vflat, exact)):
        raise ValueError("the plane, level-0 bounds and outputs are flat over the grid")
    return int(_bnb_cells(tb.maps, ic, a, gx, gy, lo0, up_t, lo_t, blocks.omin, *tb.top, *tb.pieces,
                          vflat, exact, above))


def _sector_level(blocks: _DiskBlocks, idx: NDArray[np.int64], ai: NDArray[np.float32],
                  gxi: NDArray[np.float32], gyi: NDArray[np.float32],
                  vflat: NDArray[np.float32], up_t: np.float32, lo_t: np.float32) -> NDArray[np.int64]:
    """Annular-sector bounds at the cells ``idx``: over a piece (radii [r0, r1], angles
    [φ0, φ1]) the tilt term −g·d ranges over |g|·r·cos(φ − ψ), ψ the direction of −g, whose
    extremes are analytic (1 / −1 when ±g points into the wedge, else the edge values).
    Exact extremes over a region containing the piece's cells, so the bounds are sound.
    ``ai``, ``gxi``, ``gyi``: the plane at those cells. Updates the upper bounds in
    ``vflat``; returns the cells still undecided."""
    gni = np.hypot(gxi, gyi)
    up = np.full(idx.size, -np.inf, np.float32)
    lo = np.full(idx.size, -np.inf, np.float32)
    for c0, s0, c1, s1, rings in blocks.sectors:
        e0 = -(gxi * np.float32(c0) + gyi * np.float32(s0))  # |g|·cos(φ0 − ψ)
        e1 = -(gxi * np.float32(c1) + gyi * np.float32(s1))
        x0 = gxi * np.float32(s0) - gyi * np.float32(c0)     # cross(u0, −g)
        x1 = gyi * np.float32(c1) - gxi * np.float32(s1)     # cross(−g, u1)
        cmax = np.where((x0 >= 0) & (x1 >= 0), gni, np.maximum(e0, e1))
        cmin = np.where((x0 <= 0) & (x1 <= 0), -gni, np.minimum(e0, e1))
        for D, r0, r1 in rings:
            t = D.ravel()[idx]
            mx = np.where(cmax >= 0, cmax * np.float32(r1), cmax * np.float32(r0))
            mn = np.where(cmin <= 0, cmin * np.float32(r1), cmin * np.float32(r0))
            np.maximum(up, t + mx, out=up)
            np.maximum(lo, t + mn, out=lo)
    up -= ai
    lo -= ai
    vflat[idx] = np.minimum(up, vflat[idx])
    return idx[(up > up_t) & (lo <= lo_t)]
