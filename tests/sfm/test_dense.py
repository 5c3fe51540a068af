"""Dense depth: rectification from the relative pose + SGBM, against known geometry."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from lorna_geo.core.camera import Camera
from lorna_geo.core.poses import make_pose, nadir_wTc, so3_exp
from lorna_geo.sfm.config import DenseConfig
from lorna_geo.sfm.dense import DegeneratePairError, dense_pair, depth_errors, depth_image
from tests.conftest import shared_data
from tests.sfm.synth import plane_texture, render_plane

CAM = Camera(320, 240, 260.0, 260.0, 159.5, 119.5)


@pytest.fixture(scope="module")
def texture() -> np.ndarray:
    return plane_texture(np.random.default_rng(7))


@pytest.mark.parametrize(
    "offset",
    [(1.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, -0.9, 0.1), (0.7, 0.7, 0.0)],
    ids=["east", "west", "north", "south", "diagonal"],
)
def test_moving_nadir_pair_depth_within_sigma(texture: np.ndarray, offset: tuple) -> None:
    A = nadir_wTc([0.0, 0.0, 10.0], yaw=0.1)
    B = make_pose(A[:3, :3] @ so3_exp([0.01, -0.02, 0.03]), A[:3, 3] + np.array(offset))
    ia, da = render_plane(texture, 0.05, CAM, A)
    ib, db = render_plane(texture, 0.05, CAM, B)
    r = dense_pair(ia, ib, CAM, CAM, A, B, DenseConfig(num_disparities=64))
    ref_cam, ref_depth = CAM, (da if r.ref == 0 else db)
    err, sig = depth_errors(r, ref_cam, ref_depth)
    assert len(err) > 0.5 * CAM.width * CAM.height
    assert np.median(np.abs(err)) < 1.5 * np.median(sig)
    # the world cloud lies on the plane z = 0
    assert abs(np.median(r.cloud.xyz[:, 2])) < np.median(sig)
    assert np.allclose(r.cloud.footprint, r.depth / r.focal_px)
    assert np.allclose(r.cloud.sigma, r.depth**2 / (r.focal_px * r.baseline_m) * 0.25)


def test_no_lateral_baseline_is_degenerate(texture: np.ndarray) -> None:
    A = nadir_wTc([0.0, 0.0, 10.0])
    ia, _ = render_plane(texture, 0.05, CAM, A)
    with pytest.raises(DegeneratePairError, match="lateral baseline"):
        dense_pair(ia, ia, CAM, CAM, A, A)
    B = nadir_wTc([0.0, 0.0, 8.0])
    with pytest.raises(DegeneratePairError):
        dense_pair(ia, ia, CAM, CAM, A, B)


def test_bad_image_size(texture: np.ndarray) -> None:
    A = nadir_wTc([0.0, 0.0, 10.0])
    B = nadir_wTc([1.0, 0.0, 10.0])
    with pytest.raises(ValueError, match="image 1"):
        dense_pair(np.zeros((240, 320), np.uint8), np.zeros((10, 10), np.uint8), CAM, CAM, A, B)


def middlebury_metrics(cfg: DenseConfig) -> dict[str, float]:
    d = shared_data("middlebury2014_motorcycle")
    left = cv2.imread(str(d / "motorcycle_left.png"))[:, :, ::-1]
    right = cv2.imread(str(d / "motorcycle_right.png"))[:, :, ::-1]
    gt = np.load(d / "motorcycle_disp.npz")["arr_0"]
    f, cx, cy, doffs, b = 994.978, 311.193, 254.877, 31.086, 0.193001
    h, w = gt.shape
    cl = Camera(w, h, f, f, cx, cy)
    cr = Camera(w, h, f, f, cx + doffs, cy)  # doffs = cx_right − cx_left
    r = dense_pair(left, right, cl, cr, np.eye(4), make_pose(np.eye(3), [b, 0, 0]), cfg)
    gtv = np.isfinite(gt)
    gtz = np.where(gtv, f * b / (gt + doffs), np.nan)
    z = depth_image(r, cl)
    m = gtv & np.isfinite(z)
    rel = np.abs(z[m] - gtz[m]) / gtz[m]
    bad = np.abs(f * b / z[m] - doffs - gt[m]) > 2.0
    return {"median_rel_depth_error": float(np.median(rel)),
            "bad2_of_valid": float(bad.mean()),
            "bad2_all": float((bad.sum() + gtv.sum() - m.sum()) / gtv.sum()),
            "coverage": float(m.sum() / gtv.sum())}


def test_middlebury_motorcycle() -> None:
    m = middlebury_metrics(DenseConfig(num_disparities=112))
    assert m["median_rel_depth_error"] <= 0.02
    assert m["bad2_of_valid"] < 0.15
    assert m["coverage"] > 0.6
