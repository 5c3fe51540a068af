"""Read-out of :class:`MultiResMap`: pooling, DEMs and exports (DESIGN §4, §6).

Pooling up (children's observed states merged into their parent) and filling down
(unknown cells take their parent's μ, σ² inflated), cached until the next change; the
layers as world-order :class:`Dem` (also with the clearance statistic as height) and as
``dem_layer{k}.npz``, Open3D clouds / meshes and a debug image. Semantics in the module
docstring of :mod:`lorna_geo.map.multires`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lorna_geo.core.dem import Dem
from lorna_geo.map import omg
from lorna_geo.map.state import F64, MapState


class MapReadout(MapState):
    """The read-out of :class:`~lorna_geo.map.multires.MultiResMap` (module docstring)."""

    # --- pooling and export --------------------------------------------------------------
    def _pooled(self) -> list[tuple[F64, F64, NDArray[np.bool_]]]:
        """Per layer, in storage order: (μ, exported σ², observed) with pooling up and
        filling down applied; NaN where nothing is known."""
        if self._cache is not None:
            return self._cache
        L = self.n_layers
        mean_mode = self.cfg.sigma_export == "mean"

        def direct(k: int) -> tuple[tuple[F64, F64, F64], tuple[F64, F64, F64]]:
            S, mu, var = self._view(self._S, k), self._view(self._mu, k), self._view(self._var, k)
            if not mean_mode:
                return (S, mu, var), (S, mu, var)
            n = self._view(self._n, k)
            est = np.zeros_like(var)
            np.divide(var, n, out=est, where=n > 0)
            return (S, mu, var), (S, mu, est)

        # Pool up twice with the same weights: the mixtures (spread of the measurements,
        # used to fill children) and the estimates (children's μ uncertainty as mixture
        # components, so a parent's σ also holds the terrain relief between its children).
        mix: list[tuple[F64, F64, F64]] = [None] * L  # type: ignore[list-item]
        est: list[tuple[F64, F64, F64]] = [None] * L  # type: ignore[list-item]
        mix[L - 1], est[L - 1] = direct(L - 1)
        for k in range(L - 2, -1, -1):
            dm, de = direct(k)
            mix[k] = omg.merge(*dm, *omg.pool4(*mix[k + 1]))
            est[k] = omg.merge(*de, *omg.pool4(*est[k + 1])) if mean_mode else mix[k]
        out: list[tuple[F64, F64, NDArray[np.bool_]]] = []
        f = self.cfg.fill_variance_factor
        mix_parent: F64 | None = None
        for k in range(L):
            S, mu, var = mix[k]
            observed = S > 0
            fill = ~observed
            mu_v = np.where(observed, mu, np.nan)
            mix_v = np.where(observed, var, np.nan)
            exp_v = np.where(observed, est[k][2], np.nan) if mean_mode else mix_v.copy()
            if k > 0:
                # Each child takes its parent's values: four strided views, no upsampling.
                pmu, pmix = out[k - 1][0], f * mix_parent  # type: ignore[operator]
                for a in (0, 1):
                    for b in (0, 1):
                        w = fill[a::2, b::2]
                        np.copyto(mu_v[a::2, b::2], pmu, where=w)
                        np.copyto(mix_v[a::2, b::2], pmix, where=w)
                        np.copyto(exp_v[a::2, b::2], pmix, where=w)
            out.append((mu_v, exp_v, observed))
            mix_parent = mix_v
        self._cache = out
        self._cache_common = None
        return out

    def _pooled_common(self) -> list[F64] | None:
        """Per layer, in storage order: the shared error √Q / S of each cell's μ, pooled up
        and filled down as the module docstring says (0 where nothing is known); None when
        no fused cloud carried a shared error."""
        if not self._Q.size:
            return None
        if self._cache_common is not None and self._cache is not None:
            return self._cache_common
        L = self.n_layers
        amp: list[F64] = [np.empty(0)] * L  # √Q pooled up (the bound)
        wts: list[F64] = [np.empty(0)] * L  # S pooled up
        for k in range(L - 1, -1, -1):
            a, w = np.sqrt(self._view(self._Q, k)), self._view(self._S, k).copy()
            if k < L - 1:
                a = a + omg.sum4(amp[k + 1])
                w += omg.sum4(wts[k + 1])
            amp[k], wts[k] = a, w
        out: list[F64] = []
        for k in range(L):
            c = np.zeros_like(amp[k])
            np.divide(amp[k], wts[k], out=c, where=wts[k] > 0)
            if k > 0:
                for i in (0, 1):
                    for j in (0, 1):
                        np.copyto(c[i::2, j::2], out[k - 1], where=wts[k][i::2, j::2] <= 0)
            out.append(c)
        self._pooled()  # the common cache lives as long as the pooled one
        self._cache_common = out
        return out

    def _world_order(self, a: NDArray[Any], k: int) -> NDArray[Any]:
        """Layer k's storage-order (n, n) array ``a`` in world order: a fresh array rolled
        by the window origin, row ``(o_r + i) % n`` and column ``(o_c + j) % n`` of ``a`` at
        (i, j). Four block copies (the rotation's quadrants): indexing rows then columns
        by the rotated indices gathered element by element, 10-13 ms a 1024² layer against
        0.6 ms, and a layer is read out several times a run."""
        n = self.sizes[k]
        o_r, o_c = (o % n for o in self.layer_origin(k))
        r, c = n - o_r, n - o_c
        out = np.empty(a.shape, a.dtype)
        out[:r, :c] = a[o_r:, o_c:]
        out[:r, c:] = a[o_r:, :o_c]
        out[r:, :c] = a[:o_r, o_c:]
        out[r:, c:] = a[:o_r, :o_c]
        return out

    def layer_dem(self, k: int) -> Dem:
        """Layer k as a :class:`Dem` over the current window in world order (rows north,
        columns east): height = μ (m); sigma (m) = the uncertainty of μ (``sigma_export =
        "mean"``, default; module docstring) or the mixture's own √σ² (``"mixture"``);
        observed = direct or pooled-up
        measurements. Filled-from-parent cells are finite but not observed, their σ² the
        parent's mixture σ² × ``fill_variance_factor`` (the terrain spread under the parent
        is what a child may deviate by); unknown cells are NaN. sigma_abs (m): with the
        fused clouds' shared errors (module docstring), None if none carried one."""
        k = self._check_layer(k)
        mu, var, observed = self._pooled()[k]
        common = self._pooled_common()
        x0, y0 = self.origin_xy
        sigma = np.sqrt(self._world_order(var, k))
        sigma_abs = None
        if common is not None:
            sigma_abs = np.hypot(sigma, self._world_order(common[k], k))
        return Dem(self._world_order(mu, k), x0, y0, self.resolutions[k],
                   sigma=sigma, observed=self._world_order(observed, k), sigma_abs=sigma_abs)

    def layer_state(self, k: int) -> dict[str, NDArray[Any]]:
        """Direct (un-pooled) state of layer k in world order: S, mu, var, n, t."""
        k = self._check_layer(k)
        return {name: self._world_order(self._view(arr, k), k)
                for name, arr in (("S", self._S), ("mu", self._mu), ("var", self._var),
                                  ("n", self._n), ("t", self._t))}

    def layer_dems(self) -> list[Dem]:
        return [self.layer_dem(k) for k in range(self.n_layers)]

    def upper_dem(self, k: int = -1) -> Dem:
        """Layer k as :meth:`layer_dem` with the clearance statistic as height wherever it
        exists (MapConfig.upper_quantile > 0): the finest layer's cells take their averaged
        per-call height quantile, a coarser cell the highest of its finest cells; cells
        without the statistic keep μ. For belly clearance, where a cell mean flattens
        relief narrower than the cell. σ and observed are those of :meth:`layer_dem`."""
        k = self._check_layer(k)
        d = self.layer_dem(k)
        if not self._U.size:
            return d
        L = self.n_layers
        n = self.sizes[-1]
        with np.errstate(invalid="ignore", divide="ignore"):
            u = np.where(self._UW > 0, self._U / np.where(self._UW > 0, self._UW, 1.0), np.nan)
        u = self._world_order(u.reshape(n, n), L - 1)
        f = 2 ** (L - 1 - k)
        if f > 1:
            nk = self.sizes[k]
            blocks = u.reshape(nk, f, nk, f)
            has = np.isfinite(blocks).any(axis=(1, 3))
            u = np.where(has, np.nanmax(np.where(np.isfinite(blocks), blocks, -np.inf),
                                        axis=(1, 3)), np.nan)
        h = np.asarray(d.height)
        height = np.where(np.isfinite(u), u, h).astype(h.dtype)
        return Dem(height, d.x0, d.y0, d.resolution, d.sigma, d.observed)

    def n_observed(self) -> tuple[int, ...]:
        """Observed cells per layer."""
        return tuple(int(p[2].sum()) for p in self._pooled())

    def memory_bytes(self) -> int:
        """Bytes of the persistent cell state (not counting the pooled-view cache)."""
        return int(sum(a.nbytes for a in (self._S, self._mu, self._var, self._n, self._t, self._Q,
                                          self._P)))

    def write_layers(self, run_dir: str | Path) -> list[Path]:
        """Write ``dem_layer{k}.npz`` (DESIGN §4) for every layer; returns the paths."""
        run_dir = Path(run_dir)
        paths = []
        for k in range(self.n_layers):
            p = run_dir / f"dem_layer{k}.npz"
            self.layer_dem(k).save_npz(p)
            paths.append(p)
        return paths

    def export_cloud(self, k: int = -1, observed_only: bool = True) -> Any:
        """Layer k as an ``open3d.t.geometry.PointCloud`` (cell centres, μ heights, colours
        from σ, ``sigma`` attribute)."""
        from lorna_geo.map import open3d_io

        return open3d_io.dem_to_cloud(self.layer_dem(k), observed_only)

    def export_mesh(self, k: int = -1) -> Any:
        """Layer k as an ``open3d.t.geometry.TriangleMesh`` over the known cells (vertex
        colours from σ)."""
        from lorna_geo.map import open3d_io

        return open3d_io.dem_to_mesh(self.layer_dem(k))

    def debug_image(self, path: str | Path) -> None:
        """PNG of every layer's height and uncertainty."""
        from lorna_geo.map.debug import plot_layers

        plot_layers(self.layer_dems(), path)

