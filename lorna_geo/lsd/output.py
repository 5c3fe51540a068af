"""Writing a detection into a run folder (DESIGN §4): ``sites.json``, ``candidates.json``
(sites under ``lsd.min_p_safe``), ``safe_map.npz``,
``safe_map.png`` and ``debug.png`` (DEM | uncertainty | landing map with the chosen
sites, after the thesis' figure 4.8). Every file is written atomically."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lorna_geo.core.dem import Dem
from lorna_geo.core.extras import matplotlib_pyplot
from lorna_geo.core.io import atomic_path, atomic_save_npz
from lorna_geo.core.landing_site import save_sites
from lorna_geo.lsd.detect import Detection

# the PNGs show a map at most this many samples a side: several times the pixels a panel
# has, and matplotlib's resampling of a 4000² map (a photo survey's) took 13 s a run
PLOT_MAX_SAMPLES = 1200


def _plot_view(a: NDArray[Any]) -> NDArray[Any]:
    """Every k-th cell of ``a`` (k ≥ 1) so that neither side exceeds PLOT_MAX_SAMPLES:
    what nearest-neighbour display of the whole grid would show at the PNG's size."""
    k = max(1, -(-max(a.shape[:2]) // PLOT_MAX_SAMPLES))
    return a[::k, ::k] if k > 1 else a


def write_detection(run_dir: str | Path, detection: Detection, dem: Dem | None = None) -> list[Path]:
    """Write the detection's files into ``run_dir``; ``dem`` (default: the chosen layer)
    is the one drawn in ``debug.png``. Returns the written paths: without matplotlib (the
    ``plots`` extra, absent on the vehicle) the two PNGs are left out, logged once."""
    out = Path(run_dir)
    out.mkdir(parents=True, exist_ok=True)
    sm = detection.safe_map
    safe = np.asarray(sm.safe if sm.safe is not None else np.zeros(sm.shape, bool), bool)
    paths = [out / "sites.json", out / "safe_map.npz", out / "safe_map.png", out / "debug.png",
             out / "candidates.json"]
    save_sites(paths[0], detection.sites)
    save_sites(paths[4], detection.candidates)
    atomic_save_npz(paths[1], safe=safe, x0=sm.x0, y0=sm.y0, resolution=sm.resolution)
    plt = matplotlib_pyplot("safe_map.png and debug.png")
    if plt is None:
        return paths[:2]
    from matplotlib.colors import ListedColormap

    extent = sm.extent
    known = np.isfinite(np.asarray(sm.height, float))
    if sm.observed is not None:
        known &= np.asarray(sm.observed, bool)
    # 0 unknown (grey), 1 hazard (red), 2 safe (green)
    cls = np.where(~known, 0, np.where(safe, 2, 1))
    cmap = ListedColormap(["#808080", "#c0392b", "#27ae60"])
    sx = [s.position[0] for s in detection.sites]
    sy = [s.position[1] for s in detection.sites]

    fig, ax = plt.subplots(figsize=(6, 6))
    ax.imshow(_plot_view(cls), origin="lower", extent=extent, cmap=cmap, vmin=0, vmax=2,
              interpolation="nearest")
    ax.plot(sx, sy, "x", color="#1f4fff", ms=9, mew=2)
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_title(f"landing map, layer {detection.layer}: {len(detection.sites)} sites")
    with atomic_path(paths[2]) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)

    d = dem if dem is not None else sm
    fig, axs = plt.subplots(1, 3, figsize=(16, 5.4))
    h = np.where(np.isfinite(np.asarray(d.height, float)), d.height, np.nan)
    im = axs[0].imshow(_plot_view(h), origin="lower", extent=d.extent, cmap="jet")
    fig.colorbar(im, ax=axs[0], fraction=0.046, label="height (m)")
    axs[0].set_title("DEM")
    unc = detection.uncertainty_m if d is sm and sm.sigma is None else (
        d.sigma if d.sigma is not None else np.zeros(d.shape))
    im = axs[1].imshow(_plot_view(np.where(np.isfinite(h), unc, np.nan)), origin="lower",
                       extent=d.extent, cmap="viridis")
    fig.colorbar(im, ax=axs[1], fraction=0.046, label="1-σ (m)")
    axs[1].set_title("uncertainty")
    axs[2].imshow(_plot_view(cls), origin="lower", extent=extent, cmap=cmap, vmin=0, vmax=2,
                  interpolation="nearest")
    axs[2].plot(sx, sy, "x", color="#1f4fff", ms=9, mew=2)
    for k, s in enumerate(detection.sites[:5]):
        axs[2].annotate(str(k + 1), (s.position[0], s.position[1]), color="white", fontsize=8,
                        xytext=(4, 4), textcoords="offset points")
    title = "landing map (green safe) + sites"
    axs[2].set_title(title + (f"\n{detection.reason}" if detection.reason else ""), fontsize=9)
    for a in axs:
        a.set_xlabel("x (m)")
    axs[0].set_ylabel("y (m)")
    fig.tight_layout()
    with atomic_path(paths[3]) as tmp:
        fig.savefig(tmp, format="png", dpi=90)
    plt.close(fig)
    return paths
