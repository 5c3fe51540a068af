"""The reference: COLMAP (pycolmap 4.x) on the dataset's images with its known intrinsics.

SIFT extraction (one shared PINHOLE camera from camera.yaml) → matching (exhaustive for
small sets, sequential for long sequences, or spatial from the priors) → incremental
mapping with the intrinsics held fixed. When our SfM calibrates the lens
(``PycolmapConfig.lens``, as ``OursConfig.lens``: photos with EXIF's nominal camera) the
camera is COLMAP's RADIAL (f, cx, cy, k1, k2) instead, its f, k1 and k2 refined by the
mapper with the priors' positions in its global bundle adjustment
(``use_prior_position``), so that the two are compared with the same inputs and freedom.
The largest model is kept; images it does not register are listed in the run's notes,
never an error.
"""

from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path

import numpy as np

from lorna_geo.colmap.config import PycolmapConfig
from lorna_geo.colmap.lens import calibrates_lens
from lorna_geo.colmap.model import (
    COLMAP_PIXEL_OFFSET,
    SfmRun,
    camera_from_colmap,
    from_reconstruction,
)
from lorna_geo.core.extras import lazy
from lorna_geo.core.progress import ProgressFn, null_progress
from lorna_geo.dataset.contract import Dataset
from lorna_geo.dataset.priors import read_prior_sigmas

# imported at first use: pycolmap is the optional extra 'colmap' (no aarch64 Linux wheel)
pycolmap = lazy("pycolmap", "the COLMAP reference reconstruction", "colmap")

log = logging.getLogger(__name__)


def choose_matching(cfg: PycolmapConfig, n_images: int) -> str:
    if cfg.matching != "auto":
        return cfg.matching
    return "exhaustive" if n_images <= cfg.exhaustive_max_images else "sequential"


def _write_pose_priors(db_path: Path, ds: Dataset) -> int:
    """Write the priors' positions into the database (for spatial matching and the
    mapper's position priors), with their covariance from ``priors_sigma.csv`` (isotropic,
    the largest axis σ) where the dataset has one."""
    by_name = {f.image: f for f in ds.frames}
    sig = read_prior_sigmas(ds.root) or {}
    n = 0
    with pycolmap.Database.open(str(db_path)) as db:
        for img in db.read_all_images():
            f = by_name.get(img.name)
            if f is None:
                continue
            kw = {}
            if img.name in sig:
                kw["position_covariance"] = np.eye(3) * float(sig[img.name].sigma_pos_m.max()) ** 2
            prior = pycolmap.PosePrior(
                position=np.asarray(f.wTc[:3, 3], float),
                coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN,
                corr_data_id=img.data_id, **kw)
            db.write_pose_prior(prior)
            n += 1
    return n


def run_pycolmap(ds: Dataset, work: str | Path, cfg: PycolmapConfig | None = None,
                 seed: int = 0, progress: ProgressFn = null_progress) -> SfmRun:
    """Run COLMAP on ``ds``'s images; ``work`` receives ``database.db`` and ``sparse/``.

    Returns an :class:`SfmRun` named "colmap" in COLMAP's own (arbitrary) world frame.
    Failures of a stage (no features, no initial pair) give an empty run with the reason
    in ``notes``.
    """
    cfg = cfg or PycolmapConfig()
    work = Path(work)
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    db = work / "database.db"
    names = [f.image for f in ds.frames]
    c = ds.camera
    run = SfmRun("colmap", c, names, {})
    pycolmap.set_random_seed(seed)
    t0 = time.perf_counter()

    calibrate = calibrates_lens(ds, cfg.lens)  # as our SfM decides it
    reader = pycolmap.ImageReaderOptions()
    if calibrate:
        reader.camera_model = "RADIAL"
        reader.camera_params = (f"{c.fx},{c.cx + COLMAP_PIXEL_OFFSET},"
                                f"{c.cy + COLMAP_PIXEL_OFFSET},{c.dist[0]},{c.dist[1]}")
    else:
        reader.camera_model = "PINHOLE"
        reader.camera_params = (f"{c.fx},{c.fy},{c.cx + COLMAP_PIXEL_OFFSET},"
                                f"{c.cy + COLMAP_PIXEL_OFFSET}")
    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads = cfg.num_threads
    ext.sift.max_num_features = cfg.max_num_features
    progress(0, 3, "colmap: features")
    ts = time.perf_counter()
    pycolmap.extract_features(db, ds.root / "images", image_names=names,
                              camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=ext, device=pycolmap.Device.cpu)
    run.stages["features"] = time.perf_counter() - ts

    method = choose_matching(cfg, len(names))
    priors_written = False
    mopt = pycolmap.FeatureMatchingOptions()
    mopt.num_threads = cfg.num_threads
    progress(1, 3, f"colmap: {method} matching")
    ts = time.perf_counter()
    if method == "exhaustive":
        pycolmap.match_exhaustive(db, matching_options=mopt, device=pycolmap.Device.cpu)
    elif method == "sequential":
        po = pycolmap.SequentialPairingOptions()
        po.overlap = cfg.sequential_overlap
        pycolmap.match_sequential(db, matching_options=mopt, pairing_options=po,
                                  device=pycolmap.Device.cpu)
    elif method == "spatial":
        priors_written = True
        _write_pose_priors(db, ds)
        po = pycolmap.SpatialPairingOptions()
        po.ignore_z = False
        po.max_num_neighbors = cfg.spatial_max_neighbors
        po.max_distance = 1e9
        pycolmap.match_spatial(db, matching_options=mopt, pairing_options=po,
                               device=pycolmap.Device.cpu)
    else:
        raise ValueError(f"unknown COLMAP matching {method!r}")
    run.stages["matching"] = time.perf_counter() - ts

    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = cfg.num_threads
    opts.random_seed = seed
    opts.min_num_matches = cfg.min_num_matches
    opts.multiple_models = True
    opts.min_model_size = 2
    opts.ba_refine_focal_length = cfg.refine_intrinsics or calibrate
    opts.ba_refine_principal_point = False
    opts.ba_refine_extra_params = calibrate
    opts.mapper.abs_pose_refine_focal_length = cfg.refine_intrinsics or calibrate
    opts.mapper.abs_pose_refine_extra_params = calibrate
    if calibrate:
        # the same inputs as ours: the GPS positions go into COLMAP's global BA. They do
        # not hold its focal length on a nadir survey, where f trades with the depth:
        # brighton_beach at 1000 px, f 653.4 px with them and 653.0 without (EXIF 585.1;
        # ours 577.2), so the report names both sides' lens
        if not priors_written:
            _write_pose_priors(db, ds)
        opts.use_prior_position = True
    progress(2, 3, "colmap: incremental mapping")
    ts = time.perf_counter()
    recs: dict[int, pycolmap.Reconstruction] = {}
    try:
        recs = pycolmap.incremental_mapping(db, ds.root / "images", work / "sparse", opts)
    except Exception as e:  # noqa: BLE001 - any mapper failure becomes a report entry
        run.notes.append(f"COLMAP incremental mapping failed: {type(e).__name__}: {e}")
    run.stages["mapping"] = time.perf_counter() - ts
    run.seconds = time.perf_counter() - t0
    progress(3, 3, "colmap: done")
    if not recs:
        run.notes.append("COLMAP made no model (no initial pair with enough matches)")
        return run
    best_id = max(recs, key=lambda k: recs[k].num_reg_images())
    if len(recs) > 1:
        run.notes.append(f"COLMAP made {len(recs)} separate models; kept the largest "
                         f"({recs[best_id].num_reg_images()} images)")
    out = from_reconstruction(recs[best_id], "colmap", names, c)
    out.seconds, out.stages, out.notes = run.seconds, run.stages, run.notes
    if calibrate:
        out.camera = camera_from_colmap(next(iter(recs[best_id].cameras.values())), c)
        out.notes.append(f"COLMAP calibrated the lens (RADIAL): f {out.camera.fx:.1f} px "
                         f"(nominal {c.fx:.1f}), k1 {out.camera.dist[0]:+.4f}, k2 "
                         f"{out.camera.dist[1]:+.4f}")
    for n in out.unregistered:
        out.notes.append(f"COLMAP did not register {n}")
    (work / "model").mkdir(exist_ok=True)
    recs[best_id].write_text(str(work / "model"))
    recs[best_id].write_binary(str(work / "model"))
    return out
