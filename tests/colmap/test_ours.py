"""Pieces of our pipeline: pair selection, pair verification, union-find tracks, prior-yaw
correction, model export round trip."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
import pytest

from lorna_geo.colmap.config import OursConfig
from lorna_geo.colmap.matching import _match_pair, build_tracks, select_pairs
from lorna_geo.colmap.model import SfmRun, read_colmap_model, write_colmap_model
from lorna_geo.colmap.ours import yaw_corrections
from lorna_geo.core.camera import Camera
from lorna_geo.core.poses import make_pose, nadir_wTc, rot_z, so3_exp

CAM = Camera(640, 480, 500.0, 500.0, 319.5, 239.5)


def test_select_pairs() -> None:
    c = np.column_stack([np.arange(10.0), np.zeros(10), np.zeros(10)])
    pairs = select_pairs(c, OursConfig(exhaustive_max_images=0, sequential_overlap=1,
                                       spatial_neighbors=2))
    assert (0, 1) in pairs and (0, 2) in pairs and (0, 5) not in pairs
    assert all(i < j for i, j in pairs)
    assert len(select_pairs(c, OursConfig(exhaustive_max_images=10))) == 45


def _two_views(rng: np.random.Generator, n: int, outliers: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Keypoints of n ground points in two nadir views 4 m apart at 20 m (0.3 px noise),
    the given share of them moved anywhere in the second image, and per-point random
    descriptors (the same in both views, so the ratio test pairs point k with k)."""
    A = nadir_wTc([0.0, 0.0, 20.0], yaw=0.0)
    B = nadir_wTc([4.0, 0.5, 20.5], yaw=0.1)
    pts = np.column_stack([rng.uniform(-12, 12, n), rng.uniform(-9, 9, n),
                           rng.uniform(-1, 1, n)])
    uv = [CAM.project((pts - T[:3, 3]) @ T[:3, :3]) + rng.normal(0, 0.3, (n, 2)) for T in (A, B)]
    bad = rng.random(n) < outliers
    uv[1][bad] = rng.uniform([0, 0], [CAM.width, CAM.height], (int(bad.sum()), 2))
    d = rng.random((n, 128)).astype(np.float32)
    return uv[0], uv[1], d, d.copy(), ~bad


@pytest.mark.parametrize("outliers", [0.3, 0.7])
def test_usac_screen_keeps_ransacs_inliers(rng: np.random.Generator, outliers: float) -> None:
    k1, k2, d1, d2, good = _two_views(rng, 300, outliers)
    with_screen = _match_pair(d1, d2, k1, k2, CAM.K, OursConfig(ransac_px=1.0), seed=7)
    without = _match_pair(d1, d2, k1, k2, CAM.K, OursConfig(ransac_px=1.0, usac_screen=False),
                          seed=7)
    # the screen only decides whether RANSAC runs: the same inliers, the same geometry
    np.testing.assert_array_equal(with_screen[0], without[0])
    np.testing.assert_allclose(with_screen[1], without[1])
    m = with_screen[0]
    assert len(m) >= 0.8 * good.sum() and good[m[:, 0]].mean() > 0.97


def test_usac_screen_rejects_unrelated_images(rng: np.random.Generator) -> None:
    k1, k2, d1, d2, _ = _two_views(rng, 120, 1.0)  # every match is a look-alike
    cfg = OursConfig(ransac_px=1.0)
    assert len(_match_pair(d1, d2, k1, k2, CAM.K, cfg, seed=3)[0]) == 0
    assert len(_match_pair(d1, d2, k1, k2, CAM.K,
                           OursConfig(ransac_px=1.0, usac_screen=False), seed=3)[0]) == 0


def test_build_tracks_merges_chains_and_drops_inconsistent() -> None:
    kps = [np.array([[1.0, 1.0], [2.0, 2.0]]), np.array([[3.0, 3.0], [4.0, 4.0]]),
           np.array([[5.0, 5.0]])]
    matches = {(0, 1): np.array([[0, 0], [1, 1]]), (1, 2): np.array([[0, 0]]),
               (0, 2): np.array([[1, 0]])}  # makes the track of 2 contain image 0 twice
    tr = build_tracks(kps, matches)
    # component {0:0, 1:0, 2:0, 0:1, 1:1} holds image 0 twice → dropped entirely
    assert len(tr) == 0
    tr = build_tracks(kps, {(0, 1): np.array([[0, 0]]), (1, 2): np.array([[0, 0]])})
    assert tr.n_tracks == 1 and sorted(tr.frame_idx.tolist()) == [0, 1, 2]


def test_yaw_corrections_find_flipped_priors(rng: np.random.Generator) -> None:
    true = [nadir_wTc([5.0 * k, 0.0, 40.0], yaw=0.3 + rng.normal(0, 0.02)) for k in range(8)]
    prior = [T.copy() for T in true]
    for k in (5, 6):
        prior[k][:3, :3] = rot_z(np.pi) @ prior[k][:3, :3]
    rel = {}
    for i in range(8):
        for j in range(i + 1, min(8, i + 3)):
            R = (np.linalg.inv(true[j]) @ true[i])[:3, :3]  # c_j R c_i from the images
            rel[(i, j)] = (R @ so3_exp(rng.normal(0, 1e-3, 3)), 100)
    psi = np.degrees(yaw_corrections(prior, rel))
    assert np.all(np.abs(psi[[0, 1, 2, 3, 4, 7]]) < 1.0)
    assert np.all(np.abs(np.abs(psi[[5, 6]]) - 180.0) < 1.0)


def test_model_round_trip(tmp_path: Path, rng: np.random.Generator) -> None:
    names = ["a.png", "b.png", "c.png"]
    wTc = {n: make_pose(so3_exp(rng.normal(0, 0.05, 3)) @ np.diag([1.0, -1.0, -1.0]),
                        [2.0 * k, 0.0, 10.0]) for k, n in enumerate(names)}
    pts = np.column_stack([rng.uniform(-3, 7, 50), rng.uniform(-3, 3, 50), np.zeros(50)])
    oi, op, ouv = [], [], []
    for k, n in enumerate(names):
        T = wTc[n]
        pc = (pts - T[:3, 3]) @ T[:3, :3]
        uv = CAM.project(pc) + rng.normal(0, 0.3, (50, 2))
        oi += [k] * 50
        op += list(range(50))
        ouv.append(uv)
    run = SfmRun("t", CAM, names + ["d.png"], wTc, pts, None, np.array(oi), np.array(op),
                 np.concatenate(ouv))
    write_colmap_model(run, tmp_path / "m")
    rec = pycolmap.Reconstruction(str(tmp_path / "m"))
    assert rec.num_reg_images() == 3 and rec.num_points3D() == 50
    back = read_colmap_model(tmp_path / "m", "t", run.images, CAM)
    assert back.unregistered == ["d.png"]
    for n in names:
        np.testing.assert_allclose(back.wTc[n], wTc[n], atol=1e-9)
    e0, e1 = run.reprojection_errors_px(), back.reprojection_errors_px()
    assert np.median(e1) == pytest.approx(np.median(e0), rel=1e-6)
    assert np.median(e0) == pytest.approx(0.3 * np.sqrt(2 * np.log(4)), rel=0.3)
