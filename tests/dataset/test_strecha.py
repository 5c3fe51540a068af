"""Strecha ground-truth cameras → dataset with ground_truth/frames.csv."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from lorna_geo.core.errors import DatasetError
from lorna_geo.core.poses import is_rotation, rotation_angle_deg
from lorna_geo.dataset.contract import read_dataset
from lorna_geo.dataset.photos import read_prior_sigmas
from lorna_geo.dataset.strecha import import_strecha, read_strecha_camera, read_strecha_cameras
from tests.conftest import shared_data


def test_reads_fountain_cameras() -> None:
    root = shared_data("strecha_fountain_p11")
    cams = read_strecha_cameras(root)
    assert [c.image for c in cams] == [f"{k:04d}.jpg" for k in range(11)]
    c0 = cams[0]
    assert (c0.camera.width, c0.camera.height) == (3072, 2048)
    assert c0.camera.fx == pytest.approx(2759.48) and c0.camera.cy == pytest.approx(1006.81)
    assert is_rotation(c0.wTc[:3, :3])
    # x_w = R·x_c + C: the camera centre is C, and R's first row is as in the file
    np.testing.assert_allclose(c0.wTc[:3, 3], [-7.28137, -7.57667, 0.204446])
    np.testing.assert_allclose(c0.wTc[0, :3], [0.450927, -0.0945642, -0.887537], atol=1e-5)


def test_true_poses_satisfy_epipolar_geometry() -> None:
    """SIFT matches of 0004/0005 (downscaled) lie on the epipolar lines of the true poses
    — the convention check of SOURCE.md, at 1/4 size."""
    root = shared_data("strecha_fountain_p11")
    cams = {c.image: c for c in read_strecha_cameras(root)}
    s = 0.25
    imgs = [cv2.resize(cv2.imread(str(root / "images" / n), cv2.IMREAD_GRAYSCALE), None, fx=s, fy=s,
                       interpolation=cv2.INTER_AREA) for n in ("0004.jpg", "0005.jpg")]
    sift = cv2.SIFT_create(2000)
    (k1, d1), (k2, d2) = (sift.detectAndCompute(i, None) for i in imgs)
    good = [a for a, b in cv2.BFMatcher().knnMatch(d1, d2, k=2) if a.distance < 0.7 * b.distance]
    p1 = np.array([k1[m.queryIdx].pt for m in good])
    p2 = np.array([k2[m.trainIdx].pt for m in good])
    K = cams["0004.jpg"].camera.scaled(s).K
    A, B = cams["0004.jpg"].wTc, cams["0005.jpg"].wTc
    bTa = np.linalg.inv(B) @ A
    R, t = bTa[:3, :3], bTa[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F = np.linalg.inv(K).T @ tx @ R @ np.linalg.inv(K)
    h1 = np.column_stack([p1, np.ones(len(p1))])
    h2 = np.column_stack([p2, np.ones(len(p2))])
    lines = h1 @ F.T
    d = np.abs(np.sum(lines * h2, axis=1)) / np.linalg.norm(lines[:, :2], axis=1)
    assert len(good) > 200
    assert np.median(d) < 0.5


def test_import_subset_with_noise(tmp_path: Path) -> None:
    root = shared_data("strecha_fountain_p11")
    names = ["0003.jpg", "0004.jpg", "0005.jpg"]
    out = import_strecha(root, tmp_path / "ds", width=384, noise_pos_m=0.5, noise_rot_deg=2.0,
                         rng=np.random.default_rng(1), images=names)
    ds = read_dataset(out)
    assert [f.image for f in ds.frames] == names
    assert (ds.camera.width, ds.camera.height) == (384, 256)
    assert ds.camera.fx == pytest.approx(2759.48 / 8, rel=1e-6)
    assert ds.true_frames is not None
    truth = {c.image: c.wTc for c in read_strecha_cameras(root)}
    for f, g in zip(ds.frames, ds.true_frames, strict=True):
        np.testing.assert_allclose(g.wTc, truth[f.image], atol=1e-6)
        dp = np.linalg.norm(f.wTc[:3, 3] - g.wTc[:3, 3])
        dr = rotation_angle_deg(f.wTc[:3, :3].T @ g.wTc[:3, :3])
        assert 0 < dp < 3.0 and 0 < dr < 10.0
    sig = read_prior_sigmas(out)
    assert sig is not None and set(sig) == set(names)
    np.testing.assert_allclose(sig["0004.jpg"].sigma_pos_m, 0.5)
    np.testing.assert_allclose(np.degrees(sig["0004.jpg"].sigma_rot_rad), 2.0)


def test_bad_inputs(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="no ground-truth"):
        read_strecha_cameras(tmp_path)
    bad = tmp_path / "x.jpg.camera"
    bad.write_text("1 2 3\n")
    with pytest.raises(DatasetError, match="26 numbers"):
        read_strecha_camera(bad)
    bad.write_text(" ".join(["1"] * 26))
    with pytest.raises(DatasetError, match="rotation"):
        read_strecha_camera(bad)
    with pytest.raises(ValueError, match="rng"):
        import_strecha(shared_data("strecha_fountain_p11"), tmp_path / "o", noise_pos_m=1.0)
