"""Strecha et al. (CVPR 2008) multi-view sets with ground-truth cameras → a dataset in the
contract (DESIGN §4) whose ``ground_truth/frames.csv`` holds the true poses.

Each ``gt_dense_cameras/<image>.camera`` file holds, as plain numbers::

    K (3 rows) · distortion (1 row, 3 numbers) · R (3 rows) · C (1 row) · width height

where R maps camera → world (x_w = R·x_c + C) and the camera is OpenCV-optical, so the
true ``wTc`` is simply ``[R | C]``. The world frame of the set is arbitrary (not ENU; the
fountain's "up" is roughly +z), metres.

The priors in ``frames.csv`` are the true poses perturbed by a seeded random error
(position ``noise_pos_m`` per axis, rotation ``noise_rot_deg`` per axis), and their
standard deviations go to the side file ``priors_sigma.csv`` (see
:mod:`lorna_geo.dataset.photos`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from lorna_geo.core.camera import Camera
from lorna_geo.core.errors import DatasetError
from lorna_geo.core.poses import is_rotation, make_pose, so3_exp
from lorna_geo.core.progress import ProgressFn, null_progress
from lorna_geo.dataset.contract import Frame, write_dataset
from lorna_geo.dataset.photos import PriorSigma, write_prior_sigmas

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class StrechaCamera:
    """One ground-truth camera: image name, intrinsics (full size), pose wTc (4×4)."""

    image: str
    camera: Camera
    wTc: NDArray[np.float64]


def read_strecha_camera(path: str | Path) -> StrechaCamera:
    """Parse one ``<image>.camera`` file (format in the module docstring)."""
    path = Path(path)
    try:
        vals = [float(t) for t in path.read_text().split()]
    except (OSError, ValueError) as e:
        raise DatasetError(path, f"not a readable Strecha camera file ({e})") from e
    if len(vals) != 9 + 3 + 9 + 3 + 2:
        raise DatasetError(path, f"expected 26 numbers (K 9, distortion 3, R 9, C 3, width "
                           f"height), got {len(vals)}")
    K = np.array(vals[0:9]).reshape(3, 3)
    dist = vals[9:12]
    R = np.array(vals[12:21]).reshape(3, 3)
    C = np.array(vals[21:24])
    w, h = int(vals[24]), int(vals[25])
    if not is_rotation(R, tol=1e-4):
        raise DatasetError(path, "R is not a rotation matrix (orthonormal, det +1)", field="R")
    # Re-orthonormalise the 6-digit rotation so downstream checks at 1e-6 pass.
    U, _, Vt = np.linalg.svd(R)
    R = U @ Vt
    if dist[2] != 0.0:
        log.warning("%s: third distortion coefficient %g ignored", path, dist[2])
    cam = Camera(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2], (dist[0], dist[1], 0.0, 0.0))
    name = path.name[: -len(".camera")] if path.name.endswith(".camera") else path.stem
    return StrechaCamera(name, cam, make_pose(R, C))


def read_strecha_cameras(root: str | Path) -> list[StrechaCamera]:
    """All cameras of a Strecha set folder (``<root>/gt_dense_cameras/*.camera``), sorted
    by image name."""
    root = Path(root)
    folder = root / "gt_dense_cameras"
    files = sorted(folder.glob("*.camera")) if folder.is_dir() else []
    if not files:
        raise DatasetError(folder, "no ground-truth *.camera files found (expected a Strecha "
                           "set with gt_dense_cameras/)")
    return [read_strecha_camera(f) for f in files]


def import_strecha(
    src: str | Path,
    out: str | Path,
    width: int | None = None,
    noise_pos_m: float = 0.0,
    noise_rot_deg: float = 0.0,
    rng: np.random.Generator | None = None,
    images: list[str] | None = None,
    progress: ProgressFn = null_progress,
) -> Path:
    """Write a contract dataset from a Strecha set.

    ``width``: working image width (px), images downscaled with area interpolation and the
    intrinsics scaled with them (None = full size). ``images``: subset of image names
    (default all). Priors = truth ⊕ N(0, noise) (rotation noise applied in the camera frame,
    wTc·Exp(δ)); needs ``rng`` when a noise is non-zero. Returns ``out``.
    """
    src = Path(src)
    cams = read_strecha_cameras(src)
    if images is not None:
        by_name = {c.image: c for c in cams}
        missing = [n for n in images if n not in by_name]
        if missing:
            raise DatasetError(src / "gt_dense_cameras", f"no ground-truth camera for {missing}")
        cams = [by_name[n] for n in images]
    if (noise_pos_m > 0 or noise_rot_deg > 0) and rng is None:
        raise ValueError("import_strecha: a seeded rng is needed for non-zero prior noise")
    cam0 = cams[0].camera
    s = 1.0 if width is None else width / cam0.width
    camera = cam0.scaled(s) if s != 1.0 else cam0
    imgs: dict[str, NDArray[np.uint8]] = {}
    frames, true_frames, sigmas = [], [], {}
    for k, c in enumerate(cams):
        p = src / "images" / c.image
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise DatasetError(p, "image missing or cannot be decoded", field="image")
        if (img.shape[1], img.shape[0]) != (c.camera.width, c.camera.height):
            raise DatasetError(p, f"image is {img.shape[1]}x{img.shape[0]}, its camera file "
                               f"says {c.camera.width}x{c.camera.height}", field="width,height")
        if s != 1.0:
            img = cv2.resize(img, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
        imgs[c.image] = img
        prior = c.wTc.copy()
        if rng is not None:
            dr = rng.normal(0.0, np.radians(noise_rot_deg), 3)
            dp = rng.normal(0.0, noise_pos_m, 3)
            prior[:3, :3] = c.wTc[:3, :3] @ so3_exp(dr)
            prior[:3, 3] = c.wTc[:3, 3] + dp
        frames.append(Frame(c.image, float(k), prior))
        true_frames.append(Frame(c.image, float(k), c.wTc))
        sigmas[c.image] = PriorSigma(
            np.full(3, np.radians(max(noise_rot_deg, 1e-3))), np.full(3, max(noise_pos_m, 1e-3)))
        progress(k + 1, len(cams), c.image)
    write_dataset(out, camera, frames, imgs, true_frames=true_frames)
    write_prior_sigmas(Path(out), sigmas)
    log.info("strecha: %d images → %s (%dx%d)", len(cams), out, camera.width, camera.height)
    return Path(out)
