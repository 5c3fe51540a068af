"""The COLMAP reference gets our lens freedom: on photos whose camera import-photos took
from EXIF, pycolmap runs a RADIAL camera with f, k1 and k2 refined; a calibrated
camera.yaml (or lens "fixed") keeps PINHOLE held. A lens camera round-trips through the
COLMAP model we write (OPENCV)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from lorna_geo.colmap.config import PycolmapConfig
from lorna_geo.colmap.lens import calibrates_lens
from lorna_geo.colmap.model import (
    SfmRun,
    camera_from_colmap,
    read_colmap_model,
    write_colmap_model,
)
from lorna_geo.colmap.photo_import import import_photos
from lorna_geo.colmap.pipeline import run_pycolmap
from lorna_geo.core.camera import Camera
from lorna_geo.dataset.contract import read_dataset, write_camera_yaml
from lorna_geo.dataset.photos import ImportConfig
from tests.conftest import shared_data

PHOTOS = ["DJI_0020.JPG", "DJI_0021.JPG", "DJI_0022.JPG", "DJI_0023.JPG"]


@pytest.fixture(scope="module")
def photos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = shared_data("brighton_beach")
    d = tmp_path_factory.mktemp("bb4")
    for n in PHOTOS:
        shutil.copyfile(root / "images" / n, d / n)
    return d


def test_colmap_calibrates_the_lens_of_an_exif_camera(photos: Path, tmp_path: Path) -> None:
    import_photos(photos, tmp_path / "ds", ImportConfig(width=640, check_yaw=False))
    ds = read_dataset(tmp_path / "ds")
    assert calibrates_lens(ds, PycolmapConfig().lens)
    assert not calibrates_lens(ds, PycolmapConfig(lens="fixed").lens)
    run = run_pycolmap(ds, tmp_path / "work")
    assert len(run.registered) >= 3
    rec = pycolmap.Reconstruction(str(tmp_path / "work" / "model"))
    cam = next(iter(rec.cameras.values()))
    assert cam.model.name == "RADIAL"
    # refined: f moved off EXIF's and the lens is no longer zero; ours carries it
    f, cx, cy, k1, k2 = cam.params
    assert f != pytest.approx(ds.camera.fx, rel=1e-9) and (k1, k2) != (0.0, 0.0)
    assert run.camera.dist == (k1, k2, 0.0, 0.0) and run.camera.fx == pytest.approx(f)
    assert (run.camera.cx, run.camera.cy) == (pytest.approx(cx - 0.5), pytest.approx(cy - 0.5))
    assert any("COLMAP calibrated the lens" in n for n in run.notes)
    with pytest.raises(ValueError, match="colmap.lens"):
        PycolmapConfig(lens="free")  # type: ignore[arg-type]


def test_a_calibrated_camera_yaml_is_held(photos: Path, tmp_path: Path) -> None:
    cam = tmp_path / "cam.yaml"
    write_camera_yaml(cam, Camera(4000, 2250, 2300.0, 2300.0, 1999.5, 1124.5))
    import_photos(photos, tmp_path / "ds", ImportConfig(width=640, check_yaw=False),
                  camera_yaml=cam)
    assert not calibrates_lens(read_dataset(tmp_path / "ds"), PycolmapConfig().lens)


def test_a_lens_camera_round_trips_through_the_colmap_model(tmp_path: Path) -> None:
    cam = Camera(640, 480, 500.0, 501.0, 319.5, 239.5, (-0.05, 0.01, 0.0, 0.0))
    T = np.eye(4)
    T2 = np.eye(4)
    T2[0, 3] = 1.0
    pts = np.array([[0.1, 0.2, 5.0], [-0.3, 0.1, 6.0]])
    uv = np.vstack([cam.project(pts), cam.project(pts - T2[:3, 3])])
    run = SfmRun("ours", cam, ["a.jpg", "b.jpg"], {"a.jpg": T, "b.jpg": T2}, pts, None,
                 np.array([0, 0, 1, 1]), np.array([0, 1, 0, 1]), uv)
    np.testing.assert_allclose(run.reprojection_errors_px(), 0.0, atol=1e-9)
    write_colmap_model(run, tmp_path / "m")
    c = next(iter(pycolmap.Reconstruction(str(tmp_path / "m")).cameras.values()))
    assert c.model.name == "OPENCV"
    np.testing.assert_allclose(c.params, [500.0, 501.0, 320.0, 240.0, -0.05, 0.01, 0.0, 0.0])
    # read back (compare-colmap --colmap-from): the model's own lens, not the one given
    back = read_colmap_model(tmp_path / "m", "x", run.images, Camera(640, 480, 1, 1, 0, 0))
    assert back.camera == cam
    np.testing.assert_allclose(back.reprojection_errors_px(), 0.0, atol=1e-9)
    radial = pycolmap.Camera(model="RADIAL", width=640, height=480,
                             params=[510.0, 320.0, 240.0, -0.1, 0.02])
    assert camera_from_colmap(radial, cam) == Camera(640, 480, 510.0, 510.0, 319.5, 239.5,
                                                     (-0.1, 0.02, 0.0, 0.0))
