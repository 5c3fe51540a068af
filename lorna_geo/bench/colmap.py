"""Benchmark of the COLMAP comparison (issues 7 and 26): fountain-P11 (11 images,
3072×2048) at full resolution with priors = true poses + noise (0.5 m, 2°); our priors +
features + GTSAM BA against pycolmap on the same images in the same process, both
measured against the truth after Sim(3). Wall and CPU seconds (``time.process_time``:
every thread of the process) are medians over interleaved repeats, and the ratio is
also given per repeat (the machine is shared: a repeat's two runs see the same load).
``--quick``: 1024 px, one repeat."""

from __future__ import annotations

import logging
import tempfile
import time
from pathlib import Path
from statistics import median
from typing import Any

import numpy as np

from lorna_geo.bench import _roofline
from lorna_geo.colmap.align import align_sim3
from lorna_geo.colmap.compare import _scene_depth
from lorna_geo.colmap.metrics import pose_metrics
from lorna_geo.colmap.model import SfmRun
from lorna_geo.colmap.ours import run_ours
from lorna_geo.colmap.pipeline import run_pycolmap
from lorna_geo.core.extras import require
from lorna_geo.dataset.contract import read_dataset
from lorna_geo.dataset.strecha import import_strecha

log = logging.getLogger(__name__)

SHARED = Path(__file__).resolve().parents[2].parent / "shared" / "data"


def _aligned_metrics(r: SfmRun, gt: dict[str, np.ndarray], names: list[str],
                     **align: float) -> tuple[SfmRun, dict[str, Any]]:
    """``r`` Sim(3)-aligned onto ``gt`` (as it is when the alignment fails) and its
    :func:`pose_metrics`; ``align``: keywords of :func:`align_sim3`."""
    s = align_sim3(r.wTc, gt, **align)
    a = s.apply(r) if s is not None else r
    return a, pose_metrics(a.wTc, gt, names)


def run(quick: bool = False, width: int | None = None, repeats: int | None = None,
        data: Path | None = None) -> dict[str, Any]:
    """Figures: per pipeline seconds (median), registered images, median rotation and
    position errors after Sim(3), AUC@1/5, position error as % of the scene depth; the
    COLMAP/ours time ratio and the ours/COLMAP error ratios."""
    require("pycolmap", "bench colmap", "colmap")
    root = Path(data) if data else SHARED / "strecha_fountain_p11"
    if not root.is_dir():
        return {"skipped": f"{root} is absent"}
    width = width or (1024 if quick else 0)  # 0: the images' full size
    repeats = repeats or (1 if quick else 3)
    out: dict[str, Any] = {"dataset": "strecha_fountain_p11", "repeats": repeats,
                           "prior_noise": "0.5 m, 2 deg per axis"}
    with tempfile.TemporaryDirectory() as tmp:
        ds_dir = import_strecha(root, Path(tmp) / "ds", width=width or None, noise_pos_m=0.5,
                                noise_rot_deg=2.0, rng=np.random.default_rng(0))
        ds = read_dataset(ds_dir)
        out["width_px"] = ds.camera.width
        out["images"] = len(ds.frames)
        names = [f.image for f in ds.frames]
        gt = {f.image: f.wTc for f in ds.true_frames}
        times: dict[str, list[float]] = {"ours": [], "colmap": []}
        cpu: dict[str, list[float]] = {"ours": [], "colmap": []}
        acc: dict[str, list[dict[str, float]]] = {"ours": [], "colmap": []}
        depth = float("nan")
        for k in range(repeats):
            c0 = time.process_time()
            o = run_ours(ds)
            c1 = time.process_time()
            c = run_pycolmap(ds, Path(tmp) / f"colmap{k}", seed=k)
            c2 = time.process_time()
            cpu["ours"].append(c1 - c0)
            cpu["colmap"].append(c2 - c1)
            for name, r in (("ours", o), ("colmap", c)):
                times[name].append(r.seconds)
                a, m = _aligned_metrics(r, gt, names, planar_ratio=0.0)  # GTSfM: centres
                _, m2 = _aligned_metrics(r, gt, names)  # + orientations (coplanar cameras)
                depth = _scene_depth(a)
                acc[name].append({
                    "registered": len(r.registered),
                    "rot": m["rotation_angle_error_deg"].get("median", float("nan")),
                    "pos": m["translation_error_distance"].get("median", float("nan")),
                    "auc1": m["pose_auc_@1_deg"], "auc5": m["pose_auc_@5_deg"],
                    "depth": depth, "stages": {k2: round(v, 3) for k2, v in r.stages.items()},
                    "rot_pose_aligned": m2["rotation_angle_error_deg"].get("median", float("nan")),
                    "pos_pose_aligned": m2["translation_error_distance"].get("median",
                                                                             float("nan"))})
            log.info("repeat %d: ours %.2f s (cpu %.2f), colmap %.2f s (cpu %.2f)", k,
                     o.seconds, cpu["ours"][-1], c.seconds, cpu["colmap"][-1])
        pm = pose_metrics({f.image: f.wTc for f in ds.frames}, gt, names)
        out["priors_rotation_error_deg"] = pm["rotation_angle_error_deg"]["median"]
        out["priors_position_error_m"] = pm["translation_error_distance"]["median"]
        for name in ("ours", "colmap"):
            A = acc[name]
            out[f"{name}_seconds_median"] = median(times[name])
            out[f"{name}_seconds_all"] = [round(t, 3) for t in times[name]]
            out[f"{name}_cpu_seconds_median"] = median(cpu[name])
            out[f"{name}_cpu_seconds_all"] = [round(t, 3) for t in cpu[name]]
            out[f"{name}_registered_images"] = min(a["registered"] for a in A)
            out[f"{name}_rotation_error_deg"] = median(a["rot"] for a in A)
            out[f"{name}_rotation_error_deg_all"] = [round(a["rot"], 4) for a in A]
            out[f"{name}_position_error_m"] = median(a["pos"] for a in A)
            out[f"{name}_position_error_pct_depth"] = median(100 * a["pos"] / a["depth"] for a in A)
            out[f"{name}_rotation_error_deg_pose_aligned"] = median(a["rot_pose_aligned"] for a in A)
            out[f"{name}_position_error_m_pose_aligned"] = median(a["pos_pose_aligned"] for a in A)
            out[f"{name}_pose_auc_1"] = median(a["auc1"] for a in A)
            out[f"{name}_pose_auc_5"] = median(a["auc5"] for a in A)
            out[f"{name}_stages_first_repeat"] = A[0]["stages"]
        out["scene_depth_m"] = depth
        out["speedup_colmap_over_ours"] = out["colmap_seconds_median"] / out["ours_seconds_median"]
        out["speedup_per_repeat"] = [round(c / o, 2) for o, c in
                                     zip(times["ours"], times["colmap"], strict=True)]
        out["speedup_cpu_colmap_over_ours"] = (out["colmap_cpu_seconds_median"]
                                               / out["ours_cpu_seconds_median"])
        out["speedup_cpu_per_repeat"] = [round(c / o, 2) for o, c in
                                         zip(cpu["ours"], cpu["colmap"], strict=True)]
        # roofline: the compulsory bytes are the grey images read once (W·H bytes each);
        # feature extraction is compute-bound, so the share of the bandwidth is tiny
        bw = _roofline.triad(repeats=3)
        out.update(bw)
        nbytes = float(len(ds.frames) * ds.camera.width * ds.camera.height)
        out.update(_roofline.line("ours", nbytes, out["ours_cpu_seconds_median"],
                                  bw["triad_gb_per_s_cpu"]))
        out["rotation_error_ratio_ours_over_colmap"] = (out["ours_rotation_error_deg"]
                                                         / out["colmap_rotation_error_deg"])
        out["position_error_ratio_ours_over_colmap"] = (out["ours_position_error_m"]
                                                         / out["colmap_position_error_m"])
    return out
