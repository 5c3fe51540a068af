"""``compare-colmap``: our pipeline and COLMAP on the same images, aligned and measured.

Frames: our result lives in the dataset's world frame (the priors' frame: ENU for imported
photos); COLMAP's arbitrary frame is brought into it by Sim(3) over the camera centres.
With ground truth (``ground_truth/frames.csv``) each is also aligned to the truth by its
own Sim(3) and measured there. Every figure uses GTSfM's metric names
(:mod:`lorna_geo.colmap.metrics`); ``report.json`` additionally carries, under ``ours``
and ``colmap``, the headline keys ``seconds``, ``registered_images`` and — with ground
truth — ``rotation_error_deg``, ``position_error_m`` (medians after Sim(3)) and
``pose_auc`` ({"1", "2.5", "5", "10", "20"}).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from lorna_geo.colmap.align import Sim3
from lorna_geo.colmap.config import CompareConfig
from lorna_geo.colmap.evaluate import (
    Comparison,
    best_layer,
    evaluate,
    is_nadir,
    load_reference_cloud,
    load_run_dem,
    scene_depth,
)
from lorna_geo.colmap.metrics import summary
from lorna_geo.colmap.model import SfmRun, write_colmap_model
from lorna_geo.colmap.ours import run_ours
from lorna_geo.colmap.photoset import photo_set_reason, recorded_reference
from lorna_geo.colmap.pipeline import run_pycolmap
from lorna_geo.colmap.report import make_plots, markdown
from lorna_geo.core.io import atomic_save_npz
from lorna_geo.core.progress import ProgressFn, null_progress
from lorna_geo.core.run import prepare_run_dir, write_report
from lorna_geo.dataset.contract import Dataset, Frame, read_dataset, write_dataset

log = logging.getLogger(__name__)


def compare_colmap(dataset: str | Path, out: str | Path, cfg: CompareConfig | None = None,
                   reference_cloud: str | Path | None = None,
                   ours_run: str | Path | None = None, dense_sites: bool | None = None,
                   progress: ProgressFn = null_progress,
                   colmap_from: str | Path | None = None) -> Comparison:
    """Run both pipelines on ``dataset``, align, measure, and write the run folder ``out``:
    ``report.json``, ``report.md``, plots, ``ours_model/`` and ``colmap_model/`` (COLMAP
    format; ``colmap_model_aligned/`` is COLMAP's model in our frame), DEMs and their
    differences (nadir sets). ``reference_cloud``: LAS/LAZ in UTM (e.g. ODM's model.laz),
    mapped to ENU via the dataset's ``import_report.json`` (default: the one import-photos
    recorded there, if any). ``ours_run``: a ``lorna-geo reconstruct`` run folder whose
    finest DEM layer and debug.png join the report. ``dense_sites`` (nadir sets, without
    ``ours_run``; default: on for photo sets): make that run folder here (``ours_dense/``)
    from our refined poses with :mod:`lorna_geo.colmap.nadir`."""
    cfg = cfg or CompareConfig()
    out = prepare_run_dir(out, cfg)
    ds = read_dataset(dataset, check_images=False)
    rng = np.random.default_rng(cfg.seed)
    notes: list[str] = []
    t_all = time.perf_counter()

    ours = run_ours(ds, cfg.ours, progress=progress) if cfg.run_ours else None
    if colmap_from is not None:
        colmap = reuse_colmap_run(colmap_from, ds)
    else:
        colmap = run_pycolmap(ds, out / "colmap_work", cfg.colmap, cfg.seed, progress) \
            if cfg.run_colmap else None
    for r in (ours, colmap):
        if r is not None:
            notes.extend(r.notes)

    dense_info = None
    if dense_sites is None:
        dense_sites = photo_set_reason(ds) is not None
    if dense_sites and ours_run is None and ours is not None and is_nadir(ds) \
            and len(ours.registered) >= 2:
        from lorna_geo.colmap.nadir import nadir_map_and_sites
        from lorna_geo.colmap.ours import sfm_view

        t0 = time.perf_counter()
        gz = float(np.median(ours.points[:, 2])) if len(ours.points) else 0.0
        ours_run = out / "ours_dense"
        # the fallback's 0.2 m map needs no more pixels than the SfM's (full-size photos
        # at 4000 px would cost each pair 16× the SGBM of the 1000 px it was made for)
        dense_info = nadir_map_and_sites(sfm_view(ds, cfg.ours), ours.wTc, ours_run,
                                         ground_z=gz, progress=progress, points=ours.points)
        dense_info["seconds"] = time.perf_counter() - t0

    if reference_cloud is None:
        reference_cloud = recorded_reference(ds).get("cloud")
    ref_cloud = load_reference_cloud(ds, reference_cloud, rng) \
        if reference_cloud is not None else None
    dense = load_run_dem(ours_run) if ours_run is not None else None
    comp = evaluate(ds, ours, colmap, cfg, ref_cloud, dense, notes, rng)
    rep = comp.report
    rep["out_dir"] = str(out)
    if dense_info is not None:
        rep["dense_sites"] = dense_info
    if reference_cloud is not None:
        rep["reference_cloud"]["path"] = str(reference_cloud)
    for k, dm in comp.dems.items():
        atomic_save_npz(out / f"dem_{k}.npz", height=dm.height, x0=dm.x0, y0=dm.y0,
                        resolution=dm.resolution, observed=np.isfinite(dm.height))
    if ours_run is not None:
        rep["ours_run"] = str(ours_run)

    # Models for the COLMAP GUI, and our refined poses as a dataset for reconstruct.
    if ours is not None:
        write_colmap_model(ours, out / "ours_model")
        if cfg.write_refined_dataset:
            write_refined_dataset(ds, ours, out / "refined_dataset")
    if colmap is not None and colmap.registered:
        write_colmap_model(colmap, out / "colmap_model")
    if comp.colmap_in_ours is not None:
        write_colmap_model(comp.colmap_in_ours, out / "colmap_model_aligned")
    rep["seconds_total"] = time.perf_counter() - t_all
    plots = make_plots(comp, out, ours_run)
    rep["plots"] = plots
    write_report(out, rep, markdown(comp, plots))
    return comp


def reuse_colmap_run(run_dir: str | Path, ds: Dataset) -> SfmRun:
    """COLMAP's model and time from an earlier compare-colmap run folder of the same
    dataset (``colmap_model/`` and report.json's ``colmap.seconds``): our side can be
    re-measured without re-running the reference."""
    import json

    from lorna_geo.colmap.model import read_colmap_model
    from lorna_geo.core.errors import DatasetError

    run_dir = Path(run_dir)
    if not (run_dir / "colmap_model").is_dir():
        raise DatasetError(run_dir, "no colmap_model/ in this compare-colmap run folder")
    run = read_colmap_model(run_dir / "colmap_model", "colmap", [f.image for f in ds.frames],
                            ds.camera)
    try:
        run.seconds = float(json.loads((run_dir / "report.json").read_text())["colmap"]["seconds"])
    except (OSError, KeyError, ValueError, TypeError):
        run.seconds = float("nan")
    run.notes.append(f"COLMAP reference reused from {run_dir}")
    return run


def write_refined_dataset(ds: Dataset, ours: SfmRun, root: Path) -> Path:
    """A copy of the dataset (same images, bit for bit) whose frames.csv holds our refined
    poses (registered images) or the priors (the others) and whose camera.yaml is our
    run's camera (its lens calibrated, :attr:`OursConfig.lens`), with priors_sigma.csv and
    ground_truth/ carried over."""
    import shutil

    frames = [Frame(f.image, f.timestamp, ours.wTc.get(f.image, f.wTc)) for f in ds.frames]
    images = {f.image: (ds.root / "images" / f.image).read_bytes() for f in ds.frames}
    write_dataset(root, ours.camera, frames, images, true_frames=ds.true_frames)
    for extra in ("priors_sigma.csv", "import_report.json"):
        if (ds.root / extra).is_file():
            shutil.copyfile(ds.root / extra, root / extra)
    return root


def headline(rep: dict[str, Any]) -> list[str]:
    """Short lines for the CLI."""
    lines = []
    for k in ("ours", "colmap"):
        if k not in rep:
            continue
        r = rep[k]
        s = f"{k:>6}: {r['seconds']:.2f} s, {r['registered_images']}/{rep['images']} registered"
        if "rotation_error_deg" in r:
            s += (f", rotation error {r['rotation_error_deg']:.4f} deg, position error "
                  f"{r['position_error_m']:.4f} m, AUC@1 {r['pose_auc']['1']:.3f}")
        lines.append(s)
    if "speedup_colmap_over_ours" in rep:
        lines.append(f"ours is {rep['speedup_colmap_over_ours']:.1f}x faster than pycolmap")
    if "ours_vs_colmap" in rep:
        m = rep["ours_vs_colmap"]["translation_error_distance"]
        if m.get("len"):
            lines.append(f"ours vs COLMAP (Sim(3)): median camera distance {m['median']:.3f} m")
    return lines


_scene_depth = scene_depth  # the name lorna_geo.bench.colmap imports

# evaluate's names stay importable from here (the module compare-colmap users know)
__all__ = ["Comparison", "Sim3", "best_layer", "compare_colmap", "evaluate", "headline",
           "is_nadir", "load_reference_cloud", "load_run_dem", "scene_depth", "summary",
           "write_refined_dataset"]
