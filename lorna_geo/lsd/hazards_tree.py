"""The envelope disk's coarse-to-fine bounding structures for the roughness branch and
bound: the piece tree (3 × 3 blocks, rectangles inside the disk, their quadrants down to
single cells), its box maxima maps, the level-0 argmax dilation and the optional
annular sectors (:class:`_DiskBlocks`)."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from lorna_geo.lsd._work import _NEG
from lorna_geo.lsd.hazards_dilate import _argmax_keys, _box_maxima, _disk_dilate, _kernel, _key_bound


@dataclass(frozen=True)
class _Node:
    """A rectangle of disk offsets: its cells' maximum is the map of shape ``kernel``
    (rows, cols; anchored top-left) read at c + ``off`` (top-left (di, dj)); box centre
    (cy, cx) and half extents (ey, ex) in cells; ``kids``: a level-1 node's rectangles
    (a rectangle's own children, its quadrants, come from :meth:`_DiskBlocks.pieces`)."""

    kernel: tuple[int, int]
    off: tuple[int, int]
    cy: float
    cx: float
    ey: float
    ex: float
    kids: tuple[int, ...]


@functools.lru_cache(maxsize=16)
def _piece_tree(mask: bytes, side: int, smax: int) -> tuple[tuple[_Node, ...], tuple[int, ...]]:
    """(nodes, level-1 node ids) of the disk mask (side × side, centre = offset 0).

    Level 1 is a 3 × 3 grid of blocks, each the bounding box of the disk cells in it (a
    superset of them: upper bounds only). A level-1 node's children cover its disk cells
    with few rectangles inside the disk (sides powers of two ≤ smax; greedy,
    overlaps allowed — the bounds only need the union); a rectangle's children, its
    quadrants down to single cells, are left to :meth:`_DiskBlocks.pieces`. Rectangles
    share one dilation per shape."""
    m = side // 2
    inside = np.frombuffer(mask, dtype=bool).reshape(side, side)
    nodes: list[_Node] = []
    memo: dict[tuple[int, int, int, int], int] = {}

    def rect(i0: int, i1: int, j0: int, j1: int) -> int:
        # full rectangle of cells [i0, i1) × [j0, j1) (mask coordinates); its quadrants
        # are not nodes (_DiskBlocks.pieces derives them from its shape)
        key = (i0, i1, j0, j1)
        if key in memo:
            return memo[key]
        nodes.append(_Node((i1 - i0, j1 - j0), (i0 - m, j0 - m), (i0 + i1 - 1) / 2 - m,
                           (j0 + j1 - 1) / 2 - m, (i1 - i0 - 1) / 2, (j1 - j0 - 1) / 2, ()))
        memo[key] = len(nodes) - 1
        return memo[key]

    s = -(-side // 3)
    edges = [0, s, side - s, side] if side >= 3 else [0, side]
    sides = tuple(1 << k for k in range(int(smax).bit_length() - 1, -1, -1))
    top: list[int] = []
    for i0, i1 in zip(edges[:-1], edges[1:], strict=True):
        for j0, j1 in zip(edges[:-1], edges[1:], strict=True):
            sub = np.zeros_like(inside)
            sub[i0:i1, j0:j1] = inside[i0:i1, j0:j1]
            if not sub.any():
                continue
            ii, jj = np.nonzero(sub)
            kids = tuple(rect(a, a + h, b, b + w) for a, b, h, w in _greedy_rects(sub, sides))
            nodes.append(_Node((int(ii.max() - ii.min() + 1), int(jj.max() - jj.min() + 1)),
                               (int(ii.min()) - m, int(jj.min()) - m), (ii.min() + ii.max()) / 2 - m,
                               (jj.min() + jj.max()) / 2 - m, (ii.max() - ii.min()) / 2,
                               (jj.max() - jj.min()) / 2, kids))
            top.append(len(nodes) - 1)
    return tuple(nodes), tuple(top)


def _halves(n: int) -> list[tuple[int, int]]:
    """[0, n) split in two (the first part the larger), or whole when n = 1: how a
    rectangle's side splits into its quadrants."""
    im = (n + 1) // 2
    return [(0, im), (im, n)] if n > 1 else [(0, n)]


def _greedy_rects(cells: NDArray[np.bool_], sides: tuple[int, ...]) -> list[tuple[int, int, int, int]]:
    """Rectangles (i0, j0, h, w), sides from ``sides``, inside ``cells`` that together
    cover it: greedily the one covering most uncovered cells (then the smaller; on a tie
    the first in the order h, w, i0, j0). Window sums of integral images, all candidates
    at once (the Python scan of every window took ≈ 45 ms per disk)."""
    H, W = cells.shape

    def window_sums(x: NDArray[np.bool_], h: int, w: int) -> NDArray[np.int64]:
        S = np.zeros((H + 1, W + 1), np.int64)
        S[1:, 1:] = x.cumsum(0).cumsum(1)
        return S[h:, w:] - S[:-h, w:] - S[h:, :-w] + S[:-h, :-w]  # (H-h+1, W-w+1)

    ci, cj, ch, cw = [], [], [], []
    for h in sides:
        for w in sides:
            if h > H or w > W:
                continue
            ii, jj = np.nonzero(window_sums(cells, h, w) == h * w)  # (row-major: i0, then j0)
            ci.append(ii)
            cj.append(jj)
            ch.append(np.full(ii.size, h))
            cw.append(np.full(ii.size, w))
    ci_a, cj_a, ch_a, cw_a = (np.concatenate(v) for v in (ci, cj, ch, cw))
    cov = ~cells
    out = []
    tie = 2 * max(sides) + 1  # gain first, then the smaller h + w
    while not cov.all():
        S = np.zeros((H + 1, W + 1), np.int64)
        S[1:, 1:] = (~cov).cumsum(0).cumsum(1)
        gain = S[ci_a + ch_a, cj_a + cw_a] - S[ci_a, cj_a + cw_a] - S[ci_a + ch_a, cj_a] + S[ci_a, cj_a]
        k = int(np.argmax(gain * tie - (ch_a + cw_a)))
        best = (int(ci_a[k]), int(cj_a[k]), int(ch_a[k]), int(cw_a[k]))
        out.append(best)
        cov[best[0]:best[0] + best[2], best[1]:best[1] + best[3]] = True
    return out


@dataclass(frozen=True, eq=False)
class _Piece:
    """A piece read from the map of its ``shape`` at (entry base + ``rel``); its box centre
    (cx, cy) and half extents (ex, ey) in metres relative to the entry's origin, its
    top-left cell (oy, ox) there, and the key of its own children (None for a single cell)."""

    shape: tuple[int, int]
    rel: int
    cx: float
    cy: float
    ex: float
    ey: float
    oy: int
    ox: int
    child: tuple | None


@dataclass(frozen=True, eq=False)
class _Group:
    """Pieces read from one map: flat offsets (+ the read origin), box centres and half
    extents (m)."""

    src: NDArray[np.float32]
    offs: NDArray[np.int64]
    cx: NDArray[np.float32]
    cy: NDArray[np.float32]
    ex: NDArray[np.float32]
    ey: NDArray[np.float32]
    ids: tuple[int, ...]


class _DiskBlocks:
    """The envelope disk and its coarse-to-fine bounding structures on one height map.

    ``maps[k]`` is the grey dilation of the heights with the rectangle k (``_piece_tree``),
    anchored at its top-left cell and shared by every piece of that shape; the piece
    maximum at cell c is the map read at c + the piece offset.
    Level 0 is the whole disk: ``M`` an upper bound of its maximum (within 2 height
    quanta, see :func:`_argmax_dilate`) and ``arg`` the flat offset of a cell that holds
    it (None for disks too large to encode), whose exact value is a lower bound.
    ``scratch``: a work-array prefix for the box maps (:func:`_box_maxima`); an object made
    with one is valid until the next one made with the same prefix in the same thread.
    ``extremes``: (max, min) of ``hm`` when the caller knows them.
    """

    def __init__(self, hm: NDArray[np.float32], di: NDArray[np.int64], dj: NDArray[np.int64],
                 m: int, res: float, splits: int, sectors: int, scratch: str | None = None,
                 extremes: tuple[float, float] | None = None) -> None:
        self.m, self.res = m, res
        H, W = hm.shape
        self.W = W
        self.hm = hm
        self.omin = -(m * W + m)  # smallest flat offset of any piece read
        side = 2 * m + 1
        inside = np.zeros((side, side), bool)
        inside[di + m, dj + m] = True
        self.nodes, self.top = _piece_tree(inside.tobytes(), side, max(1, splits))
        # the level-1 boxes, and the rectangles with their quadrants down to single cells
        shapes = {self.nodes[k].kernel for k in self.top}
        todo = [nd.kernel for k, nd in enumerate(self.nodes) if k not in self.top]
        split: set[tuple[int, int]] = set()
        while todo:
            kk = todo.pop()
            if kk not in split:
                split.add(kk)
                todo += [(a1 - a0, b1 - b0) for a0, a1 in _halves(kk[0]) for b0, b1 in _halves(kk[1])]
        self.maps, self.stack, self.slot = _box_maxima(hm, shapes | split,
                                                       None if scratch is None else f"{scratch}stack")
        disk = _kernel(di, dj, m, dtype=np.uint8)
        enc = _argmax_keys(hm, disk, m, extremes)
        if enc is None:
            self.M = _disk_dilate(hm, disk, float(_NEG))
            self.Mbits: NDArray[np.int32] | None = None
            self.M_slack = 0.0
        else:
            # (the bound M itself is read from the keys where it is used: :attr:`M`)
            self.Mbits, self._pos_bits, self.M_q, self.M_gamma = enc
            self.M_slack = 4.5 * self.M_q  # M − 4.5q is below the true maximum
        self.rho_all = float(np.sqrt((di ** 2 + dj ** 2).max())) * res
        self.sectors = _sector_maps(hm, di, dj, m, res, sectors)
        self._pieces: dict[tuple, list[_Piece]] = {}

    @functools.cached_property
    def M(self) -> NDArray[np.float32]:  # noqa: N802
        """The level-0 upper bound map (read from the argmax keys; the level-0 kernel
        reads it cell by cell instead)."""
        assert self.Mbits is not None
        return _key_bound(self.Mbits, self._pos_bits, self.M_q, self.M_gamma)

    def pieces(self, key: tuple) -> list[_Piece]:
        """The pieces an entry of ``key`` evaluates (cached): the children of a level-1 node
        (``("top", id)``, origin = the cell, offsets shifted by −omin) or the quadrants of
        a rectangle (``("rect", (h, w))``, origin = its top-left cell)."""
        got = self._pieces.get(key)
        if got is not None:
            return got
        res = self.res
        out = []
        if key[0] == "top":
            for k in self.nodes[key[1]].kids:
                nd = self.nodes[k]
                oy, ox = nd.off
                out.append(self._piece(nd.kernel, oy, ox, oy * self.W + ox - self.omin, res))
        else:
            h, w = key[1]
            for a0, a1 in _halves(h):
                for b0, b1 in _halves(w):
                    out.append(self._piece((a1 - a0, b1 - b0), a0, b0, a0 * self.W + b0, res))
        self._pieces[key] = out
        return out

    def _piece(self, shape: tuple[int, int], oy: int, ox: int, rel: int, res: float) -> _Piece:
        kh, kw = shape
        return _Piece(shape, rel, (ox + (kw - 1) / 2) * res, (oy + (kh - 1) / 2) * res,
                      (kw - 1) / 2 * res, (kh - 1) / 2 * res, oy, ox,
                      None if shape == (1, 1) else ("rect", shape))

    @functools.cached_property
    def top_groups(self) -> list[_Group]:
        """The level-1 pieces grouped by map: one gather per group."""
        by: dict[tuple[int, int], list[int]] = {}
        for k in self.top:
            by.setdefault(self.nodes[k].kernel, []).append(k)
        res = np.float32(self.res)
        g = []
        for kern, ids in by.items():
            nd = [self.nodes[k] for k in ids]
            g.append(_Group(
                src=self.maps[kern].ravel(),
                offs=np.array([q.off[0] * self.W + q.off[1] for q in nd], np.int64) - self.omin,
                cx=np.array([q.cx for q in nd], np.float32) * res,
                cy=np.array([q.cy for q in nd], np.float32) * res,
                ex=np.array([q.ex for q in nd], np.float32) * res,
                ey=np.array([q.ey for q in nd], np.float32) * res,
                ids=tuple(ids)))
        return g

    @functools.cached_property
    def tables(self) -> _Tables:
        """The piece tree as flat arrays for :func:`_bnb_cells`: keys numbered (the
        level-1 nodes first), each key's pieces a range of the piece arrays; the constants
        rounded to float32 as the OpenCV formulation rounds them (the map of a piece read
        at the entry's base + rel; −d_c; half extents; −g·(child origin) per gx, gy)."""
        def map_id(shape: tuple[int, int]) -> int:
            return self.slot[shape]

        kid: dict[tuple, int] = {}
        order: list[tuple] = []

        def key_id(key: tuple) -> int:
            if key not in kid:
                kid[key] = len(order)
                order.append(key)
            return kid[key]

        top: list[tuple[int, int, float, float, float, float, int]] = []
        for grp in self.top_groups:
            for r, k in enumerate(grp.ids):
                top.append((map_id(self.nodes[k].kernel), int(grp.offs[r]), -float(grp.cx[r]),
                            float(grp.ex[r]), -float(grp.cy[r]), float(grp.ey[r]), key_id(("top", k))))
        rows: list[tuple[int, int, float, float, float, float, float, float, int]] = []
        p0: list[int] = []
        p1: list[int] = []
        q = 0
        while q < len(order):  # (pieces may add keys)
            p0.append(len(rows))
            for pc in self.pieces(order[q]):
                rows.append((map_id(pc.shape), pc.rel, -pc.cx, -pc.cy, pc.ex, pc.ey, -pc.ox * self.res,
                             pc.oy * self.res, -1 if pc.child is None else key_id(pc.child)))
            p1.append(len(rows))
            q += 1
        @functools.cache
        def n_below(q: int) -> int:  # piece instances under key q, all levels
            return sum(1 + (0 if rows[r][8] < 0 else n_below(rows[r][8])) for r in range(p0[q], p1[q]))

        n_inst = [n_below(q) for q in range(len(order))]
        i64, f32 = np.int64, np.float32
        tc = list(zip(*top, strict=True))
        pcs = list(zip(*rows, strict=True))
        return _Tables(
            self.stack.reshape(self.stack.shape[0], -1),
            (np.array(tc[0], i64), np.array(tc[1], i64), np.array(tc[2], f32), np.array(tc[3], f32),
             np.array(tc[4], f32), np.array(tc[5], f32), np.array(tc[6], i64)),
            (np.array(p0, i64), np.array(p1, i64), np.array(n_inst, i64), np.array(pcs[0], i64),
             np.array(pcs[1], i64),
             *(np.array(pcs[k], f32) for k in range(2, 8)), np.array(pcs[8], i64)))


@dataclass(frozen=True, eq=False)
class _Tables:
    """:attr:`_DiskBlocks.tables`: the maps (flat), the level-1 arrays (map, offset + the
    read origin, −cx, ex, −cy, ey, key) and the piece arrays (per key first / end piece and
    piece instances below it; per piece map, rel, −cx, −cy, ex, ey, −ox·res, oy·res, child key or −1)."""

    maps: NDArray[np.float32]
    top: tuple[NDArray, ...]
    pieces: tuple[NDArray, ...]


def _sector_maps(hm: NDArray[np.float32], di: NDArray[np.int64], dj: NDArray[np.int64], m: int,
                 res: float, sectors: int) -> list[tuple[float, float, float, float,
                                                         list[tuple[NDArray[np.float32], float, float]]]]:
    """Annular sectors (``sectors`` × 2 rings) of the disk: per sector its edge directions
    and per ring (dilation, r0, r1)."""
    out: list[tuple[float, float, float, float, list[tuple[NDArray[np.float32], float, float]]]] = []
    if sectors <= 0 or m < 2:
        return out
    ang = np.arctan2(di, dj)
    rad = np.hypot(di, dj)
    sec = np.floor((ang + np.pi) / (2 * np.pi) * sectors).astype(np.int64) % sectors
    edges = [0.0, math.ceil(m / 2.0), m + 1.0]
    for k in range(sectors):
        p0 = -math.pi + 2 * math.pi * k / sectors
        p1 = -math.pi + 2 * math.pi * (k + 1) / sectors
        rings = []
        for r0, r1 in zip(edges[:-1], edges[1:], strict=True):
            sel = (sec == k) & (rad >= r0) & (rad < r1)
            if r0 == 0:
                sel |= (rad == 0) & (k == 0)
                sel &= (rad > 0) | (k == 0)
            if not sel.any():
                continue
            Dk = cv2.dilate(hm, _kernel(di[sel], dj[sel], m, dtype=np.uint8),
                            borderType=cv2.BORDER_CONSTANT, borderValue=float(_NEG))
            lo_r = float(rad[sel].min()) if r0 > 0 else 0.0
            rings.append((Dk, lo_r * res, float(rad[sel].max()) * res))
        out.append((math.cos(p0), math.sin(p0), math.cos(p1), math.sin(p1), rings))
    return out
