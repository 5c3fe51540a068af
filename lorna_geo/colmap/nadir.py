"""Dense map and landing sites of a nadir photo set from our refined poses — a thin glue
of the other areas' libraries (sfm.dense.dense_pair → map.MultiResMap → lsd.detect_sites →
lsd.write_detection), for the COLMAP comparison's end-to-end report. It writes the same
run-folder files as ``lorna-geo reconstruct`` (dem_layer{k}.npz, sites.json, debug.png,
cloud.ply is not written); use ``reconstruct`` where it is available — this exists so the
comparison does not depend on it.

Pairs: consecutive registered images whose baseline/depth ratio is in
[min_ratio, max_ratio] and whose optical axes agree within 10° (same flight leg).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lorna_geo.core.io import atomic_write_json
from lorna_geo.core.lander import load_lander
from lorna_geo.core.progress import ProgressFn, null_progress
from lorna_geo.dataset.contract import Dataset

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class NadirMapConfig:
    """min_ratio/max_ratio: baseline/depth band of a dense pair; finest_resolution_m and
    n_layers: the map; size_m: its window (default: the camera spread + 40 m);
    lander: preset name; dense_downscale: SGBM on images scaled by this."""

    min_ratio: float = 0.1
    max_ratio: float = 0.6
    finest_resolution_m: float = 0.2
    n_layers: int = 4
    size_m: float | None = None
    lander: str = "default"
    dense_downscale: float = 1.0
    num_disparities: int = 256


def nadir_map_and_sites(ds: Dataset, wTc: dict[str, np.ndarray], out: str | Path,
                        ground_z: float = 0.0, cfg: NadirMapConfig | None = None,
                        progress: ProgressFn = null_progress) -> dict[str, Any]:
    """Dense pairs → rolling map → landing sites, written to ``out``. ``ground_z``: rough
    ground height (world z, m; e.g. the median of the sparse points) for the depth band.
    Returns a summary."""
    from lorna_geo.lsd import write_detection
    from lorna_geo.lsd.detect import detect_sites
    from lorna_geo.map.config import MapConfig
    from lorna_geo.map.multires import MultiResMap
    from lorna_geo.sfm.config import DenseConfig
    from lorna_geo.sfm.dense import DegeneratePairError, dense_pair

    cfg = cfg or NadirMapConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = [f.image for f in ds.frames if f.image in wTc]
    idx = {f.image: k for k, f in enumerate(ds.frames)}
    C = np.array([wTc[n][:3, 3] for n in names])
    centre = C[:, :2].mean(axis=0)
    size = cfg.size_m or float(np.ptp(C[:, :2], axis=0).max() + 40.0)
    mcfg = MapConfig(n_layers=cfg.n_layers, finest_resolution_m=cfg.finest_resolution_m,
                     size_m=size)
    m = MultiResMap(mcfg, center_xy=centre)
    dcfg = DenseConfig(downscale=cfg.dense_downscale, num_disparities=cfg.num_disparities)
    summary: dict[str, Any] = {"pairs": [], "skipped_pairs": []}
    n_pts = 0
    for k in range(len(names) - 1):
        a, b = names[k], names[k + 1]
        A, B = wTc[a], wTc[b]
        base = float(np.linalg.norm(A[:3, 3] - B[:3, 3]))
        depth = float(A[2, 3] - ground_z)
        ratio = base / max(depth, 1e-6)
        axis_ok = float(A[:3, 2] @ B[:3, 2]) > np.cos(np.radians(10.0))
        if not (cfg.min_ratio <= ratio <= cfg.max_ratio and axis_ok):
            summary["skipped_pairs"].append({"pair": [a, b], "baseline_ratio": ratio,
                                             "axes_agree": axis_ok})
            continue
        try:
            res = dense_pair(ds.load_image(idx[a]), ds.load_image(idx[b]), ds.camera,
                             ds.camera, A, B, dcfg, depth_range_m=(0.5 * depth, 1.5 * depth))
        except DegeneratePairError as e:
            summary["skipped_pairs"].append({"pair": [a, b], "reason": str(e)})
            continue
        st = m.fuse(res.cloud, timestamp=float(k))
        n_pts += len(res.cloud.xyz)
        summary["pairs"].append({"pair": [a, b], "baseline_ratio": ratio,
                                 "points": int(len(res.cloud.xyz)),
                                 "accepted": int(getattr(st, "accepted", 0))})
        progress(k + 1, len(names) - 1, f"dense {a}+{b}")
    m.write_layers(out)
    layers = m.layer_dems()
    lander = load_lander(cfg.lander)
    det = detect_sites(layers, lander, altitude_m=float(np.median(C[:, 2]) - ground_z))
    write_detection(out, det, layers[det.layer] if det.layer >= 0 else layers[-1])
    summary.update({"points_fused": n_pts, "n_sites": len(det.sites), "layer": det.layer,
                    "reason": det.reason, "lander": cfg.lander})
    atomic_write_json(out / "nadir_map.json", summary)
    return summary
