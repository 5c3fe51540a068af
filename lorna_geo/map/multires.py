"""Rolling multi-resolution elevation map of OMG cells (DESIGN §6).

Geometry
--------
Layer k (0 = coarsest … L−1 = finest) has resolution r_k = r_f·2^(L−1−k) and N_k = N_0·2^k
cells a side, so every layer spans the same square window and each cell of layer k is
2×2 cells of layer k+1. World cell indices are anchored at the world origin: cell (i, j)
of layer k covers x ∈ [j·r_k, (j+1)·r_k), y ∈ [i·r_k, (i+1)·r_k) (row i grows north,
column j east — the DESIGN §4 convention); a point's index in the one layer it goes to is
(⌊y / r_k⌋, ⌊x / r_k⌋). Parent/child relations are integer arithmetic on indices
(parent = child // 2), so the layers nest exactly.

Rolling buffer
--------------
As grid_map: a cell of world index w lives at storage index w mod N_k of its layer. The
window origin moves in whole coarsest cells; then (w mod 2N)//2 = (w//2) mod N, so the
storage arrays of all layers stay aligned 2×2 → 1 and pooling works directly on storage.
:meth:`MultiResMap.recenter` clears only the rows/columns that scroll out; nothing moves.

State and fusion
----------------
Per layer, in contiguous arrays (views into one float64 buffer per quantity): the OMG
state (S, μ, σ²) of the measurements fused *directly* into that layer, the number of
fused measurements and the time of the last update. A point goes to the finest layer
whose cell is not smaller than its footprint (level of detail; points coarser than the
coarsest layer go to layer 0). A call of :meth:`MultiResMap.fuse_arrays` is one batch:
per-cell sums (np.bincount) merged into the state, equal to sequential fusion to
rounding, in any order (see :mod:`lorna_geo.map.omg`).

Outlier gate (batch semantics): a point is rejected when the cell it goes to held at
least ``gate_min_fusions`` measurements *before this call* and (x − μ)² > g²·σ² with that
pre-call (μ, σ²). Points of one call never gate each other, so a batch is independent of
its order; fusing points one call each equals fusing them in one call whenever the gate
rejects nothing either way.

Pooling (computed on demand, cached until the next change)
----------------------------------------------------------
Up: the *observed* state of layer k is its direct state merged with the pooled mixture of
its children's observed states (children as mixture components, weights S), from the
finest layer up — as if every finer measurement had also been fused into the coarser
cell. Down: a cell with no observed state takes its parent's (observed or filled) μ with
σ² inflated by ``fill_variance_factor``, from the coarsest layer down. The exported
:class:`Dem` keeps ``observed`` (direct or pooled-up measurements) distinct from filled
cells; cells no layer knows are NaN.

Exported uncertainty: the cell state is the OMG mixture (S, μ, σ²) of DESIGN §6, whose σ²
is the spread of the measurements (noise + disagreement) and does not shrink with more
agreeing measurements. ``Dem.sigma`` is by default the uncertainty of the height estimate
μ: √(σ²/n) for a cell's own n measurements — it declines as measurements agree (thesis
§4.2.2: "the DEM's terrain estimate converges") and grows when they disagree — and for a
pooled-up cell the mixture of its children's estimates (weights S, component variance the
child's σ²/n), so a parent's σ also holds the relief between its children.
``MapConfig.sigma_export = "mixture"`` exports the mixture's √σ² instead.

Shared (pose) errors: a stereo pair's points share the error of its two poses (DESIGN §5,
``PointCloud.sigma_common``); averaging them does not shrink it. Per cell the map keeps
Q = Σ_clouds P², P = Σ_points w·σ_common (w = 1/σ², the cloud's points in the cell), so
that √Q / S is the shared error of the cell's μ (clouds independent of each other). A
pooled-up parent takes √Q_direct + Σ_children √Q (the bound for children seen by the same
clouds, exact when one cloud covers them; the shared error is common across neighbours),
a filled child its parent's. ``Dem.sigma_abs`` = √(sigma² + (√Q / S)²): the uncertainty of
the absolute height. ``Dem.sigma`` leaves the shared term out: it moves a footprint's
plane, not the relief roughness and p_safe are read from.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from lorna_geo.core import config as _cfg
from lorna_geo.core.errors import DatasetError
from lorna_geo.core.io import atomic_path
from lorna_geo.core.pointcloud import PointCloud
from lorna_geo.map.config import MapConfig
from lorna_geo.map.fusion import FuseStats, MapFusion, _cell_quantiles
from lorna_geo.map.readout import MapReadout
from lorna_geo.map.state import F64, MapState, _check_config, _scrolled_out

# The split (state, fusion, readout) is an implementation detail: everything imported
# from here before it still is.
__all__ = ["STATE_VERSION", "F64", "FuseStats", "MapState", "MultiResMap", "_cell_quantiles",
           "_check_config", "_scrolled_out"]

log = logging.getLogger(__name__)

STATE_VERSION = 1


class MultiResMap(MapFusion, MapReadout):
    """The rolling multi-resolution OMG map. See the module docstring for the semantics.

    ``center_xy``: world (x, y) in metres the window is centred on (snapped to whole
    coarsest cells). Geometry and rolling (:meth:`recenter`) in
    :class:`~lorna_geo.map.state.MapState`, fusion internals in
    :class:`~lorna_geo.map.fusion.MapFusion`, read-out (:meth:`layer_dem`,
    :meth:`upper_dem`, exports) in :class:`~lorna_geo.map.readout.MapReadout`."""

    # --- fusion --------------------------------------------------------------------------
    def fuse(self, cloud: Any, timestamp: float = 0.0) -> FuseStats:
        """Fuse a world-frame cloud: our :class:`PointCloud` or an
        ``open3d.t.geometry.PointCloud`` (``positions`` plus optional ``sigma`` and
        ``footprint`` attributes, metres). Optional Open3D voxel downsampling and
        statistical outlier removal first (``MapConfig.voxel_size_m``,
        ``outlier_nb_neighbors``)."""
        from lorna_geo.map import open3d_io

        xyz, sigma, fp, common, removed = open3d_io.prepare_cloud(cloud, self.cfg)
        st = self.fuse_arrays(xyz, sigma, fp, timestamp, sigma_common=common)
        return dataclasses.replace(st, filtered_open3d=removed) if removed else st

    def fuse_cloud(self, cloud: PointCloud, timestamp: float = 0.0) -> FuseStats:
        """Fuse our PointCloud directly (no Open3D filtering)."""
        return self.fuse_arrays(cloud.xyz, cloud.sigma, cloud.footprint, timestamp,
                                sigma_common=cloud.sigma_common)

    def fuse_arrays(self, xyz: ArrayLike, sigma: ArrayLike, footprint: ArrayLike,
                    timestamp: float = 0.0, sigma_common: ArrayLike | None = None) -> FuseStats:
        """Fuse world points as one batch.

        xyz: (N, 3) m (ENU world); sigma: (N,) or scalar, 1-σ height uncertainty (m);
        footprint: (N,) or scalar, ground size of the pixel (m) — level-of-detail key;
        timestamp: s; sigma_common: None or (N,) or scalar ≥ 0 (m), the error the batch's
        points share (module docstring; ``Dem.sigma_abs``). Points with non-finite
        coordinates or sigma/footprint not finite and positive are rejected and counted;
        they never touch a cell. Points outside the window are counted and dropped. The
        gate is described in the module docstring."""
        st = self._fuse_arrays(xyz, sigma, footprint, timestamp)
        if sigma_common is not None and st.accepted:
            self._fuse_common(np.asarray(xyz, dtype=np.float64), sigma, footprint, sigma_common)
        return st

    # --- persistence ---------------------------------------------------------------------
    def save(self, path: str | Path) -> None:
        """The complete state (config, window, every cell) as one npz, atomically."""
        cfg_json = json.dumps(dataclasses.asdict(self.cfg))
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            np.savez_compressed(f, version=STATE_VERSION, config=np.array(cfg_json),
                                origin=self._origin, S=self._S, mu=self._mu, var=self._var,
                                n=self._n, t=self._t, U=self._U, UW=self._UW, Q=self._Q)

    @classmethod
    def load(cls, path: str | Path) -> MultiResMap:
        path = Path(path)
        if not path.is_file():
            raise DatasetError(path, "map state file not found")
        try:
            z = np.load(path)
            cfg = _cfg.from_dict(MapConfig, json.loads(str(z["config"])), "map")
            m = cls(cfg)
            for name in ("S", "mu", "var", "n", "t"):
                a = z[name]
                if a.shape != (m.n_cells,):
                    raise DatasetError(path, f"has {a.shape} cells, config implies {m.n_cells}",
                                       field=name)
                getattr(m, f"_{name}")[:] = a
            for name in ("U", "UW"):  # the clearance statistic (absent in older files)
                if name in z.files and z[name].shape == getattr(m, f"_{name}").shape:
                    getattr(m, f"_{name}")[:] = z[name]
            if "Q" in z.files and z["Q"].shape == (m.n_cells,):  # shared errors (newer files)
                m._Q = np.array(z["Q"], dtype=np.float64)
                m._P = np.zeros_like(m._Q)
            origin = np.asarray(z["origin"], dtype=np.int64).reshape(-1)
            if origin.shape != (2,) or np.any(origin % (1 << (m.n_layers - 1))):
                raise DatasetError(path, f"window origin {origin.tolist()} is not a whole "
                                   "number of coarsest cells", field="origin")
            m._set_origin(origin)
            m._n_max = int(m._n.max()) if m._n.size else 0
        except KeyError as e:
            raise DatasetError(path, "not a map state file (missing array)", field=str(e)) from e
        except (ValueError, OSError) as e:
            raise DatasetError(path, f"not a readable map state npz ({e})") from e
        return m

