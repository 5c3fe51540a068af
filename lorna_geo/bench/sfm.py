"""sfm benchmark: seconds per 640×480 frame of the keyframe SfM steps (tracking, BA,
dense), points per second out, each beside a reference measured in the same run:

- BA: the same sliding-window solves with every track and eager marginals (what a
  straightforward GTSAM bundle adjustment per frame costs);
- dense: the same pairs through the same rectify → SGBM → cloud path with OpenCV's stock
  SGBM settings (5×5 block, P1/P2 = 8/32·block²) and the full disparity band instead of
  the band the sparse points predict.

Frames are rendered by the simulator (jezero, 30 m, 640×480). Wall seconds are medians
over repeats; CPU seconds (process time, all threads) say what one core would need.
``acceptance()`` runs the issue's accuracy flights (also via tools/bench_sfm.py --accept).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)


def _flight(n: int, alt: float, seed: int, size_m: float | None = None) -> tuple[Any, list, list, list]:
    from lorna_geo.sim.scenarios import build_terrain, load_scenario, make_renderer, scenario_camera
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
    return cam, imgs, pri, [t for t, _ in traj]


def run(quick: bool = False) -> dict[str, Any]:
    """Figures of the sfm steps (see the module docstring)."""
    from lorna_geo.sfm.config import DenseConfig, KeyframeConfig, SfmConfig
    from lorna_geo.sfm.dense import dense_pair
    from lorna_geo.sfm.pipeline import KeyframeSfM

    n = 8 if quick else 16
    repeats = 2 if quick else 3
    cam, imgs, pri, ts = _flight(n, 30.0, seed=1)
    per_frame: dict[str, list[float]] = {"track": [], "ba": [], "marginals": [], "dense": [],
                                         "total": []}
    cpu_total, points, dense_s = [], 0, 0.0
    windows: list[Any] = []
    dense_frames: list[Any] = []
    dense_poses: dict[int, np.ndarray] = {}
    for rep in range(repeats):
        sfm = KeyframeSfM(cam)
        c0 = time.process_time()
        tot = []
        for img, P, t in zip(imgs, pri, ts, strict=True):
            r = sfm.add_frame(img, P, t)
            tot.append(r.seconds.get("total", 0.0))
            if rep == 0:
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
        cpu_total.append((time.process_time() - c0) / len(imgs))
        per_frame["total"].append(float(np.sum(tot) / len(imgs)))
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
        "target_s_per_frame": 0.3,
    }


# --- acceptance flights -----------------------------------------------------------------
def acceptance(out_dir: str | Path, altitudes: tuple[float, ...] = (30.0, 100.0),
               seeds: tuple[int, ...] = (1,), frames: dict[float, int] | None = None,
               stereo_alt: float = 5.0) -> dict[str, Any]:
    """The issue's accuracy runs: jezero flights with priors drifting 0.5 m / 1° over the
    sequence (random walk), through ``reconstruct``; the stereo rig at ``stereo_alt``."""
    from lorna_geo.config import LornaConfig
    from lorna_geo.pipeline.reconstruct import reconstruct
    from lorna_geo.sim.scenarios import DriftConfig, load_scenario, simulate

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
                drift=DriftConfig(pos_walk_m=0.5 / np.sqrt(n - 1), yaw_walk_deg=1.0 / np.sqrt(n - 1)))
            ds = out / f"jezero_{alt:.0f}m_s{seed}"
            t0 = time.perf_counter()
            simulate(scn, ds, seed=seed)
            t_sim = time.perf_counter() - t0
            cfg = LornaConfig()
            cfg = dataclasses.replace(cfg, map=dataclasses.replace(
                cfg.map, size_m=float(np.ceil(length + 1.4 * alt + 10)),
                finest_resolution_m=0.1 if alt < 50 else 0.2))
            rep = reconstruct(ds, out / f"run_{alt:.0f}m_s{seed}", cfg)
            results[f"{alt:.0f}m_seed{seed}"] = {"simulate_s": t_sim, **_summary(rep)}
            log.info("%s: %s", f"{alt:.0f}m seed {seed}", results[f"{alt:.0f}m_seed{seed}"])
    # stereo rig
    scn = load_scenario("jezero")
    scn = dataclasses.replace(
        scn, camera="stereo", stereo=True, terrain=dataclasses.replace(scn.terrain, size_m=40.0),
        trajectory=dataclasses.replace(scn.trajectory, n_frames=4, altitude_m=stereo_alt, speed_mps=1.0))
    ds = out / f"jezero_stereo_{stereo_alt:.0f}m"
    simulate(scn, ds, seed=1)
    cfg = LornaConfig()
    cfg = dataclasses.replace(cfg, map=dataclasses.replace(cfg.map, size_m=30.0))
    rep = reconstruct(ds, out / f"run_stereo_{stereo_alt:.0f}m", cfg)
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
    if "pose_error_keyframes_window" in rep:
        s["rel_disp_ratio_sliding_window"] = rep["pose_error_keyframes_window"][
            "relative_displacement_ratio"]
    if "depth_error" in rep:
        s["depth"] = rep["depth_error"]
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
    if "stereo" in rep:
        s["z_max_m"] = rep["stereo"]["max_useful_altitude_m"]
    if "sfm" in rep:
        s["keyframes"] = rep["sfm"]["keyframes"]
        s["clouds"] = rep["sfm"]["clouds"]
    s["timings_s"] = rep["timings_s"]
    return s
