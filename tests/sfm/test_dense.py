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


def test_forward_motion_with_the_epipole_in_the_image_is_degenerate(texture: np.ndarray) -> None:
    """A camera tilted 60° that moves 1 m along its view and 0.4 m sideways (a kite's
    oblique photos): the other centre projects inside the image, and planar rectification
    (which turned such pairs into a negative focal length and no points) is refused."""
    A = make_pose(nadir_wTc([0.0, 0.0, 10.0])[:3, :3] @ so3_exp([np.radians(60.0), 0, 0]),
                  [0.0, 0.0, 10.0])
    B = make_pose(A[:3, :3], A[:3, 3] + A[:3, :3] @ np.array([0.4, 0.0, 1.0]))
    ia, _ = render_plane(texture, 0.05, CAM, A)
    with pytest.raises(DegeneratePairError, match="epipole lies inside the image"):
        dense_pair(ia, ia, CAM, CAM, A, B)
    # the same cameras moving sideways (epipole far outside) are a pair
    C = make_pose(A[:3, :3], A[:3, 3] + A[:3, :3] @ np.array([1.0, 0.0, 0.05]))
    ic, _ = render_plane(texture, 0.05, CAM, C)
    assert len(dense_pair(ia, ic, CAM, CAM, A, C, DenseConfig(num_disparities=64)).cloud) > 0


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


def test_band_prepass_narrows_the_search_and_keeps_the_depths(texture: np.ndarray,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """A half-size SGBM pass shrinks a wide search band (the sparse depths' ±20–25 %) to
    the ground in view plus the margin: the full-size search is a fraction as wide, the
    depths as accurate and as many."""
    import lorna_geo.sfm.dense as dense_mod

    A = nadir_wTc([0.0, 0.0, 10.0], yaw=0.1)
    B = make_pose(A[:3, :3], A[:3, 3] + np.array([3.0, 0.0, 0.0]))
    ia, da = render_plane(texture, 0.05, CAM, A)
    ib, db = render_plane(texture, 0.05, CAM, B)
    bands: list[int] = []
    orig = dense_mod._matcher

    def spy(cfg: DenseConfig, lo: int, num: int):  # noqa: ANN202
        bands.append(num)
        return orig(cfg, lo, num)

    monkeypatch.setattr(dense_mod, "_matcher", spy)
    out = {}
    for m in (0.0, 4.0):
        bands.clear()
        r = dense_pair(ia, ib, CAM, CAM, A, B, DenseConfig(band_prepass_margin_px=m),
                       depth_range_m=(0.8 * 9.0, 1.25 * 11.0))
        err, sig = depth_errors(r, CAM, da if r.ref == 0 else db)
        out[m] = (bands[-1], len(bands), len(err), float(np.median(np.abs(err))), float(np.median(sig)))
    (wide, n0, pts0, e0, s0), (narrow, n1, pts1, e1, _) = out[0.0], out[4.0]
    assert n0 == 1 and n1 == 2  # one half-size pass first
    assert narrow <= 0.5 * wide
    assert pts1 >= 0.97 * pts0 and e1 <= 1.1 * e0 + 0.1 * s0
    with pytest.raises(ValueError, match="band_prepass_margin_px"):
        DenseConfig(band_prepass_margin_px=-1.0)


def test_a_distorted_lens_keeps_its_focal_length_and_no_edge_outliers() -> None:
    """A barrel lens (k1 = -0.25): rectification keeps the focal length (alpha = 1 used to
    shrink it to 419 of 500 px to fit the undistorted corners), and the outermost source
    pixels, which blend with the black beyond along the curved edge, give no points (they
    were depths metres long). The depths stay as good as an ideal pinhole's."""
    from lorna_geo.sim.render import Renderer
    from lorna_geo.sim.scenarios import build_terrain, load_scenario

    ter = build_terrain(load_scenario("jezero"), seed=21, size_m=70.0)
    rend = Renderer(ter)
    pin = Camera(640, 480, 500.0, 500.0, 319.5, 239.5)
    lens = Camera(640, 480, 500.0, 500.0, 319.5, 239.5, dist=(-0.25, 0.08, 0.001, -0.0005))
    A = nadir_wTc([-3.0, 0.0, rend.height_at(-3.0, 0.0) + 30.0])
    B = nadir_wTc([3.0, 0.0, rend.height_at(3.0, 0.0) + 30.0])
    out = {}
    for name, cam in (("pinhole", pin), ("lens", lens)):
        ia, ib = (rend.render(cam, T, np.random.default_rng(k)).image for k, T in enumerate((A, B)))
        res = dense_pair(ia, ib, cam, cam, A, B, DenseConfig(), depth_range_m=(20.0, 40.0))
        p = res.cloud.xyz
        e = p[:, 2] - ter.dem.sample(p[:, 0], p[:, 1])
        out[name] = (res.focal_px, len(p), e)
    f_lens, n_lens, e_lens = out["lens"]
    f_pin, n_pin, e_pin = out["pinhole"]
    assert f_lens == pytest.approx(500.0, rel=2e-3) and f_pin == pytest.approx(500.0, rel=2e-3)
    assert n_lens > n_pin  # the lens sees more ground
    assert np.sum(np.abs(e_lens) > 1.0) == 0
    mad = [1.4826 * np.median(np.abs(e - np.median(e))) for e in (e_pin, e_lens)]
    assert mad[1] < 1.25 * mad[0] + 0.005
