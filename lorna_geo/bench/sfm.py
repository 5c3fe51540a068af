"""sfm benchmark: seconds per 640×480 frame of the keyframe SfM steps (tracking, BA,
dense), points per second out, each beside a reference measured in the same run:

- BA: the same sliding-window solves with every track and eager marginals (what a
  straightforward GTSAM bundle adjustment per frame costs);
- dense: the same pairs through the same rectify → SGBM → cloud path with OpenCV's stock
  SGBM settings (5×5 block, P1/P2 = 8/32·block²) and the full disparity band instead of
  the band the sparse points predict.

Frames are rendered by the simulator (jezero, 30 m, 640×480). Wall seconds are medians
over repeats; CPU seconds (process time, all threads) say what one core would need.
``acceptance()`` runs the issue's accuracy flights (also via tools/bench_sfm.py --accept);
``profile_cost()`` times ``reconstruct`` of a dataset with profile auto against profile fast.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from lorna_geo.sfm.resolution import ROCK_RETENTION_P10, roughness_margin_m  # noqa: F401 - tools' names

log = logging.getLogger(__name__)


def _flight(n: int, alt: float, seed: int, size_m: float | None = None
            ) -> tuple[Any, list, list, list, list]:
    """camera, images, drifting priors, timestamps and range-finder returns (range, σ) of
    a jezero cruise."""
    from lorna_geo.sim.scenarios import (
        RangefinderConfig,
        build_terrain,
        load_scenario,
        make_renderer,
        rangefinder_returns,
        scenario_camera,
    )
    from lorna_geo.sim.trajectory import cruise, drift_priors

    scn = load_scenario("jezero")
    ter = build_terrain(scn, seed, size_m=size_m or (1.5 * n + 1.4 * alt + 20))
    ren = make_renderer(scn, ter)
    cam = scenario_camera(scn)
    z0 = float(np.nanmedian(ter.dem.height))
    length = 1.5 * (n - 1)
    traj = cruise((-0.5 * length, 0.0), 0.0, z0 + alt, 3.0, n, 2.0)
    true = [T for _, T in traj]
    rng = np.random.default_rng(seed)
    pri = drift_priors(true, rng, 0.5 / np.sqrt(n - 1), 1.0 / np.sqrt(n - 1))
    imgs = [ren.render(cam, T, rng).image for T in true]
    rf = rangefinder_returns(ren, {str(k): T for k, T in enumerate(true)},
                             RangefinderConfig(enabled=True), seed)
    return cam, imgs, pri, [t for t, _ in traj], list(rf.values())


def _timed_pass(cam: Any, cfg: Any, imgs: list, pri: list, ts: list,
                on_frame: Any = None, ranges: list | None = None) -> tuple[float, float]:
    """One KeyframeSfM pass over the frames (``on_frame(result)`` after each), with the
    range finder's returns when given: CPU and wall seconds per frame (wall: the frames'
    own ``seconds["total"]``)."""
    from lorna_geo.sfm.pipeline import KeyframeSfM

    sfm = KeyframeSfM(cam, cfg)
    c0 = time.process_time()
    tot = []
    for k, (img, P, t) in enumerate(zip(imgs, pri, ts, strict=True)):
        r = sfm.add_frame(img, P, t, ranges[k] if ranges is not None else None)
        tot.append(r.seconds.get("total", 0.0))
        if on_frame is not None:
            on_frame(r)
    return (time.process_time() - c0) / len(imgs), float(np.sum(tot) / len(imgs))


def run(quick: bool = False) -> dict[str, Any]:
    """Figures of the sfm steps (see the module docstring)."""
    from lorna_geo.sfm.config import DenseConfig, KeyframeConfig, SfmConfig
    from lorna_geo.sfm.dense import dense_pair
    from lorna_geo.sfm.pipeline import KeyframeSfM

    n = 8 if quick else 16
    repeats = 2 if quick else 3
    cam, imgs, pri, ts, ranges = _flight(n, 30.0, seed=1)
    per_frame: dict[str, list[float]] = {"track": [], "ba": [], "marginals": [], "dense": [],
                                         "total": []}
    cpu_total, points, dense_s = [], 0, 0.0
    windows: list[Any] = []
    dense_frames: list[Any] = []
    dense_poses: dict[int, np.ndarray] = {}

    def record(r: Any) -> None:  # the first repeat's per-step figures
        nonlocal points, dense_s
        for k in ("track", "ba", "marginals", "dense"):
            if k in r.seconds:
                per_frame[k].append(r.seconds[k])
        if r.dense is not None:
            points += len(r.dense.cloud)
            dense_s += r.seconds["dense"]
        if r.ba is not None and len(windows) < 6:
            windows.append(r)
        if r.dense is not None:
            dense_frames.append(r)
        if r.is_keyframe:
            dense_poses[r.index] = r.wTc

    for rep in range(repeats):
        cpu, wall = _timed_pass(cam, None, imgs, pri, ts, record if rep == 0 else None)
        cpu_total.append(cpu)
        per_frame["total"].append(wall)
    # reference BA: the same sliding-window solves with every track (no max_ba_tracks)
    kc = KeyframeConfig()
    t_ref, t_ours = [], []
    sfm = KeyframeSfM(cam, SfmConfig(keyframes=dataclasses.replace(kc, max_ba_tracks=10**9)))
    for img, P, t in zip(imgs, pri, ts, strict=True):
        r = sfm.add_frame(img, P, t)
        if r.ba is not None:
            t_ref.append(r.seconds["ba"])
    for r in windows:
        t_ours.append(r.seconds["ba"])
    # dense reference: the same pairs through dense_pair with OpenCV's stock SGBM settings
    # and the full disparity band (no depth range from the sparse points)
    stock = DenseConfig(block_size=5, p1_per_area=8.0, p2_per_area=32.0)
    ref_dense: list[float] = []
    pairs = [(r.index, r.pair_index, r.wTc) for r in dense_frames]
    for i, j, T in pairs[:3]:
        Tj = dense_poses[j]
        for _ in range(repeats):
            t0 = time.perf_counter()
            dense_pair(imgs[i], imgs[j], cam, cam, T, Tj, stock)
            ref_dense.append(time.perf_counter() - t0)
    med = lambda v: float(np.median(v)) if len(v) else float("nan")  # noqa: E731
    # the acceptance configuration (drift prior model: motion-prior factors and window
    # anchoring; twice the keyframes, wide pairs, 1×1 SGBM on ×2 images) on the same frames
    acc_cfg = acceptance_config(n, 30.0, cam.focal_px)[0].sfm

    def acc_passes(rf: list | None) -> dict[str, list[float]]:
        out: dict[str, list[float]] = {"ba": [], "dense": [], "total": [], "cpu": []}

        def record(r: Any) -> None:
            for k in ("ba", "dense"):
                if k in r.seconds:
                    out[k].append(r.seconds[k])

        for _ in range(repeats):
            cpu, wall = _timed_pass(cam, acc_cfg, imgs, pri, ts, record, ranges=rf)
            out["cpu"].append(cpu)
            out["total"].append(wall)
        return out

    acc = acc_passes(None)
    # the same with the range finder's returns (a range factor per keyframe in the BA)
    acc_rf = acc_passes(ranges)
    kfs = max(1, len(per_frame["dense"]))
    return {
        "frames": n, "repeats": repeats, "image": f"{cam.width}x{cam.height}",
        "track_s_per_frame": med(per_frame["track"]),
        "ba_s_per_frame": med(per_frame["ba"]),
        "ba_ref_all_tracks_s_per_frame": med(t_ref),
        "marginals_s_per_keyframe": med(per_frame["marginals"]),
        "dense_s_per_pair": med(per_frame["dense"]),
        "dense_pairs_per_frame": kfs / n,
        "dense_ref_stock_sgbm_full_band_s_per_pair": med(ref_dense),
        "points_per_second": points / dense_s if dense_s > 0 else float("nan"),
        "points_per_pair": points / kfs,
        "end_to_end_s_per_frame_wall": med(per_frame["total"]),
        "end_to_end_s_per_frame_cpu": med(cpu_total),
        "acceptance_config_ba_s_per_frame": med(acc["ba"]),
        "acceptance_config_dense_s_per_pair": med(acc["dense"]),
        "acceptance_config_end_to_end_s_per_frame_wall": med(acc["total"]),
        "acceptance_config_end_to_end_s_per_frame_cpu": med(acc["cpu"]),
        "acceptance_config_rangefinder_ba_s_per_frame": med(acc_rf["ba"]),
        "acceptance_config_rangefinder_end_to_end_s_per_frame_cpu": med(acc_rf["cpu"]),
        "rangefinder_ba_time_ratio": med(acc_rf["ba"]) / med(acc["ba"]) if acc["ba"] else float("nan"),
        "target_s_per_frame": 0.3,
    }


def profile_cost(dataset_dir: str | Path, out_dir: str | Path, repeats: int = 5
                 ) -> dict[str, Any]:
    """The issue's cost figure: ``reconstruct`` of one dataset with profile fast and with
    profile auto (the default, no options), wall and CPU (process time, all threads)
    seconds per frame, medians of ``repeats``, the two profiles interleaved in this
    process after one untimed run of each (imports, numba compilation and the disk cache
    would otherwise land on whichever runs first); per-stage wall seconds of the median
    run. Also the kernel's part of the CPU (``*_sys_s_per_frame``: page faults of fresh
    arrays, which the auto profile's ~1 M-point pairs make by the gigabyte) and the ratio
    of the fastest runs (``ratio_wall_min``: on a shared machine the least disturbed), and
    the machine's load averages at the start and the end.
    Run folders go to ``out_dir``/fast and ``out_dir``/auto."""
    from lorna_geo.config import LornaConfig
    from lorna_geo.dataset.contract import read_dataset
    from lorna_geo.pipeline.reconstruct import reconstruct

    n = len(read_dataset(dataset_dir).frames)
    out = Path(out_dir)
    load0 = os.getloadavg()  # the figures of a shared machine say little without it
    wall: dict[str, list[float]] = {"fast": [], "auto": []}
    cpu: dict[str, list[float]] = {"fast": [], "auto": []}
    sys_s: dict[str, list[float]] = {"fast": [], "auto": []}
    stages: dict[str, list[dict[str, float]]] = {"fast": [], "auto": []}
    for rep in range(repeats + 1):
        for prof in ("fast", "auto"):
            t0, c0, k0 = time.perf_counter(), time.process_time(), os.times().system
            r = reconstruct(dataset_dir, out / prof, LornaConfig(), profile=prof)
            if rep:  # the first round is the warm-up
                wall[prof].append((time.perf_counter() - t0) / n)
                cpu[prof].append((time.process_time() - c0) / n)
                sys_s[prof].append((os.times().system - k0) / n)
                stages[prof].append(r["timings_s"])
    res: dict[str, Any] = {"dataset": str(dataset_dir), "frames": n, "repeats": repeats}
    for prof in ("fast", "auto"):
        res[f"{prof}_wall_s_per_frame"] = float(np.median(wall[prof]))
        res[f"{prof}_cpu_s_per_frame"] = float(np.median(cpu[prof]))
        res[f"{prof}_sys_s_per_frame"] = float(np.median(sys_s[prof]))
        res[f"{prof}_stages_s"] = stages[prof][int(np.argsort(wall[prof])[len(wall[prof]) // 2])]
    res["ratio_wall"] = res["auto_wall_s_per_frame"] / res["fast_wall_s_per_frame"]
    res["ratio_cpu"] = res["auto_cpu_s_per_frame"] / res["fast_cpu_s_per_frame"]
    res["ratio_wall_min"] = min(wall["auto"]) / min(wall["fast"])
    res["target_ratio"] = 2.0
    res["load_average"] = {"start": list(load0), "end": list(os.getloadavg()),
                           "cpus": os.cpu_count()}
    res["runs"] = {"wall": wall, "cpu": cpu, "sys": sys_s}
    return res


# --- acceptance flights -----------------------------------------------------------------
# The resolution-aware choice (detection layer, roughness margin, multi-view check, dense
# settings) is the product's (lorna_geo.sfm.resolution, imported above for the tools).


def acceptance_config(n_frames: int, altitude_m: float, focal_px: float, stereo: bool = False
                      ) -> tuple[Any, Any]:
    """(LornaConfig, Lander) of the acceptance flights: the product's resolution-aware
    choice (:func:`lorna_geo.sfm.resolution.resolve_config`, profile auto, for a 640×480
    camera with focal length ``focal_px`` at ``altitude_m`` above the ground) plus what
    only the benchmark knows about its simulated flights: their drift as the prior model (a
    random walk of 0.5 m / 1° over the sequence: per-frame steps 0.5/√(n−1) m per axis and
    1/√(n−1) deg, starting at the true pose: initial 1-σ 0.1 m, 0.1°) and a map window
    sized to the flight. Nothing depends on the seed."""
    from lorna_geo.config import LornaConfig
    from lorna_geo.core.camera import Camera, StereoRig
    from lorna_geo.core.lander import load_lander
    from lorna_geo.sfm.resolution import resolve_config

    cfg = LornaConfig()
    steps = max(1, n_frames - 1)
    kc = dataclasses.replace(cfg.sfm.keyframes, prior_model="drift",
                             drift_sigma_pos_m=float(0.5 / np.sqrt(steps)),
                             drift_sigma_yaw_deg=float(1.0 / np.sqrt(steps)),
                             prior_sigma_pos_m=0.1, prior_sigma_yaw_deg=0.1)
    length = 1.5 * steps
    size = 30.0 if stereo else float(np.ceil(length + 1.4 * altitude_m + 10))
    mp = dataclasses.replace(cfg.map, size_m=size)
    cfg = dataclasses.replace(cfg, sfm=dataclasses.replace(cfg.sfm, keyframes=kc), map=mp)
    cam = Camera(640, 480, focal_px, focal_px, 319.5, 239.5,
                 stereo=StereoRig(0.10) if stereo else None)
    cfg, lander, _ = resolve_config(cam, altitude_m, load_lander("default"), cfg, "auto")
    return cfg, lander


def _relief(h: np.ndarray, x0: float, y0: float, r: float, x: float, y: float, d: float,
            slack_m: float = 0.0) -> float:
    """A rock's relief on the grid h (cell centres x0 + (j + .5) r, …): the highest cell
    within its radius (+ ``slack_m``) of (x, y) above the median of a ring 0.3–1.2 m beyond
    it; NaN off the grid or without heights."""
    i, j = int((y - y0) / r), int((x - x0) / r)
    n = int(np.ceil((1.2 + d / 2) / r))
    if i - n < 0 or j - n < 0 or i + n >= h.shape[0] or j + n >= h.shape[1]:
        return float("nan")
    sub = h[i - n:i + n + 1, j - n:j + n + 1]
    yy = y0 + (np.arange(i - n, i + n + 1) + 0.5) * r - y
    xx = x0 + (np.arange(j - n, j + n + 1) + 0.5) * r - x
    rr = np.hypot(yy[:, None], xx[None, :])
    inner = sub[rr <= max(d / 2, r) + slack_m]
    ring = sub[(rr >= d / 2 + 0.3) & (rr <= d / 2 + 1.2)]
    if not inner.size or not np.isfinite(inner).all() or np.isfinite(ring).sum() < 5:
        return float("nan")
    return float(np.max(inner) - np.nanmedian(ring))


def _run_keyframes(run: Path, dataset_dir: Path) -> tuple[Any, list[Any], list[np.ndarray]]:
    """(dataset, keyframes of the run's frames_refined.csv, their grey images)."""
    from lorna_geo.dataset.contract import read_dataset, read_frames_csv

    ds = read_dataset(dataset_dir)
    kf = read_frames_csv(run / "frames_refined.csv")
    idx = {f.image: k for k, f in enumerate(ds.frames)}
    return ds, kf, [ds.load_image(idx[f.image], grayscale=True) for f in kf]


def multiview_retention(run_dir: str | Path, dataset_dir: str | Path, cfg: Any = None,
                        heights_m: tuple[float, float] = (0.08, 0.15),
                        slack_m: float = 0.06) -> dict[str, Any]:
    """How much of the rocks' height the multi-view height field keeps, read as the site
    check reads it: round the finest map layer's surface, at that layer's cell centres,
    with the keyframes' refined poses (``frames_refined.csv`` of a ``reconstruct`` run).
    Per true rock (height in ``heights_m``, observed) the relief of :func:`_relief` on the
    field against the same on the true DEM; the fused map's own share of the same rocks
    alongside. ``slack_m`` widens the rock's disk for the estimates (the run's frame is
    the drifting priors', a few cm off the truth). ``cfg``: a MultiViewConfig."""
    from lorna_geo.core.dem import Dem
    from lorna_geo.core.lander import Lander
    from lorna_geo.sfm.multiview import MultiViewSiteCheck

    run, dsd = Path(run_dir), Path(dataset_dir)
    ds, kf, imgs = _run_keyframes(run, dsd)
    chk = MultiViewSiteCheck(imgs, [f.wTc for f in kf], ds.camera, Lander(), cfg)
    L = Dem.load_npz(sorted(run.glob("dem_layer*.npz"))[-1])
    hL = np.where(np.asarray(L.observed, bool), np.asarray(L.height, np.float64), np.nan)
    t = np.load(dsd / "ground_truth" / "dem.npz")
    th, tr, tx0, ty0 = np.asarray(t["height"]), float(t["resolution"]), float(t["x0"]), float(t["y0"])
    rocks = np.loadtxt(dsd / "ground_truth" / "rocks.csv", delimiter=",", skiprows=1, ndmin=2)
    mv, mp, diam = [], [], []
    t0 = time.perf_counter()
    for x, y, d, hh in rocks:
        if not heights_m[0] <= hh <= heights_m[1]:
            continue
        i, j = L.world_to_cell(np.array([x]), np.array([y]))
        if not (0 <= i[0] < hL.shape[0] and 0 <= j[0] < hL.shape[1] and np.isfinite(hL[i[0], j[0]])):
            continue
        g = _relief(th, tx0, ty0, tr, x, y, d)
        m = _relief(hL, L.x0, L.y0, L.resolution, x, y, d, slack_m)
        if not (np.isfinite(g) and g > 0.05 and np.isfinite(m)):
            continue
        hf, zc, xc, yc = chk.on_layer(L, (x, y), d / 2 + 1.3, float(hL[i[0], j[0]]))
        if hf.n_views < chk.cfg.min_views:
            continue
        r = L.resolution
        e = _relief(zc, xc[0] - 0.5 * r, yc[0] - 0.5 * r, r, x, y, d, slack_m)
        if np.isfinite(e):
            mv.append(e / g)
            mp.append(m / g)
            diam.append(d)
    if not mv:
        return {}
    a, b = np.array(mv), np.array(mp)
    return {"n_rocks": len(a), "heights_m": list(heights_m),
            "median_diameter_px": float(np.median(diam) * ds.camera.focal_px
                                        / np.median([abs(f.wTc[2, 3]) for f in kf])),
            "multiview": {"median": float(np.median(a)), "p10": float(np.percentile(a, 10))},
            "map": {"median": float(np.median(b)), "p10": float(np.percentile(b, 10))},
            "seconds_per_rock": (time.perf_counter() - t0) / len(a), "ratios": a.tolist(),
            "map_ratios": b.tolist()}


def multiview_check_speed(run_dir: str | Path, dataset_dir: str | Path, cfg: Any = None,
                          lander: Any = None, lsd: Any = None, repeats: int = 3) -> dict[str, Any]:
    """Wall seconds of the site detection on a ``reconstruct`` run's layers without and with
    the multi-view check (``cfg``: a MultiViewConfig; the keyframes of
    ``frames_refined.csv``), median of ``repeats``, one after the other in this process;
    seconds per checked candidate and the ratio of the two."""
    from lorna_geo.core.dem import Dem
    from lorna_geo.lsd.detect import detect_sites
    from lorna_geo.sfm.multiview import MultiViewSiteCheck

    run = Path(run_dir)
    ds, kf, imgs = _run_keyframes(run, Path(dataset_dir))
    layers = [Dem.load_npz(f) for f in sorted(run.glob("dem_layer*.npz"))]
    alt = float(np.median([f.wTc[2, 3] for f in ds.frames]))
    plain, checked, per = [], [], []
    n_checked = 0
    for _ in range(repeats):
        t0 = time.perf_counter()
        detect_sites(layers, lander, lsd, altitude_m=alt)
        plain.append(time.perf_counter() - t0)
        chk = MultiViewSiteCheck(imgs, [f.wTc for f in kf], ds.camera, lander, cfg)
        t0 = time.perf_counter()
        detect_sites(layers, lander, lsd, altitude_m=alt, verify=chk)
        checked.append(time.perf_counter() - t0)
        n_checked = len(chk.checks)
        per.append(chk.seconds / max(1, n_checked))
    return {"repeats": repeats, "detect_s": float(np.median(plain)),
            "detect_with_check_s": float(np.median(checked)), "candidates_checked": n_checked,
            "check_s_per_candidate": float(np.median(per)),
            "ratio": float(np.median(checked) / np.median(plain))}


def rock_height_retention(run_dir: str | Path, dataset_dir: str | Path,
                          heights_m: tuple[float, float] = (0.1, 0.3)) -> dict[str, float]:
    """How much of the rocks' height the finest map layer keeps: per true rock (height in
    ``heights_m``, inside the observed area) the highest cell within its radius above the
    median of a ring around it, against the same on the true DEM. Median and 10th
    percentile of the ratio, and the rocks' median diameter."""
    run, ds = Path(run_dir), Path(dataset_dir)
    f = ds / "ground_truth" / "rocks.csv"
    layers = sorted(run.glob("dem_layer*.npz"))
    if not f.is_file() or not layers:
        return {}
    rocks = np.loadtxt(f, delimiter=",", skiprows=1, ndmin=2)
    t = np.load(ds / "ground_truth" / "dem.npz")
    L = np.load(layers[-1])

    h = np.where(L["observed"], L["height"], np.nan)
    lx0, ly0, lr = float(L["x0"]), float(L["y0"]), float(L["resolution"])
    tx0, ty0, tr = float(t["x0"]), float(t["y0"]), float(t["resolution"])
    th = np.asarray(t["height"])  # an npz member is re-read on every access
    ratios, diam = [], []
    for x, y, d, hh in rocks:
        if not heights_m[0] <= hh <= heights_m[1]:
            continue
        e = _relief(h, lx0, ly0, lr, x, y, d)
        g = _relief(th, tx0, ty0, tr, x, y, d)
        if np.isfinite(e) and np.isfinite(g) and g > 0.05:
            ratios.append(e / g)
            diam.append(d)
    if not ratios:
        return {}
    return {"n_rocks": len(ratios), "median": float(np.median(ratios)),
            "p10": float(np.percentile(ratios, 10)), "median_diameter_m": float(np.median(diam)),
            "layer_resolution_m": lr}


def dense_rock_retention(dataset_dir: str | Path, dense: Any, baseline_ratio: float = 0.4,
                         resolution_m: float = 0.1, n_pairs: int = 3,
                         heights_m: tuple[float, float] = (0.1, 0.3),
                         size_bins_px: tuple[float, ...] = ()) -> dict[str, Any]:
    """How much of the rocks' height the dense step itself keeps (the camera's and the
    matcher's resolution, without pose errors): ``n_pairs`` pairs of a simulated flight at
    baseline/depth ≈ ``baseline_ratio`` through :func:`~lorna_geo.sfm.dense.dense_pair`
    with the TRUE poses and DenseConfig ``dense``, each gridded at ``resolution_m`` (cell
    mean); per true rock (height in ``heights_m``) the mean over its disc above the median
    of a ring around it, against the same on the true DEM sampled at the same cells.
    Median and 10th percentile of the ratio over the rocks; with ``size_bins_px`` (bin
    edges of the rock diameter in ground pixels at the flight's altitude, e.g. 2.5, 3, 3.5,
    4.5) also per bin (``by_diameter_px``): how retention falls with a rock's size."""
    from lorna_geo.dataset.contract import read_dataset
    from lorna_geo.sfm.dense import dense_pair

    ds = read_dataset(dataset_dir)
    if ds.true_frames is None or not ds.has_true_dem:
        return {}
    rocks = np.loadtxt(Path(dataset_dir) / "ground_truth" / "rocks.csv", delimiter=",",
                       skiprows=1, ndmin=2)
    tdem = ds.true_dem()
    th_all = np.asarray(tdem.height)
    T = [f.wTc for f in ds.true_frames]
    ground = float(np.nanmedian(th_all))
    step = float(np.median([np.linalg.norm(b[:3, 3] - a[:3, 3]) for a, b in zip(T[:-1], T[1:], strict=True)]))
    r = resolution_m
    ratios: list[float] = []
    diam: list[float] = []
    z = float(np.median([t[2, 3] for t in T])) - ground
    gap = max(1, int(round(baseline_ratio * z / max(step, 1e-9))))
    refs = np.linspace(0, len(T) - 1 - gap, n_pairs).astype(int) if len(T) > gap else []
    n_ring = int(np.ceil(1.2 / r))
    yy, xx = np.mgrid[-n_ring:n_ring + 1, -n_ring:n_ring + 1] * r
    rr = np.hypot(yy, xx)
    # the rocks of the height band with their disc and ring masks, and the grid: the same
    # for every pair
    sel = [(x, y, rr <= max(d / 2, r / 2), (rr >= d / 2 + 0.3) & (rr <= 1.2), d)
           for x, y, d, hh in rocks if heights_m[0] <= hh <= heights_m[1]]
    shape = (int(0.5 * z / r), int(0.7 * z / r))
    gi, gj = np.mgrid[0:shape[0], 0:shape[1]]
    for i in refs:
        res = dense_pair(ds.load_image(int(i), grayscale=True), ds.load_image(int(i) + gap, grayscale=True),
                         ds.camera, ds.camera, T[i], T[i + gap], dense,
                         depth_range_m=(0.8 * z, 1.25 * z))
        p = res.cloud.xyz
        c = T[i][:3, 3]
        x0, y0 = c[0] - 0.35 * z, c[1] - 0.25 * z
        ii = np.floor((p[:, 1] - y0) / r).astype(np.int64)
        jj = np.floor((p[:, 0] - x0) / r).astype(np.int64)
        ok = (ii >= 0) & (jj >= 0) & (ii < shape[0]) & (jj < shape[1])
        idx = ii[ok] * shape[1] + jj[ok]
        num = np.bincount(idx, p[ok, 2], shape[0] * shape[1])
        cnt = np.bincount(idx, None, shape[0] * shape[1])
        with np.errstate(invalid="ignore", divide="ignore"):
            h = (num / cnt).reshape(shape)
        ti = np.clip(((y0 + (gi + 0.5) * r - tdem.y0) / tdem.resolution).astype(int), 0, th_all.shape[0] - 1)
        tj = np.clip(((x0 + (gj + 0.5) * r - tdem.x0) / tdem.resolution).astype(int), 0, th_all.shape[1] - 1)
        th = th_all[ti, tj]
        for x, y, disc, ring, dm in sel:
            ci, cj = int((y - y0) / r), int((x - x0) / r)
            if ci - n_ring < 0 or cj - n_ring < 0 or ci + n_ring >= shape[0] or cj + n_ring >= shape[1]:
                continue
            e_sub = h[ci - n_ring:ci + n_ring + 1, cj - n_ring:cj + n_ring + 1]
            t_sub = th[ci - n_ring:ci + n_ring + 1, cj - n_ring:cj + n_ring + 1]
            if not np.isfinite(e_sub[disc]).any() or np.isfinite(e_sub[ring]).sum() < 5:
                continue
            e = float(np.nanmean(e_sub[disc]) - np.nanmedian(e_sub[ring]))
            g = float(np.mean(t_sub[disc]) - np.median(t_sub[ring]))
            if g > 0.02:
                ratios.append(e / g)
                diam.append(dm)
    if not ratios:
        return {}
    out: dict[str, Any] = {"n_rocks": len(ratios), "median": float(np.median(ratios)),
                           "p10": float(np.percentile(ratios, 10)), "pairs": len(refs),
                           "gap_frames": gap}
    if size_bins_px:
        rat, px = np.array(ratios), np.array(diam) * ds.camera.focal_px / z
        out["by_diameter_px"] = {
            f"{lo:g}-{hi:g}": {"n": int(m.sum()), "median": float(np.median(rat[m])),
                               "p10": float(np.percentile(rat[m], 10))}
            for lo, hi in zip(size_bins_px[:-1], size_bins_px[1:], strict=True)
            if (m := (px >= lo) & (px < hi)).any()}
    return out


def site_failures(run_dir: str | Path, dataset_dir: str | Path) -> list[dict[str, float]]:
    """The reported sites that are unsafe in ground truth: their estimated roughness and
    p_safe, the true roughness at the site, and how far (m) the nearest truly safe cell
    is — within the BA's absolute position error the failure is one of registration (the
    sites live in the frame of the drifting priors), beyond it one of missed relief."""
    import json

    from scipy import ndimage

    run = Path(run_dir)
    if not (run / "sites.json").is_file():
        return []
    sites = json.loads((run / "sites.json").read_text())["sites"]
    t = _truth_cells(dataset_dir, [s["position"] for s in sites])
    if t is None:
        return []
    hz, cells = t
    safe, rough = np.asarray(hz["safe"]), np.asarray(hz["roughness_m"])
    to_safe = ndimage.distance_transform_edt(~safe) * float(hz["resolution"])
    return [{"roughness_est_m": s["roughness_m"], "p_safe": s["p_safe"],
             "roughness_true_m": float(rough[c]), "distance_to_true_safe_m": float(to_safe[c])}
            for s, c in zip(sites, cells, strict=True) if c is not None and not safe[c]]


def _truth_cells(dataset_dir: str | Path, xy: list[Any]
                 ) -> tuple[Any, list[tuple[int, int] | None]] | None:
    """The dataset's ground-truth hazard maps (hazards.npz) and, per world point of ``xy``,
    its cell (i, j) on them (None off the grid); None without hazards.npz."""
    f = Path(dataset_dir) / "ground_truth" / "hazards.npz"
    if not f.is_file():
        return None
    hz = np.load(f)
    r, x0, y0 = float(hz["resolution"]), float(hz["x0"]), float(hz["y0"])
    H, W = hz["safe"].shape
    cells: list[tuple[int, int] | None] = []
    for p in xy:
        i, j = int((p[1] - y0) / r), int((p[0] - x0) / r)
        cells.append((i, j) if 0 <= i < H and 0 <= j < W else None)
    return hz, cells


def rejected_sites_truth(rejected: list[dict[str, Any]], dataset_dir: str | Path) -> dict[str, Any]:
    """How many of the candidates a check rejected (``position`` [x, y]) are unsafe in
    ground truth, and their true roughness."""
    t = _truth_cells(dataset_dir, [p["position"] for p in rejected])
    if t is None:
        return {}
    hz, cells = t
    ij = [c for c in cells if c is not None]
    safe, rough = np.asarray(hz["safe"]), np.asarray(hz["roughness_m"])
    return {"rejected": len(ij), "truly_unsafe": int(sum(not safe[i, j] for i, j in ij)),
            "true_roughness_m": [float(rough[i, j]) for i, j in ij]}


def acceptance(out_dir: str | Path, altitudes: tuple[float, ...] = (30.0, 100.0),
               seeds: tuple[int, ...] = (1,), frames: dict[float, int] | None = None,
               stereo_alt: float = 5.0, rangefinder: bool = True) -> dict[str, Any]:
    """The issue's accuracy runs: jezero flights with priors drifting 0.5 m / 1° over the
    sequence (random walk) and LORNA's laser range finder (the scenario's
    :class:`~lorna_geo.sim.scenarios.RangefinderConfig` defaults, enabled), through
    ``reconstruct`` with :func:`acceptance_config`; the stereo rig at ``stereo_alt``.
    ``rangefinder=False`` reconstructs the same datasets without the range finder's
    returns (camera and priors only; run folders ``run_norf_*``). Each run folder keeps
    its config.yaml (and the lander as lander.yaml) for ``lorna-geo reconstruct DATASET
    --config … --lander …``."""
    from lorna_geo.core import config as cfgmod
    from lorna_geo.pipeline.reconstruct import reconstruct
    from lorna_geo.sim.scenarios import (
        DriftConfig,
        RangefinderConfig,
        load_scenario,
        scenario_camera,
        simulate,
    )

    out = Path(out_dir)
    frames = frames or {30.0: 40, 100.0: 60}
    results: dict[str, Any] = {}
    for alt in altitudes:
        n = frames.get(alt, 40)
        for seed in seeds:
            scn = load_scenario("jezero")
            length = 1.5 * (n - 1)
            size = float(np.ceil(length + 1.4 * alt + 30))
            scn = dataclasses.replace(
                scn, terrain=dataclasses.replace(scn.terrain, size_m=size),
                trajectory=dataclasses.replace(scn.trajectory, n_frames=n, altitude_m=alt),
                drift=DriftConfig(pos_walk_m=0.5 / np.sqrt(n - 1), yaw_walk_deg=1.0 / np.sqrt(n - 1)),
                rangefinder=RangefinderConfig(enabled=True))
            ds = out / f"jezero_{alt:.0f}m_s{seed}"
            t0 = time.perf_counter()
            if not (ds / "frames.csv").is_file():
                simulate(scn, ds, seed=seed)
            t_sim = time.perf_counter() - t0
            cfg, lander = acceptance_config(n, alt, scenario_camera(scn).focal_px)
            if not rangefinder:
                cfg = dataclasses.replace(cfg, sfm=dataclasses.replace(
                    cfg.sfm, keyframes=dataclasses.replace(cfg.sfm.keyframes, use_rangefinder=False)))
            run_dir = out / f"run_{'' if rangefinder else 'norf_'}{alt:.0f}m_s{seed}"
            rep = reconstruct(ds, run_dir, cfg, lander=lander)
            cfgmod.save(lander, run_dir / "lander.yaml")
            key = f"{alt:.0f}m_seed{seed}" + ("" if rangefinder else "_no_rangefinder")
            results[key] = {"simulate_s": t_sim, **_summary(rep),
                            "rock_height_retention": rock_height_retention(run_dir, ds),
                            "site_failures": site_failures(run_dir, ds)}
            if "multiview_check" in rep["sites"]:
                results[key]["multiview_rejected_truth"] = rejected_sites_truth(
                    rep["sites"]["multiview_check"]["rejected_sites"], ds)
            log.info("%s: %s", key, results[key])
    # stereo rig
    scn = load_scenario("jezero")
    scn = dataclasses.replace(
        scn, camera="stereo", stereo=True, terrain=dataclasses.replace(scn.terrain, size_m=40.0),
        trajectory=dataclasses.replace(scn.trajectory, n_frames=4, altitude_m=stereo_alt, speed_mps=1.0))
    ds = out / f"jezero_stereo_{stereo_alt:.0f}m"
    if not (ds / "frames.csv").is_file():
        simulate(scn, ds, seed=1)
    cfg, lander = acceptance_config(4, stereo_alt, scenario_camera(scn).focal_px, stereo=True)
    rep = reconstruct(ds, out / f"run_stereo_{stereo_alt:.0f}m", cfg, lander=lander)
    results[f"stereo_{stereo_alt:.0f}m"] = _summary(rep)
    return results


def _summary(rep: dict[str, Any]) -> dict[str, Any]:
    s: dict[str, Any] = {"mode": rep["mode"]}
    pe = rep.get("pose_error_keyframes")
    if pe:
        s["rel_disp_prior_m"] = pe["before_ba"].get("relative_displacement_median_m")
        s["rel_disp_ba_m"] = pe["after_ba"].get("relative_displacement_median_m")
        s["rel_disp_ratio"] = pe["relative_displacement_ratio"]
        s["rpe_prior_m"] = pe["before_ba"].get("rpe_translation_median_m")
        s["rpe_ba_m"] = pe["after_ba"].get("rpe_translation_median_m")
        s["rpe_ratio"] = pe["rpe_ratio"]
        s["position_prior_median_m"] = pe["before_ba"].get("position_median_m")
        s["position_ba_median_m"] = pe["after_ba"].get("position_median_m")
    if "pose_error_keyframes_window" in rep:
        s["rel_disp_ratio_sliding_window"] = rep["pose_error_keyframes_window"][
            "relative_displacement_ratio"]
    if "depth_error" in rep:
        s["depth"] = rep["depth_error"]
        # the bar: median |depth error| ≤ 1.5 × median predicted σ_z, with σ_z of
        # eq. 5.3 alone and with the pair's BA pose uncertainty added
        s["depth_ratio_eq53"] = rep["depth_error"].get("ratio_median_error_to_sigma_disparity")
        s["depth_ratio_with_pose"] = rep["depth_error"].get("ratio_median_error_to_sigma")
        # diagnostic only (not the measure): eq. 5.3 ratio with each pair's
        # common-mode scale (the drifting priors' scale, unobservable in images) divided out
        s["depth_ratio_eq53_pair_scale_removed_diagnostic"] = rep["depth_error"].get(
            "diagnostic_ratio_to_sigma_disparity_pair_scale_removed")
        s["pair_scale_error_median_abs"] = rep["depth_error"].get("pair_scale_error_median_abs")
    if "sfm" in rep:
        s["rangefinder"] = rep["sfm"].get("rangefinder")
    if "dem_error" in rep:
        k = f"layer{rep['map']['n_layers'] - 1}"
        s["dem_rmse_finest_m"] = rep["dem_error"][k].get("rmse_m")
        s["dem_mean_finest_m"] = rep["dem_error"][k].get("mean_m")
        s["dem_rmse_by_layer_m"] = {k2: v.get("rmse_m") for k2, v in rep["dem_error"].items()}
    st = rep["sites"]
    s["sites"] = st["n"]
    s["site_layer"] = st["layer"]
    s["site_precision_all"] = st.get("precision_all_hazards")
    s["site_precision_resolvable"] = st.get("precision_resolvable_hazards")
    s["sites_reason"] = st["reason"]
    if "multiview_check" in st:
        mc = st["multiview_check"]
        s["multiview_check"] = {k: mc[k] for k in ("checked", "rejected", "undecided_few_views",
                                                    "limit_m", "median_views", "seconds_per_check")}
    if "stereo" in rep:
        s["z_max_m"] = rep["stereo"]["max_useful_altitude_m"]
    if "sfm" in rep:
        s["keyframes"] = rep["sfm"]["keyframes"]
        s["clouds"] = rep["sfm"]["clouds"]
    s["timings_s"] = rep["timings_s"]
    return s
