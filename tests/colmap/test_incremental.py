"""The incremental start of the photo path: poses of cameras that look anywhere (a kite's
photos) from the images alone, placed on noisy GPS centres; the GPS scatter measured
against them; overlap-guided pairs; a prior turned to a new rotation keeps its
world-frame position covariance."""

from __future__ import annotations

import numpy as np
import pytest

from lorna_geo.colmap.incremental import (
    IncrementalConfig,
    incremental_poses,
    overlap_pairs,
    robust_sim3,
    umeyama,
)
from lorna_geo.colmap.ours import _with_prior, gps_sigma_from_images
from lorna_geo.core.camera import Camera
from lorna_geo.core.poses import make_pose, nadir_wTc, so3_exp
from lorna_geo.sfm.ba import PosePrior
from lorna_geo.sfm.tracks import Tracks

CAM = Camera(800, 600, 600.0, 600.0, 399.5, 299.5)


def _look_at(c: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    """wTc of an OpenCV camera at ``c`` whose optical axis points at ``target``."""
    z = target - c
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-6 else np.array([1.0, 0.0, 0.0])
    y = np.cross(z, x)
    R = np.column_stack([x, y, z]) @ so3_exp(np.array([0.0, 0.0, roll]))
    return make_pose(R, c)


def _scene(rng: np.random.Generator, n: int = 10):
    """A kite: cameras 25-35 m up within 30 m, tilted 10-70°, looking at points on
    uneven ground; every point seen by the cameras it projects into."""
    pts = np.column_stack([rng.uniform(-60, 60, 4000), rng.uniform(-60, 60, 4000),
                           rng.normal(0, 2.0, 4000)])
    wTc = []
    for _ in range(n):
        c = np.array([rng.uniform(-15, 15), rng.uniform(-15, 15), rng.uniform(25, 35)])
        tgt = np.array([rng.uniform(-20, 20), rng.uniform(-20, 20), 0.0])
        wTc.append(_look_at(c, tgt, rng.uniform(-0.5, 0.5)))
    fi, ti, uv = [], [], []
    for k, T in enumerate(wTc):
        x = (pts - T[:3, 3]) @ T[:3, :3]
        u = CAM.fx * x[:, 0] / x[:, 2] + CAM.cx
        v = CAM.fy * x[:, 1] / x[:, 2] + CAM.cy
        ok = (x[:, 2] > 1) & (u >= 0) & (u < CAM.width) & (v >= 0) & (v < CAM.height)
        j = np.flatnonzero(ok)
        fi.append(np.full(len(j), k))
        ti.append(j)
        uv.append(np.column_stack([u[j], v[j]]) + rng.normal(0, 0.3, (len(j), 2)))
    tracks = Tracks(np.concatenate(fi), np.concatenate(ti), np.concatenate(uv))
    _, tid = np.unique(tracks.track_idx, return_inverse=True)
    tracks = Tracks(tracks.frame_idx, tid.astype(np.int64), tracks.uv)
    rel = {}
    for i in range(n):
        for j in range(i + 1, n):
            shared = np.intersect1d(tracks.track_idx[tracks.frame_idx == i],
                                    tracks.track_idx[tracks.frame_idx == j])
            if len(shared) < 30:
                continue
            M = np.linalg.inv(wTc[j]) @ wTc[i]  # x_cj = R x_ci + t
            t = M[:3, 3] / np.linalg.norm(M[:3, 3])
            rel[(i, j)] = (M[:3, :3] @ so3_exp(rng.normal(0, 2e-3, 3)), len(shared), t)
    return wTc, tracks, rel


def _angle_deg(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(A.T @ B) - 1) / 2, -1, 1))))


def test_incremental_recovers_oblique_cameras_from_nadir_priors(
        rng: np.random.Generator) -> None:
    true, tracks, rel = _scene(rng)
    # the priors: GPS centres 1 m off, attitude the nadir guess (up to 70° wrong)
    priors = [nadir_wTc(T[:3, 3] + rng.normal(0, 1.0, 3), yaw=0.0) for T in true]
    res = incremental_poses(CAM, tracks, rel, priors)
    assert res is not None
    assert res.info["resected"] == len(true) and not res.info["not_resected"]
    for T, E in zip(true, res.wTc, strict=True):
        assert E is not None
        # the absolute rotation: up to the gauge the noisy GPS leaves (1 m over ~20 m)
        assert _angle_deg(T[:3, :3], E[:3, :3]) < 5.0
        assert np.linalg.norm(T[:3, 3] - E[:3, 3]) < 2.5
    # relative rotations (gauge-free) are the images' own: far tighter
    for i in range(len(true)):
        Ri = true[0][:3, :3].T @ true[i][:3, :3]
        Ei = res.wTc[0][:3, :3].T @ res.wTc[i][:3, :3]
        assert _angle_deg(Ri, Ei) < 0.5
    good = np.isfinite(res.points[:, 0])
    assert good.sum() > 1000


def test_incremental_needs_a_verified_pair(rng: np.random.Generator) -> None:
    true, tracks, _ = _scene(rng, 4)
    assert incremental_poses(CAM, tracks, {}, true) is None
    assert incremental_poses(CAM, Tracks.empty(), {(0, 1): (np.eye(3), 50, np.ones(3))},
                             true) is None


def test_incremental_refuses_a_camera_it_cannot_resect(rng: np.random.Generator) -> None:
    true, tracks, rel = _scene(rng, 8)
    # image 7's observations replaced by noise: no PnP consensus
    bad = tracks.frame_idx == 7
    uv = tracks.uv.copy()
    uv[bad] = rng.uniform([0, 0], [CAM.width, CAM.height], (int(bad.sum()), 2))
    rel = {p: v for p, v in rel.items() if 7 not in p}
    res = incremental_poses(CAM, Tracks(tracks.frame_idx, tracks.track_idx, uv), rel,
                            true, IncrementalConfig())
    assert res is not None
    assert res.wTc[7] is None and res.info["not_resected"] == [7]


def test_robust_sim3_ignores_outlying_centres(rng: np.random.Generator) -> None:
    A = rng.normal(0, 10, (12, 3))
    R = so3_exp(np.array([0.3, -0.2, 1.0]))
    B = 2.5 * A @ R.T + np.array([5.0, -3.0, 1.0])
    B[:3] += 40.0  # three GPS fixes far off
    s, R2, t, n = robust_sim3([make_pose(np.eye(3), a) for a in A],
                              [make_pose(np.eye(3), b) for b in B], 0.1, 0.0)
    assert n == 9
    assert s == pytest.approx(2.5, rel=1e-6) and _angle_deg(R, R2) < 1e-4
    s0, R0, _ = umeyama(A, 2.5 * A @ R.T)
    assert s0 == pytest.approx(2.5) and _angle_deg(R, R0) < 1e-6


def test_gps_sigma_from_images_measures_the_scatter(rng: np.random.Generator) -> None:
    C = rng.normal(0, 20, (400, 3))
    prior = [make_pose(np.eye(3), c + rng.normal(0, [3.0, 3.0, 12.0])) for c in C]
    sh, sv = gps_sigma_from_images(prior, [make_pose(np.eye(3), c) for c in C])
    assert sh == pytest.approx(3.0, rel=0.15) and sv == pytest.approx(12.0, rel=0.15)
    assert gps_sigma_from_images(prior[:3], [None, None, None]) is None


def test_with_prior_keeps_the_world_position_covariance() -> None:
    q = PosePrior(nadir_wTc([0.0, 0.0, 30.0], yaw=0.4), np.full(3, 0.3), np.array([5.0, 5.0, 4.0]))
    R_new = _look_at(np.zeros(3), np.array([10.0, 3.0, -5.0]), 0.2)[:3, :3]

    def world(p: PosePrior) -> np.ndarray:
        R = p.wTc[:3, :3]
        return R @ p.covariance()[3:, 3:] @ R.T

    turned = _with_prior(q, R_new)
    assert np.allclose(turned.wTc[:3, :3], R_new)
    assert np.allclose(world(turned), world(q))
    wider = _with_prior(q, R_new, 10.0, 2.0)  # horizontal raised, vertical never lowered
    assert np.allclose(np.sqrt(np.diag(world(wider))), [10.0, 10.0, 4.0])


def test_overlap_pairs_proposes_views_that_share_ground(rng: np.random.Generator) -> None:
    true, tracks, _ = _scene(rng, 6)
    from lorna_geo.colmap.incremental import IncrementalResult

    pts = np.full((tracks.n_tracks, 3), np.nan)
    # the true points (the scene generator's indices are compacted: re-triangulate)
    from lorna_geo.sfm.ba import triangulate_tracks

    pts, ok = triangulate_tracks(CAM, true, tracks)
    inc = IncrementalResult([*true[:5], None], pts)
    tried = {(0, 1)}
    pairs = overlap_pairs(CAM, inc, tracks, tried, min_share=0.05, max_per_image=10)
    assert (0, 1) not in pairs
    assert all((k, 5) in pairs for k in range(5))  # the unplaced image against all
    shared = {(i, j) for i in range(5) for j in range(i + 1, 5)
              if len(np.intersect1d(tracks.track_idx[tracks.frame_idx == i],
                                    tracks.track_idx[tracks.frame_idx == j])) > 100}
    assert shared - tried <= set(pairs)
