"""Importers from the ecosystem's formats into the dataset contract (DESIGN §4):
a COLMAP model (text or binary, read through pycolmap) and a TUM trajectory.

Pixel convention: COLMAP puts the origin at the top-left *corner* of the image (first
pixel centre at 0.5); we follow OpenCV (first pixel centre at 0). The principal point is
shifted by −0.5 px on import.
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np

from lorna_geo.core.camera import Camera
from lorna_geo.core.errors import DatasetError
from lorna_geo.core.poses import inverse, make_pose, pose_from_tq
from lorna_geo.dataset.contract import Frame, write_camera_yaml, write_frames_csv

log = logging.getLogger(__name__)

COLMAP_PIXEL_OFFSET = 0.5


def _camera_from_colmap(cam: object) -> Camera:
    """Our Camera from a pycolmap.Camera; models without an exact equivalent are refused."""
    name = getattr(cam, "model_name", None) or str(cam.model).split(".")[-1]  # type: ignore[attr-defined]
    p = [float(x) for x in cam.params]  # type: ignore[attr-defined]
    w, h = int(cam.width), int(cam.height)  # type: ignore[attr-defined]
    off = COLMAP_PIXEL_OFFSET
    if name == "SIMPLE_PINHOLE":
        f, cx, cy = p
        return Camera(w, h, f, f, cx - off, cy - off)
    if name == "PINHOLE":
        fx, fy, cx, cy = p
        return Camera(w, h, fx, fy, cx - off, cy - off)
    if name == "SIMPLE_RADIAL":
        f, cx, cy, k = p
        return Camera(w, h, f, f, cx - off, cy - off, (k, 0.0, 0.0, 0.0))
    if name == "RADIAL":
        f, cx, cy, k1, k2 = p
        return Camera(w, h, f, f, cx - off, cy - off, (k1, k2, 0.0, 0.0))
    if name == "OPENCV":
        fx, fy, cx, cy, k1, k2, p1, p2 = p
        return Camera(w, h, fx, fy, cx - off, cy - off, (k1, k2, p1, p2))
    raise DatasetError("cameras", f"COLMAP camera model {name} has no pinhole + radial-tangential "
                       "equivalent; undistort the model with COLMAP first", field="model")


def read_colmap_model(model_dir: str | Path, fps: float = 1.0) -> tuple[Camera, list[Frame]]:
    """Camera and registered frames (sorted by image name, wTc) of a COLMAP model.

    COLMAP stores no time: frame k gets timestamp k / ``fps``. A model with several
    cameras is refused (the contract has one camera)."""
    import pycolmap  # the COLMAP check is the one place pycolmap is used

    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        raise DatasetError(model_dir, "COLMAP model folder not found")
    try:
        rec = pycolmap.Reconstruction(str(model_dir))
    except Exception as e:  # noqa: BLE001 - pycolmap raises plain RuntimeErrors
        raise DatasetError(model_dir, f"pycolmap cannot read the model: {e}") from e
    if len(rec.cameras) != 1:
        raise DatasetError(model_dir, f"model has {len(rec.cameras)} cameras; the dataset "
                           "contract holds exactly one", field="cameras")
    camera = _camera_from_colmap(next(iter(rec.cameras.values())))
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    frames = []
    for k, im in enumerate(images):
        cfw = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
        cTw = make_pose(cfw.rotation.matrix(), cfw.translation)
        frames.append(Frame(im.name, k / fps, inverse(cTw)))
    if not frames:
        raise DatasetError(model_dir, "model has no registered images", field="images")
    return camera, frames


def read_tum_trajectory(path: str | Path) -> list[tuple[float, np.ndarray]]:
    """TUM RGB-D trajectory lines ``timestamp tx ty tz qx qy qz qw`` → [(t, wTc)]."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "TUM trajectory file not found")
    out = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != 8:
            raise DatasetError(path, f"line {lineno}: {len(parts)} values, expected 8 "
                               "(timestamp tx ty tz qx qy qz qw)", field=f"line {lineno}")
        try:
            v = np.array([float(x) for x in parts])
        except ValueError:
            raise DatasetError(path, f"line {lineno}: not a number", field=f"line {lineno}") from None
        if not np.isfinite(v).all():
            raise DatasetError(path, f"line {lineno}: non-finite pose", field=f"line {lineno}")
        out.append((float(v[0]), pose_from_tq(v[1:4], v[4:8])))
    return out


def frames_from_tum(
    trajectory: list[tuple[float, np.ndarray]], image_times: dict[str, float],
    max_dt: float = 0.02,
) -> list[Frame]:
    """Associate each image (name → capture time) with the nearest trajectory pose within
    ``max_dt`` seconds (as TUM's associate.py); images without a pose are an error."""
    if not trajectory:
        raise DatasetError("trajectory", "empty trajectory")
    ts = np.array([t for t, _ in trajectory])
    frames = []
    for name, t in sorted(image_times.items(), key=lambda kv: kv[1]):
        k = int(np.argmin(np.abs(ts - t)))
        if abs(ts[k] - t) > max_dt:
            raise DatasetError(name, f"no trajectory pose within {max_dt} s of image time {t}",
                               field="timestamp")
        frames.append(Frame(name, t, trajectory[k][1]))
    return frames


def import_colmap_dataset(model_dir: str | Path, image_dir: str | Path, out: str | Path,
                          fps: float = 1.0) -> Path:
    """Write a contract dataset at ``out`` from a COLMAP model and its image folder
    (images copied bit for bit)."""
    camera, frames = read_colmap_model(model_dir, fps)
    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    for f in frames:
        src = Path(image_dir) / f.image
        if not src.is_file():
            raise DatasetError(src, f"image '{f.image}' of the COLMAP model is absent", field="image")
        (out / "images" / f.image).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, out / "images" / f.image)
    write_camera_yaml(out / "camera.yaml", camera)
    write_frames_csv(out / "frames.csv", frames)
    return out
