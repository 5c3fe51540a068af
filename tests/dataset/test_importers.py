from __future__ import annotations

import numpy as np
import pytest

from lorna_geo.core.errors import DatasetError
from lorna_geo.core.poses import inverse, pose_to_tq
from lorna_geo.dataset.contract import read_dataset
from lorna_geo.dataset.importers import (
    frames_from_tum,
    import_colmap_dataset,
    read_colmap_model,
    read_tum_trajectory,
)
from tests.dataset.conftest import make_frames


def _write_colmap_text(d, frames):
    d.mkdir(parents=True)
    (d / "cameras.txt").write_text("1 OPENCV 64 48 50 51 32 24 0.01 0 0 0\n")
    lines = []
    for k, f in enumerate(frames, start=1):
        t, q = pose_to_tq(inverse(f.wTc))  # COLMAP stores cam_from_world, quaternion w first
        vals = " ".join(f"{v:.17g}" for v in [q[3], q[0], q[1], q[2], *t])
        lines.append(f"{k} {vals} 1 {f.image}")
        lines.append("")
    (d / "images.txt").write_text("\n".join(lines) + "\n")
    (d / "points3D.txt").write_text("")


def test_colmap_text_model_through_pycolmap(tmp_path, rng):
    frames = make_frames(rng, 3)
    _write_colmap_text(tmp_path / "sparse", frames)
    cam, got = read_colmap_model(tmp_path / "sparse", fps=10)
    assert (cam.cx, cam.cy) == (31.5, 23.5)  # COLMAP's corner origin shifted to OpenCV's
    assert cam.dist[0] == pytest.approx(0.01)
    for a, b in zip(got, frames, strict=True):
        assert a.image == b.image
        np.testing.assert_allclose(a.wTc, b.wTc, atol=1e-6)
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    import cv2

    for f in frames:
        cv2.imwrite(str(imgs / f.image), rng.integers(0, 255, (48, 64), dtype=np.uint8))
    ds = read_dataset(import_colmap_dataset(tmp_path / "sparse", imgs, tmp_path / "ds"))
    assert len(ds.frames) == 3 and ds.frames[1].timestamp == pytest.approx(1.0)


def test_colmap_model_errors(tmp_path):
    with pytest.raises(DatasetError, match="not found"):
        read_colmap_model(tmp_path / "none")
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "cameras.txt").write_text("1 FISHEYE 64 48 50 32 24 0.1\n")
    with pytest.raises(DatasetError):
        read_colmap_model(tmp_path / "m")


def test_tum_trajectory(tmp_path, rng):
    frames = make_frames(rng, 4)
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for k, f in enumerate(frames):
        t, q = pose_to_tq(f.wTc)
        lines.append(" ".join(repr(float(v)) for v in [k * 0.5, *t, *q]))
    (tmp_path / "traj.txt").write_text("\n".join(lines))
    traj = read_tum_trajectory(tmp_path / "traj.txt")
    got = frames_from_tum(traj, {"a.png": 0.49, "b.png": 1.0})
    np.testing.assert_allclose(got[0].wTc, frames[1].wTc, atol=1e-12)
    with pytest.raises(DatasetError, match="no trajectory pose"):
        frames_from_tum(traj, {"c.png": 0.25})
    (tmp_path / "bad.txt").write_text("0 1 2 3\n")
    with pytest.raises(DatasetError, match="line 1: 4 values"):
        read_tum_trajectory(tmp_path / "bad.txt")
