"""``lorna-geo import-photos``: the EXIF/XMP importer of :mod:`lorna_geo.dataset.photos`
with the priors checked against the image geometry.

The dataset layer reads metadata and writes the dataset; matching images is this
package's business (SIFT, essential matrices: :mod:`lorna_geo.colmap.ours`), so the check
is handed to the importer as its :data:`~lorna_geo.dataset.photos.PriorCheck` and the
dataset layer never imports upwards.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from lorna_geo.colmap.attitude import attitudes_from_images
from lorna_geo.colmap.config import OursConfig
from lorna_geo.colmap.ours import check_prior_yaws, match_images
from lorna_geo.core.poses import rot_z
from lorna_geo.core.progress import ProgressFn, null_progress
from lorna_geo.dataset.contract import Frame, read_dataset
from lorna_geo.dataset.photos import ImportConfig, ImportReport, PriorCheck, source_name
from lorna_geo.dataset.photos import import_photos as import_exif_photos

log = logging.getLogger(__name__)
F64 = NDArray[np.float64]


def yaw_check(cfg: ImportConfig) -> PriorCheck:
    """The :data:`PriorCheck` that corrects prior yaws the image geometry contradicts by
    ≥ ``cfg.yaw_fix_min_deg`` (:func:`lorna_geo.colmap.ours.check_prior_yaws`) and records
    the check in the report's ``yaw_check``."""

    def check(out: Path, frames: list[Frame], sig_world: dict[str, tuple[F64, F64]],
              rep: ImportReport, progress: ProgressFn) -> list[Frame]:
        ds = read_dataset(out, check_images=False)
        # (the import report, with the SfM width, is written after the checks)
        psi, info = check_prior_yaws(ds, OursConfig(max_features=cfg.yaw_check_features,
                                                    max_width_px=rep.sfm_width_px or 0),
                                     progress=lambda *a: None)
        fixed: dict[str, float] = {}
        out_frames = []
        for fr, a in zip(frames, psi, strict=True):
            T = fr.wTc.copy()
            if abs(np.degrees(a)) >= cfg.yaw_fix_min_deg:
                T[:3, :3] = rot_z(a) @ T[:3, :3]
                fixed[source_name(rep, fr.image)] = float(np.degrees(a))
                log.info("%s: EXIF/XMP yaw contradicts the image geometry by %+.1f deg; prior "
                         "corrected", fr.image, np.degrees(a))
            out_frames.append(Frame(fr.image, fr.timestamp, T))
        unchecked = set(info.pop("unchecked", []))
        rep.yaw_check = {**info, "min_correction_deg": cfg.yaw_fix_min_deg,
                         "residual_deg": {source_name(rep, f.image): None if k in unchecked
                                          else float(np.degrees(a))
                                          for k, (f, a) in enumerate(zip(frames, psi, strict=True))},
                         "corrected_deg": fixed}
        progress(len(frames), len(frames), f"yaw check: {len(fixed)} corrected")
        return out_frames

    return check


def _tilt_yaw_deg(R: F64) -> tuple[float, float]:
    """Tilt of the optical axis from nadir and heading of the image top (deg clockwise
    from north) of a camera→world rotation."""
    tilt = float(np.degrees(np.arccos(np.clip(-R[2, 2], -1.0, 1.0))))
    up = -R[:, 1]
    return tilt, float(np.degrees(np.arctan2(up[0], up[1])))


def attitude_check(cfg: ImportConfig) -> PriorCheck:
    """The :data:`PriorCheck` of photos without gimbal attitude: the rotations of the
    photos the images connect come from rotation averaging of the essential matrices and
    the GPS baselines (:func:`lorna_geo.colmap.attitude.attitudes_from_images`), at σ
    ``cfg.sigma_attitude_images_deg``; the others keep the loose nadir guess and the
    report says why. Sets whose photos all have gimbal data get :func:`yaw_check`, as
    does a set whose gauge cannot be fixed."""
    yaw = yaw_check(cfg)

    def check(out: Path, frames: list[Frame], sig_world: dict[str, tuple[F64, F64]],
              rep: ImportReport, progress: ProgressFn) -> list[Frame]:
        src = [source_name(rep, f.image) for f in frames]
        unknown = [rep.metadata.get(n, {}).get("attitude_source", "gimbal") != "gimbal"
                   for n in src]
        if not cfg.attitude_from_images or not any(unknown):
            return yaw(out, frames, sig_world, rep, progress)
        ds = read_dataset(out, check_images=False)
        ocfg = OursConfig(max_features=cfg.yaw_check_features,
                          spatial_neighbors=cfg.attitude_neighbors,
                          max_width_px=rep.sfm_width_px or 0)
        _, matches, rel = match_images(ds, ocfg)
        centres = np.array([f.wTc[:3, 3] for f in frames])
        est, info = attitudes_from_images(len(frames), rel, centres)
        if all(e is None for e in est):
            rep.attitude_check = {**info, "used": False}
            log.warning("attitude from the images not fixed (%s); yaw check instead",
                        info.get("reason"))
            return yaw(out, frames, sig_world, rep, progress)
        pairs_of = {k: 0 for k in range(len(frames))}
        for i, j in matches:
            pairs_of[i] += 1
            pairs_of[j] += 1
        per: dict[str, object] = {}
        out_frames = []
        sig = np.radians(np.full(3, cfg.sigma_attitude_images_deg))
        for k, (fr, e) in enumerate(zip(frames, est, strict=True)):
            T = fr.wTc.copy()
            if unknown[k] and e is not None:
                T[:3, :3] = e
                sig_world[fr.image] = (sig, sig_world[fr.image][1])
                tilt, hdg = _tilt_yaw_deg(e)
                per[src[k]] = {"tilt_deg": tilt, "yaw_deg": hdg}
            elif unknown[k]:
                per[src[k]] = {"reason": f"{pairs_of[k]} verified pairs, not in the largest "
                                         "connected set of photos: the nadir guess is kept"}
            out_frames.append(Frame(fr.image, fr.timestamp, T))
        rep.attitude_check = {**info, "used": True,
                              "sigma_deg": cfg.sigma_attitude_images_deg, "photos": per}
        n_est = sum(1 for v in per.values() if "tilt_deg" in v)
        progress(len(frames), len(frames), f"attitude from the images: {n_est}/{len(per)}")
        return out_frames

    return check


def import_photos(src: str | Path, out: str | Path, cfg: ImportConfig | None = None,
                  camera_yaml: str | Path | None = None, progress: ProgressFn = null_progress,
                  reference_cloud: str | Path | None = None,
                  colmap_reference: bool = False) -> ImportReport:
    """:func:`lorna_geo.dataset.photos.import_photos` with the image-geometry checks of
    the priors (``cfg.check_yaw``): the attitude of photos without gimbal data from the
    images (:func:`attitude_check`), the gimbal yaws checked (:func:`yaw_check`)."""
    cfg = cfg or ImportConfig()
    return import_exif_photos(src, out, cfg, camera_yaml=camera_yaml, progress=progress,
                              reference_cloud=reference_cloud, colmap_reference=colmap_reference,
                              check=attitude_check(cfg) if cfg.check_yaw else None)


__all__ = ["attitude_check", "import_photos", "yaw_check"]
