"""Plots and ``report.md`` of a COLMAP comparison (matplotlib, Agg backend).

Plots: top-down camera paths, per-camera error histograms, reprojection-error histograms,
DEM difference images, and for nadir sets with a reconstruct run the landing sites on an
orthophoto-like mosaic of the images (each ground cell coloured from the nearest camera,
projected through its refined pose onto the DEM).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from numpy.typing import NDArray

from lorna_geo.core.io import atomic_path

if TYPE_CHECKING:
    from lorna_geo.colmap.evaluate import Comparison
    from lorna_geo.core.dem import Dem
    from lorna_geo.dataset.contract import Dataset

F64 = NDArray[np.float64]


def _plt():  # noqa: ANN202 - matplotlib module
    from lorna_geo.core.extras import require

    # the comparison report is plots: without matplotlib a MissingExtraError (exit 2)
    require("matplotlib", "the COLMAP comparison's plots", "colmap").use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    _plt().close(fig)


def _centres(wTc: dict[str, F64], names: list[str]) -> F64:
    return np.array([wTc[n][:3, 3] for n in names if n in wTc]).reshape(-1, 3)


def plot_cameras(comp: Comparison, path: Path) -> None:
    """Top-down (x, y) camera centres: reference, ours, COLMAP after Sim(3)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 6))
    names = [f.image for f in comp.dataset.frames]
    if comp.gt is not None:
        sets = [("ground truth", comp.gt, "k", "s"),
                ("ours (Sim(3) to truth)", comp.ours_in_gt.wTc if comp.ours_in_gt else {}, "C0", "o"),
                ("COLMAP (Sim(3) to truth)", comp.colmap_in_gt.wTc if comp.colmap_in_gt else {},
                 "C3", "+")]
        title = "camera centres, ground-truth frame"
    else:
        priors = {f.image: f.wTc for f in comp.dataset.frames}
        sets = [("priors (GPS)", priors, "0.5", "x"),
                ("ours", comp.ours.wTc if comp.ours else {}, "C0", "o"),
                ("COLMAP (Sim(3) to ours)", comp.colmap_in_ours.wTc if comp.colmap_in_ours else {},
                 "C3", "+")]
        title = "camera centres, local ENU (x east, y north)"
        ref = comp.dems.get("reference")
        if ref is not None:
            x0, x1, y0, y1 = ref.extent
            ax.imshow(ref.height, origin="lower", extent=(x0, x1, y0, y1), cmap="terrain",
                      alpha=0.6)
    for label, wTc, col, mk in sets:
        c = _centres(wTc, names)
        if len(c):
            ax.plot(c[:, 0], c[:, 1], mk + "-", color=col, label=label, ms=7, lw=0.8,
                    mfc="none" if mk == "o" else None)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    _save(fig, path)


def plot_error_hists(comp: Comparison, path: Path) -> bool:
    """Per-camera rotation / position errors after Sim(3) (vs truth, else ours vs COLMAP)."""
    rep = comp.report
    series = []
    for k in ("ours", "colmap"):
        m = rep.get(k, {}).get("vs_ground_truth")
        if m:
            series.append((k, m["per_camera"]))
    ref = "ground truth"
    if not series and "ours_vs_colmap" in rep:
        series = [("ours vs COLMAP", rep["ours_vs_colmap"]["per_camera"])]
        ref = "COLMAP"
    if not series:
        return False
    plt = _plt()
    fig, axs = plt.subplots(1, 2, figsize=(10, 3.6))
    for label, pc in series:
        r = np.array([x for x in pc["rotation_angle_error_deg"] if x is not None])
        p = np.array([x for x in pc["translation_error_distance"] if x is not None])
        axs[0].hist(r, bins=15, alpha=0.6, label=label)
        axs[1].hist(p, bins=15, alpha=0.6, label=label)
    axs[0].set_xlabel("rotation_angle_error_deg")
    axs[1].set_xlabel("translation_error_distance (m)")
    for a in axs:
        a.set_ylabel("cameras")
        a.legend(fontsize=8)
    fig.suptitle(f"per-camera errors after Sim(3), vs {ref}")
    _save(fig, path)
    return True


def plot_reprojection(comp: Comparison, path: Path) -> bool:
    runs = [r for r in (comp.ours, comp.colmap) if r is not None and len(r.obs_uv)]
    if not runs:
        return False
    plt = _plt()
    fig, axs = plt.subplots(1, 2, figsize=(10, 3.6))
    for r in runs:
        e = r.reprojection_errors_px()
        e = e[np.isfinite(e)]
        axs[0].hist(np.clip(e, 0, 4), bins=40, alpha=0.6, label=r.name)
        tl = r.track_lengths()
        tl = tl[tl >= 2]
        axs[1].hist(tl, bins=np.arange(1.5, max(3, tl.max() if tl.size else 3) + 1.5), alpha=0.6,
                    label=r.name)
    axs[0].set_xlabel("reprojection_errors_px (clipped at 4)")
    axs[1].set_xlabel("3d_track_lengths")
    for a in axs:
        a.legend(fontsize=8)
    _save(fig, path)
    return True


def plot_dems(comp: Comparison, path: Path) -> bool:
    if not comp.dem_diffs:
        return False
    plt = _plt()
    items = list(comp.dem_diffs.items())
    cols = min(3, len(items))
    rows = (len(items) + cols - 1) // cols
    fig, axs = plt.subplots(rows, cols, figsize=(5.5 * cols, 4.6 * rows), squeeze=False)
    for ax in axs.ravel()[len(items):]:
        ax.axis("off")
    any_dem = next(iter(comp.dems.values()))
    for ax, (k, d) in zip(axs.ravel(), items, strict=False):
        a_name = k.split("-")[0]
        dem = comp.dems.get(a_name, any_dem)
        x0, x1, y0, y1 = dem.extent
        v = d[np.isfinite(d)]
        med = float(np.median(v)) if v.size else 0.0
        lim = float(np.percentile(np.abs(v - med), 95)) if v.size else 1.0
        im = ax.imshow(d - med, origin="lower", extent=(x0, x1, y0, y1), cmap="RdBu_r",
                       vmin=-lim, vmax=lim)
        ax.set_title(f"{k} (median {med:+.2f} m removed)", fontsize=9)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        fig.colorbar(im, ax=ax, shrink=0.8, label="m")
    _save(fig, path)
    return True


def mosaic(comp: Comparison, dem: Dem, resolution: float = 0.1, max_size: int = 1400,
           cache: dict[tuple[str, int], NDArray[np.uint8]] | None = None
           ) -> tuple[NDArray[np.uint8], tuple[float, float, float, float]]:
    """:func:`mosaic_image` of a comparison's dataset through our refined poses (priors
    where unregistered)."""
    ds = comp.dataset
    poses = dict({f.image: f.wTc for f in ds.frames}, **(comp.ours.wTc if comp.ours else {}))
    return mosaic_image(ds, poses, dem, resolution, max_size, cache)


#: decoded photos :func:`mosaic_image` keeps between calls given one ``cache`` (the site
#: close-ups come back to the same few)
MOSAIC_CACHE_IMAGES = 4


def mosaic_image(ds: Dataset, poses: dict[str, F64], dem: Dem, resolution: float = 0.1,
                 max_size: int = 1400, cache: dict[tuple[str, int], NDArray[np.uint8]] | None = None
                 ) -> tuple[NDArray[np.uint8], tuple[float, float, float, float]]:
    """Orthophoto-like mosaic (H, W, 3) RGB over ``dem``'s extent and that extent
    (x0, x1, y0, y1, m): each ground cell takes the colour of the camera whose centre is
    horizontally nearest, projected through its pose in ``poses`` (name → wTc); heights
    from the DEM (holes: its median). ``cache``: decoded photos kept across calls (at most
    :data:`MOSAIC_CACHE_IMAGES`)."""
    x0, x1, y0, y1 = dem.extent
    res = max(resolution, (x1 - x0) / max_size, (y1 - y0) / max_size)
    W, H = int((x1 - x0) / res), int((y1 - y0) / res)
    xs = x0 + (np.arange(W) + 0.5) * res
    ys = y0 + (np.arange(H) + 0.5) * res
    X, Y = np.meshgrid(xs, ys)
    Z = dem.sample(X, Y)
    fill = float(np.nanmedian(dem.height))
    Z = np.where(np.isfinite(Z), Z, fill)
    names = [f.image for f in ds.frames]
    C = np.array([poses[n][:3, 3] for n in names])
    from scipy.spatial import cKDTree

    nearest = cKDTree(C[:, :2]).query(np.column_stack([X.ravel(), Y.ravel()]))[1].reshape(X.shape)
    out = np.zeros((H, W, 3), np.uint8)
    # the photos need not be read finer than the mosaic samples them: JPEG's reduced
    # decode (1/2, 1/4, 1/8) while that keeps ≥ 1.5 image pixels per mosaic cell
    height = float(np.median(C[:, 2])) - fill
    if height > 0:
        need = ds.camera.width * 1.5 * (height / ds.camera.focal_px) / res
        k = int(np.clip(np.floor(np.log2(ds.camera.width / max(need, 1.0))), 0, 3))
        ds = ds.at_width(ds.camera.width // 2 ** k) if k else ds
    cam = ds.camera
    for k, n in enumerate(names):
        m = nearest == k
        if not m.any():
            continue
        T = poses[n]
        P = np.stack([X[m], Y[m], Z[m]], axis=1)
        pc = (P - T[:3, 3]) @ T[:3, :3]
        uv = cam.project(pc)
        key = (str(ds.image_path(k)), cam.width)
        img = cache.get(key) if cache is not None else None
        if img is None:
            img = ds.load_image(k)
            if cache is not None:
                while len(cache) >= MOSAIC_CACHE_IMAGES:
                    cache.pop(next(iter(cache)))
                cache[key] = img
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        fin = np.isfinite(uv).all(axis=1)  # NaN behind the camera (an oblique view's sky)
        u = np.rint(np.where(fin, uv[:, 0], -1.0)).astype(int)
        v = np.rint(np.where(fin, uv[:, 1], -1.0)).astype(int)
        ok = fin & (u >= 0) & (u < img.shape[1]) & (v >= 0) & (v < img.shape[0])
        rows, cols = np.nonzero(m)
        out[rows[ok], cols[ok]] = img[v[ok], u[ok], :3][:, ::-1]
    return out, (x0, x0 + W * res, y0, y0 + H * res)


def plot_sites_on_mosaic(comp: Comparison, run_dir: Path, path: Path,
                         footprint_radius_m: float = 1.0) -> dict[str, Any] | None:
    """Landing sites of a reconstruct run (sites.json) over the mosaic, each drawn as the
    lander's footprint (``footprint_radius_m``); returns the sites drawn (position, size =
    the safe margin around the footprint) or None."""
    sites_path = run_dir / "sites.json"
    if not sites_path.is_file():
        return None
    sites = json.loads(sites_path.read_text()).get("sites", [])
    dem = comp.dems.get("ours_dense") or comp.dems.get("reference") or comp.dems.get("ours_sparse")
    if dem is None:
        return None
    img, ext = mosaic(comp, dem)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 9))
    ax.imshow(img, origin="lower", extent=ext)
    for k, s in enumerate(sites):
        x, y = s["position"][0], s["position"][1]
        r = footprint_radius_m
        ax.add_patch(plt.Circle((x, y), r, fill=False, color="yellow" if k else "red", lw=2))
        ax.text(x + r, y + r, str(k + 1), color="yellow", fontsize=9)
    if comp.ours is not None:
        c = _centres(comp.ours.wTc, comp.ours.images)
        ax.plot(c[:, 0], c[:, 1], "c.-", lw=0.6, ms=4, label="our cameras")
        ax.legend(fontsize=8, loc="upper left")
    ax.set_xlim(ext[0], ext[1])
    ax.set_ylim(ext[2], ext[3])
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_title(f"landing sites ({len(sites)}, best = red, numbered by rank; circles = the "
                 f"{2 * footprint_radius_m:g} m footprint) on the image mosaic", fontsize=10)
    _save(fig, path)
    return {"n_sites": len(sites), "sites": [{"rank": k + 1, "position": s["position"],
                                               "size_m": s.get("size_m")} for k, s in enumerate(sites)]}


def plot_site_closeups(comp: Comparison, sites: list[dict[str, Any]], path: Path,
                       half_m: float = 6.0, n_max: int = 10,
                       footprint_radius_m: float = 1.0) -> bool:
    """Close-ups (±``half_m``) of the mosaic at 3 cm around each site, for checking what
    the sites fell on (lawn, road, rocks, trees, water): solid circle = the lander's
    footprint, dashed = footprint + the site's safe margin (``size_m``)."""
    from lorna_geo.core.dem import Dem

    sites = sites[:n_max]
    if not sites:
        return False
    plt = _plt()
    cols = min(5, len(sites))
    rows = (len(sites) + cols - 1) // cols
    fig, axs = plt.subplots(rows, cols, figsize=(4 * cols, 4.2 * rows), squeeze=False)
    for ax in axs.ravel():
        ax.axis("off")
    cache: dict[tuple[str, int], NDArray[np.uint8]] = {}
    for k, (ax, st) in enumerate(zip(axs.ravel(), sites, strict=False)):
        x, y, z = st["position"]
        n = int(2 * half_m / 0.2)
        d = Dem(np.full((n, n), z, np.float32), x - half_m, y - half_m, 0.2)
        img, ext = mosaic(comp, d, resolution=0.03, cache=cache)
        ax.axis("on")
        ax.imshow(img, origin="lower", extent=ext)
        r = footprint_radius_m
        margin = float(st.get("size_m", 0.0))
        ax.add_patch(plt.Circle((x, y), r, fill=False, color="red", lw=2))
        ax.add_patch(plt.Circle((x, y), r + margin, fill=False, color="yellow", lw=1, ls="--"))
        ax.set_title(f"site {k + 1} ({x:.1f}, {y:.1f}) margin {margin:.1f} m", fontsize=9)
    _save(fig, path)
    return True


def make_plots(comp: Comparison, out: Path, ours_run: str | Path | None = None,
               footprint_radius_m: float = 1.0) -> dict[str, str]:
    """All plots into ``out``; returns {what: file name}. With a reference cloud the sites
    also get :func:`~lorna_geo.colmap.metrics.site_reference_stats` in the report
    (``sites_reference_check``)."""
    plots: dict[str, str] = {}
    if comp.ours is not None or comp.colmap is not None:
        plot_cameras(comp, out / "cameras_topdown.png")
        plots["cameras_topdown"] = "cameras_topdown.png"
    if plot_error_hists(comp, out / "pose_errors.png"):
        plots["pose_errors"] = "pose_errors.png"
    if plot_reprojection(comp, out / "reprojection_tracks.png"):
        plots["reprojection_tracks"] = "reprojection_tracks.png"
    if plot_dems(comp, out / "dem_difference.png"):
        plots["dem_difference"] = "dem_difference.png"
    if ours_run is not None:
        rd = Path(ours_run)
        if (rd / "debug.png").is_file():
            shutil.copyfile(rd / "debug.png", out / "ours_debug.png")
            plots["ours_debug"] = "ours_debug.png"
        drawn = plot_sites_on_mosaic(comp, rd, out / "sites_on_mosaic.png", footprint_radius_m)
        if drawn is not None:
            plots["sites_on_mosaic"] = "sites_on_mosaic.png"
            comp.report["sites_drawn"] = drawn
            sites = json.loads((rd / "sites.json").read_text()).get("sites", [])
            if plot_site_closeups(comp, sites, out / "sites_closeups.png",
                                  footprint_radius_m=footprint_radius_m):
                plots["sites_closeups"] = "sites_closeups.png"
            if comp.reference_cloud is not None and sites:
                from lorna_geo.colmap.metrics import site_reference_stats

                comp.report["sites_reference_check"] = site_reference_stats(
                    sites, comp.reference_cloud, footprint_radius_m)
    return plots


def _f(v: Any, nd: int = 4) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.{nd}g}"
    return str(v)


def _med(d: dict[str, Any] | None, key: str) -> Any:
    if not d or key not in d:
        return None
    v = d[key]
    return v.get("median") if isinstance(v, dict) else v


def _lens_line(rep: dict[str, Any]) -> str:
    """How each side treated the camera (``rep[side]["camera"]``)."""
    cams = {k: rep[k]["camera"] for k in ("ours", "colmap") if "camera" in rep.get(k, {})}
    if not any("dist" in c for c in cams.values()):
        return "Both with the same fixed intrinsics."
    parts = []
    for k, c in cams.items():
        k1, k2 = (c.get("dist") or [0.0, 0.0])[:2]
        parts.append(f"{k} f {c['fx']:.1f} px, k1 {k1:+.4f}, k2 {k2:+.4f}")
    return ("The lens calibrated by each (f, k1, k2; COLMAP's RADIAL with the GPS positions "
            "in its bundle adjustment): " + "; ".join(parts) + ".")


def markdown(comp: Comparison, plots: dict[str, str]) -> str:
    rep = comp.report
    L = [f"# COLMAP comparison — {Path(rep['dataset']).name}", "",
         f"{rep['images']} images. Metric names as GTSfM. Ours = priors + OpenCV SIFT + GTSAM "
         "BA (lorna_geo.sfm.ba); COLMAP = pycolmap incremental mapping. " + _lens_line(rep), ""]
    L += ["## Timings and registration", "", "| | ours | colmap |", "|---|---|---|"]
    o, c = rep.get("ours", {}), rep.get("colmap", {})
    L.append(f"| seconds | {_f(o.get('seconds'))} | {_f(c.get('seconds'))} |")
    stages = sorted(set(o.get("stages_seconds", {})) | set(c.get("stages_seconds", {})))
    for s in stages:
        L.append(f"| &nbsp; {s} (s) | {_f(o.get('stages_seconds', {}).get(s))} | "
                 f"{_f(c.get('stages_seconds', {}).get(s))} |")
    L.append(f"| registered_images | {_f(o.get('registered_images'))} | "
             f"{_f(c.get('registered_images'))} |")
    for k in ("number_tracks",):
        L.append(f"| {k} | {_f(o.get(k))} | {_f(c.get(k))} |")
    for k in ("3d_track_lengths", "reprojection_errors_px"):
        L.append(f"| {k} (median / mean) | {_f(_med(o, k))} / {_f((o.get(k) or {}).get('mean'))} | "
                 f"{_f(_med(c, k))} / {_f((c.get(k) or {}).get('mean'))} |")
    if "speedup_colmap_over_ours" in rep:
        L += ["", f"COLMAP / ours wall time: **{rep['speedup_colmap_over_ours']:.2f}×** (same run)."]
    unreg = {k: rep[k].get("unregistered_images") for k in ("ours", "colmap") if k in rep}
    for k, u in unreg.items():
        if u:
            L.append(f"\n{k} did not register: {', '.join(u)}")
    if any("vs_ground_truth" in rep.get(k, {}) for k in ("ours", "colmap")):
        L += ["", "## Against ground truth (each after its own Sim(3))", "",
              "| metric | ours | colmap |", "|---|---|---|"]
        og, cg = o.get("vs_ground_truth", {}), c.get("vs_ground_truth", {})
        for k in ("rotation_angle_error_deg", "translation_error_distance",
                  "relative_rotation_angle_error_deg", "relative_translation_angle_error_deg"):
            L.append(f"| {k} (median) | {_f(_med(og, k))} | {_f(_med(cg, k))} |")
        for k in og:
            if k.startswith("pose_auc_@"):
                L.append(f"| {k} | {_f(og.get(k))} | {_f(cg.get(k))} |")
        L.append(f"| scene depth (m) | {_f(o.get('scene_depth_m'))} | {_f(c.get('scene_depth_m'))} |")
        L.append(f"| position error / depth (%) | {_f(o.get('position_error_pct_of_depth'))} | "
                 f"{_f(c.get('position_error_pct_of_depth'))} |")
        if "priors_vs_ground_truth" in rep:
            p = rep["priors_vs_ground_truth"]
            L += ["", f"Input priors vs truth (no alignment): rotation {_f(p['rotation_error_deg'])}°,"
                  f" position {_f(p['position_error_m'])} m (medians)."]
    if "ours_vs_colmap" in rep:
        m = rep["ours_vs_colmap"]
        L += ["", "## Ours against COLMAP (COLMAP Sim(3)-aligned into our frame)", "",
              "| metric | median | max |", "|---|---|---|"]
        for k in ("rotation_angle_error_deg", "translation_error_distance",
                  "relative_rotation_angle_error_deg", "relative_translation_angle_error_deg"):
            L.append(f"| {k} | {_f(_med(m, k))} | {_f((m.get(k) or {}).get('max'))} |")
        pf = rep.get("ours_vs_colmap_pose_fit") or {}
        for k in ("rotation_angle_error_deg", "translation_error_distance"):
            if k in pf:
                L.append(f"| {k}, GTSfM's fit (rotation from the orientations) | "
                         f"{_f(_med(pf, k))} | {_f((pf.get(k) or {}).get('max'))} |")
        for k in m:
            if k.startswith("pose_auc_@"):
                L.append(f"| {k} | {_f(m[k])} | |")
        if "cloud_distance" in m:
            cd = m["cloud_distance"]
            L.append(f"| cloud distance ours→COLMAP (m) | {_f(_med(cd, 'a_to_b_m'))} | "
                     f"p90 {_f(cd['a_to_b_m'].get('p90'))} |")
            L.append(f"| cloud distance COLMAP→ours (m) | {_f(_med(cd, 'b_to_a_m'))} | "
                     f"p90 {_f(cd['b_to_a_m'].get('p90'))} |")
    for k in ("ours", "colmap"):
        vp = rep.get(k, {}).get("vs_priors")
        if vp and comp.gt is None:
            L.append(f"\n{k} camera centres vs the GPS priors: median "
                     f"{_f(_med(vp, 'translation_error_distance'))} m, max "
                     f"{_f(vp['translation_error_distance'].get('max'))} m.")
    if "reference_cloud" in rep:
        L += ["", "## Against the reference cloud", "",
              f"`{rep['reference_cloud'].get('path', 'reference')}` "
              f"({rep['reference_cloud']['points']} points) in our ENU frame.", "",
              "| cloud | →reference median (m) | p90 | reference→cloud median (m) |",
              "|---|---|---|---|"]
        for k in ("ours", "colmap"):
            cd = rep.get(k, {}).get("cloud_distance_to_reference")
            if cd:
                L.append(f"| {k} sparse | {_f(_med(cd, 'a_to_b_m'))} | "
                         f"{_f(cd['a_to_b_m'].get('p90'))} | {_f(_med(cd, 'b_to_a_m'))} |")
    if "dem_difference" in rep:
        dd = rep["dem_difference"]
        L += ["", f"## DEM differences ({dd['resolution_m']} m cells, median of points per cell)", "",
              "| a − b | cells | bias (median) m | RMSE m | RMSE debiased m | p95 |·−bias| m "
              "| depth m | ref/ours depth |",
              "|---|---|---|---|---|---|---|---|"]
        for k, s in dd.items():
            if isinstance(s, dict) and s.get("cells"):
                ds_ = s.get("depth_scale") or {}
                L.append(f"| {k} | {s['cells']} | {_f(s['bias_median_m'])} | {_f(s['rmse_m'])} | "
                         f"{_f(s['rmse_debiased_m'])} | {_f(s['abs_p95_debiased_m'])} | "
                         f"{_f(ds_.get('median_depth_m'))} | "
                         f"{_f(ds_.get('reference_over_ours_depth'))} |")
        if any(isinstance(s, dict) and s.get("depth_scale") for s in dd.values()):
            L += ["", "ref/ours depth: the depth scale that would remove the bias against the "
                  "reference. On a nadir set flown at one altitude the focal length and the depth "
                  "are degenerate (x = f·X/Z is unchanged by Z → sZ, f → sf), so with the camera "
                  "heights fixed by the barometric priors our ground sits at −(s − 1)·depth from "
                  "a reconstruction whose focal length differs by s: the bias measures the focal "
                  "length ratio between the two, not a datum offset."]
    if rep.get("sites_reference_check"):
        L += ["", "## Landing sites in the reference cloud", "",
              "The reference points within each site's footprint (an independent "
              "reconstruction): plane slope, largest |residual| (roughness), p5–p95 spread.", "",
              "| site | x, y (m) | points | slope deg | roughness m (max / p95) | spread m |",
              "|---|---|---|---|---|---|"]
        for d in rep["sites_reference_check"]:
            L.append(f"| {d['rank']} | {d['position'][0]:.1f}, {d['position'][1]:.1f} | "
                     f"{d['points']} | {_f(d.get('slope_deg'), 3)} | "
                     f"{_f(d.get('roughness_m'), 3)} / {_f(d.get('roughness_p95_m'), 3)} | "
                     f"{_f(d.get('height_spread_p5_p95_m'), 3)} |")
    L += ["", "## Plots", ""]
    for k, f in plots.items():
        L.append(f"![{k}]({f})")
    if rep.get("notes"):
        L += ["", "## Notes (skipped / unregistered / failed)", ""] + [f"- {n}" for n in rep["notes"]]
    L += ["", "Models for the COLMAP GUI: `ours_model/`, `colmap_model/` (COLMAP's frame), "
          "`colmap_model_aligned/` (our frame).", ""]
    return "\n".join(L)
