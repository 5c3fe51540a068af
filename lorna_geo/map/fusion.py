"""Fusion of world points into the cells of :class:`MultiResMap` (DESIGN §6).

The batch fusion behind :meth:`~lorna_geo.map.multires.MultiResMap.fuse_arrays`: the
level of detail (which layer a point goes to), the cells of a batch as compact work
indices, the compiled gate-and-merge kernel (``omg.fuse_batch``), the shared-error sums Q
and the finest layer's clearance statistic (``MapConfig.upper_quantile``). Semantics
(gate, batch order, Q) in the module docstring of :mod:`lorna_geo.map.multires`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from lorna_geo.core.errors import LornaError
from lorna_geo.map import omg, points
from lorna_geo.map.state import F64, MapState


@dataclass(frozen=True)
class FuseStats:
    """Outcome of one fusion call (counts of points)."""

    accepted: int
    rejected_invalid: int      # NaN/inf coordinates, sigma or footprint not finite and > 0
    rejected_gate: int         # outlier gate
    rejected_outside: int      # outside the map window
    per_layer: tuple[int, ...]  # accepted points per layer, 0 = coarsest
    cells_touched: int = 0
    filtered_open3d: int = 0   # removed by voxel downsampling / outlier removal on the way in

    @property
    def total(self) -> int:
        return self.accepted + self.rejected_invalid + self.rejected_gate + self.rejected_outside

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class MapFusion(MapState):
    """The fusion internals of :class:`~lorna_geo.map.multires.MultiResMap` (module
    docstring); its public entry points live there."""

    def _fuse_common(self, xyz: F64, sigma: ArrayLike, footprint: ArrayLike,
                     sigma_common: ArrayLike) -> None:
        """Add one batch's shared-error sums P² to Q (module docstring): every valid point
        in the window counts, the gate's rejects too (a bound: P then over-counts)."""
        N = xyz.shape[0]

        def one(a: ArrayLike, name: str) -> F64:
            # (N,) or a scalar as (1,): the kernel reads either without a broadcast copy
            v = np.asarray(a, dtype=np.float64)
            if v.ndim == 0 or (v.ndim == 1 and v.shape[0] == 1 and N != 1):
                return v.reshape(1)
            if v.ndim == 1 and v.shape[0] == N and N > 1 and v.strides[0] == 0:
                return v[:1].copy()  # a broadcast view: its one value
            if v.shape != (N,):
                raise LornaError(f"fuse_arrays: {name} must be a scalar or a ({N},) array, "
                                 f"got shape {v.shape}")
            return np.require(v, np.float64, ("C",))

        sc = one(sigma_common, "sigma_common")
        sig, fp = one(sigma, "sigma"), one(footprint, "footprint")
        if not self._Q.size:
            self._Q = np.zeros(self.n_cells)
            self._P = np.zeros(self.n_cells)
        L = self.n_layers
        orig = np.array([self.layer_origin(k) for k in range(L)], dtype=np.int64)
        touched = self._scratch(16, N, np.int64)
        thresholds = self.r_finest * 2.0 ** np.arange(max(L - 1, 1), dtype=np.float64)
        if points.shared_sums(np.require(xyz, np.float64, ("C",)), sig, fp, sc, thresholds,
                              np.asarray(self.resolutions, np.float64),
                              np.asarray(self.sizes, np.int64), self._offsets, orig[:, 0],
                              orig[:, 1], self._P, self._Q, touched):
            self._cache = None

    def _fuse_arrays(self, xyz: ArrayLike, sigma: ArrayLike, footprint: ArrayLike,
                     timestamp: float) -> FuseStats:
        xyz = np.asarray(xyz, dtype=np.float64)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise LornaError(f"fuse_arrays: xyz must have shape (N, 3), got {xyz.shape}")
        N = xyz.shape[0]
        try:
            sig = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (N,))
            fp = np.broadcast_to(np.asarray(footprint, dtype=np.float64), (N,))
        except ValueError as e:
            raise LornaError(f"fuse_arrays: sigma/footprint must be scalars or ({N},) arrays") from e
        L = self.n_layers
        empty = FuseStats(0, 0, 0, 0, (0,) * L)
        if N == 0:
            return empty
        # Fast path: every point valid, in one layer (the one the first footprint asks
        # for) and in the window. One compiled read of the cloud checks the batch, finds
        # the cells and copies the heights; any other batch takes the general path.
        f0 = float(fp[0])
        k = L - 1 - self._level(f0) if math.isfinite(f0) and f0 > 0 else L - 1
        n = self.sizes[k]
        o_r, o_c = self.layer_origin(k)
        win = self._scratch(14, N, np.int32 if n * n < 2 ** 31 else np.int64)
        zc = self._scratch(15, N)
        (clean, s_lo, s_hi, f_lo, f_hi, i0, i1, j0, j1, jumps) = points.scan_cells(
            xyz, sig, fp, float(self.resolutions[k]), o_r, o_c, n, win, zc)
        if (clean and self._level(f_lo) == self._level(f_hi) == L - 1 - k
                and i0 >= 0 and i1 < n and j0 >= 0 and j1 < n):
            if self._U.size:
                self._fuse_upper(xyz[:, 0], xyz[:, 1], zc, sig, fp)
            # the batch's rows [i0, i1] (storage rows wrap at most once) and, within
            # them, only its columns [j0, j1] (storage columns wrap at most once)
            R = i1 - i0 + 1
            s0 = (i0 + o_r) % n
            off = int(self._offsets[k])
            cs, W = (j0 + o_c) % n, j1 - j0 + 1
            cols = (cs, min(n, cs + W), 0, max(0, cs + W - n))
            segs = (off + s0 * n, min(R, n - s0) * n, off)
            return self._fuse_cells(win, i0 * n, zc, sig, s_lo, s_hi, R, n, cols, segs, None,
                                    k, timestamp, 0, 0, 8 * jumps < N)
        x, y = xyz[:, 0], xyz[:, 1]
        z = zc
        n_invalid = 0
        if not clean:
            # NaN compares False, so the comparisons also reject NaN; isfinite catches ±inf.
            valid = (sig > 0) & (fp > 0)
            valid &= np.isfinite(sig)
            valid &= np.isfinite(fp)
            for c in (x, y, z):
                valid &= np.isfinite(c)
            n_invalid = int(N - np.count_nonzero(valid))
            x, y, z, sig, fp = x[valid], y[valid], z[valid], sig[valid], fp[valid]
            if x.size == 0:
                return dataclasses.replace(empty, rejected_invalid=n_invalid)
            f_lo, f_hi = float(fp.min()), float(fp.max())
            s_lo, s_hi = float(sig.min()), float(sig.max())
        if self._U.size:
            self._fuse_upper(x, y, z, sig, fp)
        lo, hi = self._level(f_lo), self._level(f_hi)
        # rel: each point's cell as an index into a compact range [0, M) of cells, which
        # is the concatenation of the buffer segments ``segs`` [(start, length), ...].
        if lo == hi:
            rel, inside, segl, M = self._rel_one_layer(x, y, L - 1 - lo)
            layer_of = None
        else:
            flat, inside, layer_of = self._flat_mixed(x, y, fp)
            rel = flat
        n_outside = 0
        if inside is not None:
            n_outside = int(inside.size - np.count_nonzero(inside))
            z, sig = z[inside], sig[inside]
            if layer_of is not None:
                rel, layer_of = rel[inside], layer_of[inside]
        if z.size == 0:
            return FuseStats(0, n_invalid, 0, n_outside, (0,) * L, 0)
        if layer_of is not None:
            fmin, fmax = int(rel.min()), int(rel.max())
            M = fmax - fmin + 1
            segl = [(fmin, M)]
            if fmin:
                rel -= fmin
            R, n_row = 1, M
        else:
            R, n_row = M // self.sizes[L - 1 - lo], self.sizes[L - 1 - lo]
        segs = (segl[0][0], segl[0][1], segl[1][0] if len(segl) > 1 else 0)
        return self._fuse_cells(rel, 0, z, sig, s_lo, s_hi, R, n_row, (0, n_row, 0, 0), segs,
                                layer_of, L - 1 - lo, timestamp, n_invalid, n_outside, False)

    def _fuse_cells(self, rel: NDArray[np.integer], base: int, z: F64, sig: F64, s_lo: float,
                    s_hi: float, R: int, n_row: int, cols: tuple[int, int, int, int],
                    segs: tuple[int, int, int], layer_of: NDArray[np.int64] | None, k: int,
                    timestamp: float, n_invalid: int, n_outside: int, direct_gate: bool
                    ) -> FuseStats:
        """Gate, per-cell batch state and merge of the points of one call, in one compiled
        kernel (omg.fuse_batch: operation for operation the numpy formulation of
        omg.batch_stats / merge_into). rel − base: each point's cell, a work index
        rr·n_row + storage column for R rows; cols: the storage column ranges the cells
        lie in; segs: (seg0, len0, seg1), the work index → state index map; layer_of: the
        layer of each point (None: all in layer k)."""
        L = self.n_layers
        if segs[1] % n_row or max(cols[1], cols[3]) > n_row:  # the kernel does not bounds-check
            raise LornaError(f"fusion: cell segments {segs} / columns {cols} are not whole rows "
                             f"of {n_row}")
        const = s_lo == s_hi  # one σ for the whole batch (depth sensors, true depth)
        w_const = 1.0 / (s_lo * s_lo) if const else 0.0
        cells = R * n_row
        if self._acc.size < 4 * cells or self._acc_dirty:
            # the kernel leaves its cells' sums zero: a clean buffer needs no clearing
            self._acc = np.zeros(max(4 * cells, self._acc.size))
        gmin = self.cfg.gate_min_fusions
        gate = bool(self.cfg.gate and self._n_max >= gmin)
        pl = np.zeros(L, np.int64)
        sg = np.empty(0) if const else np.require(sig, np.float64, ("C", "W"))
        state = (self._S, self._mu, self._var, self._n, self._t)
        g2 = float(self.cfg.gate_sigmas ** 2)
        self._acc_dirty = True
        gth = self._scratch(10, 2 * cells if gate and not direct_gate else 0)
        kept, n_gate, touched, n_max = omg.fuse_batch(
            rel, int(base), z, sg, w_const, const, R, n_row, *cols, *segs, *state,
            float(timestamp), gate, g2, int(gmin), bool(direct_gate),
            np.empty(0, np.int64) if layer_of is None else layer_of, pl, self._acc, gth,
            self._scratch(5, 0 if const else z.size))
        self._acc_dirty = False
        per_layer = [0] * L
        if kept:
            self._n_max = max(self._n_max, int(n_max))
            if layer_of is None:
                per_layer[k] = int(kept)
            else:
                per_layer = [int(c) for c in pl]
            self._cache = None
        return FuseStats(int(kept), n_invalid, int(n_gate), n_outside, tuple(per_layer), int(touched))

    def _fuse_upper(self, x: F64, y: F64, z: F64, sig: F64, fp: F64) -> None:
        """Merge one call's per-cell height quantile (finest layer points only) into the
        clearance statistic (MapConfig.upper_quantile; see
        :meth:`~lorna_geo.map.readout.MapReadout.upper_dem`)."""
        L = self.n_layers
        # the points the level of detail sends to the finest layer, and certain enough
        fine = (fp <= self.r_finest) & (sig <= self.cfg.upper_max_sigma_m)
        if not fine.all():
            x, y, z, sig = x[fine], y[fine], z[fine], sig[fine]
        if z.size == 0:
            return
        flat, inside = self._flat_one_layer(x, y, L - 1)
        if inside is not None:
            flat, x, y, z, sig = flat[inside], x[inside], y[inside], z[inside], sig[inside]
            if z.size == 0:
                return
        c = flat - self._offsets[L - 1]
        if self.cfg.upper_statistic == "centre":
            self._fuse_centre(c, x, y, z, sig)
            return
        ns = max(1, int(self.cfg.upper_subcells))
        if ns > 1:
            # the quantile per sub-cell (ns × ns of them), the cell's value their highest:
            # a relief peak in one corner of a cell is then not diluted by the rest of it
            h = self.r_finest / ns
            sub = (np.floor(y / h).astype(np.int64) % ns) * ns + np.floor(x / h).astype(np.int64) % ns
            key = c * (ns * ns) + sub
        else:
            if c.min() < 0 or c.max() >= self._U.size:  # the kernel does not bounds-check
                raise LornaError(f"clearance statistic: cell index outside [0, {self._U.size})")
            # one array type whatever the caller passed (numba compiles one kernel per
            # layout and write flag: a broadcast σ is a read-only view)
            cells, q, w = _cell_quantiles(*(np.require(a, requirements=("C", "W")) for a in (c, z, sig)),
                                          float(self.cfg.upper_quantile),
                                          max(1, self.cfg.upper_min_points), self._U.size)
            if cells.size:
                self._U[cells] += w * q
                self._UW[cells] += w
                self._cache = None
            return
        order = np.lexsort((z, key))
        ks, zs = key[order], z[order]
        keys, start, count = np.unique(ks, return_index=True, return_counts=True)
        ok = count >= max(1, self.cfg.upper_min_points)
        if not ok.any():
            return
        keys, start, count = keys[ok], start[ok], count[ok]
        q = zs[start + np.floor(self.cfg.upper_quantile * (count - 1)).astype(np.int64)]
        if ns > 1:
            cells, of = np.unique(keys // (ns * ns), return_inverse=True)
            qc = np.full(cells.size, -np.inf)
            np.maximum.at(qc, of, q)
            q = qc
        else:
            cells = keys
        # the weights on the cells this call touches only (not a whole-layer bincount)
        cc, ci = np.unique(c, return_inverse=True)
        w = np.bincount(ci, 1.0 / np.square(sig))[np.searchsorted(cc, cells)]
        self._U[cells] += w * q
        self._UW[cells] += w
        self._cache = None

    def _fuse_centre(self, c: NDArray[np.int64], x: F64, y: F64, z: F64, sig: F64) -> None:
        """The "centre" clearance statistic: inverse-variance sums of the heights of the
        points near each finest cell's centre (cells with ``upper_min_points`` of them in
        this call). The finest grid's cell edges lie on world multiples of its side."""
        r = self.r_finest
        hw = self.cfg.upper_centre_half_width
        fx = x / r - np.floor(x / r) - 0.5
        fy = y / r - np.floor(y / r) - 0.5
        near = (np.abs(fx) <= hw) & (np.abs(fy) <= hw)
        if not near.any():
            return
        c, z, w = c[near], z[near], 1.0 / np.square(sig[near])
        cells, of, count = np.unique(c, return_inverse=True, return_counts=True)
        ok = count >= max(1, self.cfg.upper_min_points)
        if not ok.any():
            return
        sw = np.bincount(of, w)[ok]
        sz = np.bincount(of, w * z)[ok]
        self._U[cells[ok]] += sz
        self._UW[cells[ok]] += sw
        self._cache = None

    def _level(self, fp: float) -> int:
        """Halvings of resolution below the finest layer a footprint needs (0 = finest),
        capped at the coarsest layer; the same comparisons as :meth:`_flat_mixed`."""
        return int(sum(fp > self.r_finest * 2 ** m for m in range(self.n_layers - 1)))

    def _rel_one_layer(self, x: F64, y: F64, k: int
                       ) -> tuple[NDArray[np.int64], NDArray[np.bool_] | None,
                                  list[tuple[int, int]], int]:
        """Compact cell indices of world points in layer k: (rel of the points inside the
        window, inside mask or None when all are, segments, M). The rows a batch spans in
        window order are contiguous; in storage they wrap at most once, so rel counts rows
        from the batch's first row and the range is one or two buffer segments."""
        n = self.sizes[k]
        o_r, o_c = self.layer_origin(k)
        li = self._scratch(2, x.shape[0], np.int64)
        lj = self._scratch(3, x.shape[0], np.int64)
        # floor(v / r) − origin per axis and the ranges, in one compiled pass
        r0, r1, c0, c1 = points.local_cells(x, y, float(self.resolutions[k]), o_r, o_c, li, lj)
        if r0 >= 0 and r1 < n and c0 >= 0 and c1 < n:
            inside = None
            rel = self._scratch(13, li.size, np.int64)
            points.rel_rows(li, lj, r0, n, o_c, rel)
        else:
            inside = li.view(np.uint64) < n
            inside &= lj.view(np.uint64) < n
            li, lj = li[inside], lj[inside]
            if li.size == 0:
                return li, inside, [(int(self._offsets[k]), 1)], 1
            r0, r1 = int(li.min()), int(li.max())
            rel = li - r0
            rel *= n
            rel += np.take((np.arange(n) + o_c) % n, lj)
        R = r1 - r0 + 1
        s0 = (r0 + o_r) % n  # storage row of the batch's first row
        off = int(self._offsets[k])
        len1 = min(R, n - s0) * n
        segs = [(off + s0 * n, len1)]
        if R * n > len1:
            segs.append((off, R * n - len1))
        return rel, inside, segs, R * n

    def _flat_one_layer(self, x: F64, y: F64, k: int
                        ) -> tuple[NDArray[np.int64], NDArray[np.bool_] | None]:
        """Flat buffer index of world points in layer k, and whether each is inside the
        window (None: all are; indices of outside points are arbitrary but valid)."""
        n = self.sizes[k]
        r = self.resolutions[k]
        o_r, o_c = self.layer_origin(k)
        li = self._floor_int(y, r, 2)
        li -= o_r
        lj = self._floor_int(x, r, 3)
        lj -= o_c
        if li.min() >= 0 and li.max() < n and lj.min() >= 0 and lj.max() < n:
            inside = None  # the common case, proven by four reductions
        else:
            # Negative local indices wrap to huge unsigned values: one comparison per axis.
            inside = li.view(np.uint64) < n
            inside &= lj.view(np.uint64) < n
        # Storage index = world index mod n, through small tables instead of a modulo.
        rowtab = ((np.arange(n) + o_r) % n) * n + self._offsets[k]
        coltab = (np.arange(n) + o_c) % n
        flat = np.take(rowtab, li, mode="clip")
        flat += np.take(coltab, lj, mode="clip")
        return flat, inside

    def _scratch(self, slot: int, n: int, dtype: type = np.float64) -> NDArray[Any]:
        """A reusable work buffer of length n (grown on demand; one per slot and dtype).
        Contents are garbage; never stored in the state."""
        key = (slot, np.dtype(dtype).char)
        buf = self._work.get(key)
        if buf is None or buf.size < n:
            buf = np.empty(max(n, 1024), dtype=dtype)
            self._work[key] = buf
        return buf[:n]

    def _floor_int(self, v: F64, r: float, slot: int) -> NDArray[np.int64]:
        """floor(v / r) as int64 in work buffer ``slot`` (valid until the slot is reused).
        A division, not a multiplication by 1/r, so that a point exactly on a cell edge
        (x = 0.3, r = 0.1) lands where ``math.floor(x / r)`` puts it."""
        a = self._scratch(slot, v.shape[0])
        np.divide(v, r, out=a)
        out = self._scratch(slot, v.shape[0], np.int64)
        np.floor(a, out=out, casting="unsafe")
        return out

    def _flat_mixed(self, x: F64, y: F64, fp: F64
                    ) -> tuple[NDArray[np.int64], NDArray[np.bool_] | None, NDArray[np.int64]]:
        level = np.zeros(x.size, dtype=np.int64)
        for m in range(self.n_layers - 1):
            level += fp > self.r_finest * 2 ** m
        layer_of = (self.n_layers - 1) - level
        flat = np.empty(x.size, dtype=np.int64)
        inside = np.empty(x.size, dtype=bool)
        for k in np.unique(layer_of):
            m = layer_of == k
            f, ins = self._flat_one_layer(x[m], y[m], int(k))
            flat[m] = f
            inside[m] = True if ins is None else ins
        return flat, (None if inside.all() else inside), layer_of


@njit(cache=True, nogil=True)
def _cell_quantiles(c: NDArray[np.int64], z: F64, sig: F64, quantile: float, min_points: int,
                    n_cells: int) -> tuple[NDArray[np.int64], F64, F64]:
    """Per finest cell with at least ``min_points`` of this call's points: the cell index
    (ascending), its height quantile (the point of rank ⌊quantile·(n − 1)⌋ by height) and
    the sum of its points' 1/σ² (every point of the cell, in input order, as np.bincount
    adds them). A counting sort by cell and a sort per cell: the same answer as sorting
    all points by (cell, height), in linear time instead of a lexsort of the whole call."""
    n = c.size
    count = np.zeros(n_cells + 1, dtype=np.int64)
    wsum = np.zeros(n_cells, dtype=np.float64)
    for k in range(n):
        count[c[k] + 1] += 1
        s = sig[k]
        wsum[c[k]] += 1.0 / (s * s)
    n_ok = 0
    for i in range(n_cells):
        if count[i + 1] >= min_points:
            n_ok += 1
        count[i + 1] += count[i]  # count[i] becomes the start of cell i
    fill = count[:-1].copy()
    buf = np.empty(n, dtype=np.float64)
    for k in range(n):
        buf[fill[c[k]]] = z[k]
        fill[c[k]] += 1
    cells = np.empty(n_ok, dtype=np.int64)
    q = np.empty(n_ok, dtype=np.float64)
    w = np.empty(n_ok, dtype=np.float64)
    m = 0
    for i in range(n_cells):
        a, b = count[i], count[i + 1]
        if b - a >= min_points:
            # sorted in place (a cell holds a handful of points: insertion sort, no
            # array per cell); the rank's value is that of any sort
            if b - a <= 32:
                for u in range(a + 1, b):
                    v = buf[u]
                    t = u - 1
                    while t >= a and buf[t] > v:
                        buf[t + 1] = buf[t]
                        t -= 1
                    buf[t + 1] = v
            else:
                buf[a:b].sort()
            cells[m] = i
            q[m] = buf[a + int(np.floor(quantile * np.float64(b - a - 1)))]
            w[m] = wsum[i]
            m += 1
    return cells, q, w
