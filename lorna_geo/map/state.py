"""The layer geometry, rolling window and cell-state buffers of :class:`MultiResMap`.

The base every part of the map works on (semantics in :mod:`lorna_geo.map.multires`):
layer k has ``sizes[k]`` cells a side of ``resolutions[k]`` metres; per quantity one
contiguous float64 (counts int64) buffer holds every layer, layer k at
``_offsets[k]:_offsets[k + 1]`` in storage order (world index mod N_k per axis); the
window origin ``_origin`` is in finest-cell world indices (row, col). Fusion
(:mod:`lorna_geo.map.fusion`) writes the buffers, the read-out
(:mod:`lorna_geo.map.readout`) pools and exports them.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lorna_geo.core.errors import LornaError
from lorna_geo.map.config import MapConfig

F64 = NDArray[np.float64]


def _check_config(cfg: MapConfig) -> None:
    if cfg.n_layers < 1:
        raise LornaError(f"map.n_layers must be >= 1, got {cfg.n_layers}")
    if not (np.isfinite(cfg.finest_resolution_m) and cfg.finest_resolution_m > 0):
        raise LornaError(f"map.finest_resolution_m must be > 0, got {cfg.finest_resolution_m}")
    if not (np.isfinite(cfg.size_m) and cfg.size_m > 0):
        raise LornaError(f"map.size_m must be > 0, got {cfg.size_m}")
    if cfg.fill_variance_factor < 1:
        raise LornaError(f"map.fill_variance_factor must be >= 1, got {cfg.fill_variance_factor}")
    if cfg.gate_sigmas <= 0:
        raise LornaError(f"map.gate_sigmas must be > 0, got {cfg.gate_sigmas}")


class MapState:
    """Geometry, window and state buffers of the map (module docstring); the base of
    :class:`~lorna_geo.map.multires.MultiResMap`.

    ``center_xy``: world (x, y) in metres the window is centred on (snapped to whole
    coarsest cells)."""

    def __init__(self, cfg: MapConfig | None = None, center_xy: ArrayLike = (0.0, 0.0)) -> None:
        cfg = cfg or MapConfig()
        _check_config(cfg)
        self.cfg = cfg
        L = cfg.n_layers
        self.n_layers = L
        self.r_finest = float(cfg.finest_resolution_m)
        self.r_base = self.r_finest * 2 ** (L - 1)
        self.n_base = max(1, int(np.ceil(cfg.size_m / self.r_base - 1e-9)))
        self.sizes: tuple[int, ...] = tuple(self.n_base << k for k in range(L))
        self.resolutions: tuple[float, ...] = tuple(self.r_finest * 2 ** (L - 1 - k) for k in range(L))
        counts = [n * n for n in self.sizes]
        self._offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self.n_cells = int(self._offsets[-1])
        # One contiguous buffer per quantity; per-layer 2-D views into it.
        self._S = np.zeros(self.n_cells)
        self._mu = np.zeros(self.n_cells)
        self._var = np.zeros(self.n_cells)
        self._n = np.zeros(self.n_cells, dtype=np.int64)
        self._t = np.zeros(self.n_cells)
        # Clearance statistic of the finest layer (MapConfig.upper_quantile): weighted sums
        # of the per-call quantiles and their weights, in finest-layer storage order.
        n_f = self.sizes[-1] ** 2
        self._U = np.zeros(n_f if cfg.upper_quantile > 0 else 0)
        self._UW = np.zeros_like(self._U)
        # Shared-error sums Q (module docstring), all layers; allocated by the first cloud
        # that carries a shared error (a rig-only map never pays for it)
        self._Q = np.zeros(0)
        self._P = np.zeros(0)  # the kernel's per-cloud sums (zero between calls)
        # Window origin in finest-cell world indices (row, col); a multiple of 2^(L−1).
        self._origin = np.zeros(2, dtype=np.int64)
        self._work: dict[tuple[int, str], NDArray[Any]] = {}
        # The fusion kernel's per-cell sums: all zero between calls (the kernel clears the
        # cells it used), so a call pays no clearing pass over its cells.
        self._acc = np.zeros(0)
        self._acc_dirty = False
        self._n_max = 0  # upper bound of the cells' fusion counts (skips the gate early on)
        self._cache: list[tuple[F64, F64, NDArray[np.bool_]]] | None = None
        self._cache_common: list[F64] | None = None
        self._set_origin(self._origin_for(center_xy))

    # --- geometry ------------------------------------------------------------------------
    @property
    def extent_m(self) -> float:
        """Side of the square window in metres."""
        return self.n_base * self.r_base

    @property
    def origin_xy(self) -> tuple[float, float]:
        """World (x, y) of the window's south-west corner."""
        return float(self._origin[1] * self.r_finest), float(self._origin[0] * self.r_finest)

    @property
    def center_xy(self) -> tuple[float, float]:
        x0, y0 = self.origin_xy
        h = 0.5 * self.extent_m
        return x0 + h, y0 + h

    def _origin_for(self, center_xy: ArrayLike) -> NDArray[np.int64]:
        c = np.asarray(center_xy, dtype=float).reshape(-1)
        if c.shape[0] < 2 or not np.isfinite(c[:2]).all():
            raise LornaError(f"map centre must be a finite (x, y), got {center_xy!r}")
        base = np.round(c[[1, 0]] / self.r_base - 0.5 * self.n_base).astype(np.int64)
        return base << (self.n_layers - 1)

    def layer_origin(self, k: int) -> tuple[int, int]:
        """World (row, col) index of the window's first cell in layer k."""
        s = self.n_layers - 1 - k
        return int(self._origin[0] >> s), int(self._origin[1] >> s)

    def _view(self, arr: NDArray[Any], k: int) -> NDArray[Any]:
        n = self.sizes[k]
        return arr[self._offsets[k]:self._offsets[k + 1]].reshape(n, n)

    def _set_origin(self, origin: NDArray[np.int64]) -> None:
        self._origin = origin.copy()
        self._cache = None

    def _check_layer(self, k: int) -> int:
        if not isinstance(k, int | np.integer):
            raise LornaError(f"layer index must be an int, got {k!r}")
        kk = int(k) + (self.n_layers if k < 0 else 0)
        if not 0 <= kk < self.n_layers:
            raise LornaError(f"layer {k} does not exist; the map has layers 0..{self.n_layers - 1}")
        return kk

    # --- rolling -------------------------------------------------------------------------
    def recenter(self, center_xy: ArrayLike) -> int:
        """Move the window to be centred on ``center_xy`` (world metres, snapped to the
        coarsest cell). Clears the rows/columns of every layer that scroll out; copies
        nothing. Returns the number of cells cleared."""
        new = self._origin_for(center_xy)
        if (new == self._origin).all():
            return 0
        cleared = 0
        for k in range(self.n_layers):
            n = self.sizes[k]
            s = self.n_layers - 1 - k
            old_o, new_o = self._origin >> s, new >> s
            rows = _scrolled_out(int(old_o[0]), int(new_o[0]), n)
            cols = _scrolled_out(int(old_o[1]), int(new_o[1]), n)
            views = [self._view(a, k) for a in (self._S, self._mu, self._var, self._n, self._t)]
            if k == self.n_layers - 1 and self._U.size:  # the finest layer's clearance statistic
                views += [self._U.reshape(n, n), self._UW.reshape(n, n)]
            if self._Q.size:
                views.append(self._view(self._Q, k))
            for v in views:
                if rows.size:
                    v[rows, :] = 0
                if cols.size:
                    v[:, cols] = 0
            cleared += rows.size * n + cols.size * n - rows.size * cols.size
        self._set_origin(new)
        return cleared


def _scrolled_out(old: int, new: int, n: int) -> NDArray[np.int64]:
    """Storage indices of the world indices in [old, old+n) that are not in [new, new+n)."""
    d = new - old
    if abs(d) >= n:
        return np.arange(n)
    if d > 0:
        return np.arange(old, new) % n
    return np.arange(new + n, old + n) % n
