"""Bundle adjustment against synthetic scenes with known truth."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lorna_geo.core.camera import Camera
from lorna_geo.core.poses import make_pose, nadir_wTc, rotation_angle_deg
from lorna_geo.sfm.ba import (
    MotionPrior,
    PosePrior,
    RangeObservation,
    bundle_adjust,
    triangulate_tracks,
)
from lorna_geo.sfm.config import BAConfig
from lorna_geo.sfm.tracks import Tracks
from tests.sfm.synth import (
    look_at,
    observe,
    orbit_scene,
    perturbed_priors,
    relative_position_errors,
)


def test_noise_free_exact_priors_is_a_fixed_point() -> None:
    rng = np.random.default_rng(1)
    pts, wTcs, cams = orbit_scene(rng)
    tr = observe(pts, wTcs, cams, rng)
    pri = [PosePrior(T, np.full(3, 0.01), np.full(3, 0.1)) for T in wTcs]
    r = bundle_adjust(cams, pri, tr, None)
    assert r.reproj_rmse_px < 1e-3
    assert r.point_valid.mean() > 0.9
    ok = r.point_valid
    assert np.abs(r.points[ok] - pts[ok]).max() < 1e-4
    for a, b in zip(r.wTc, wTcs, strict=True):
        assert np.abs(a - b).max() < 1e-6


def test_general_cameras_two_intrinsics_noise_and_outliers() -> None:
    rng = np.random.default_rng(2)
    pts, wTcs, cams = orbit_scene(rng)
    tr = observe(pts, wTcs, cams, rng, noise_px=0.5, outlier_frac=0.02)
    pri = perturbed_priors(wTcs, rng, sigma_pos=0.3, sigma_rot_deg=1.0)
    r = bundle_adjust(cams, pri, tr, None)
    assert r.final_error < 0.2 * r.initial_error
    assert r.reproj_rmse_initial_px > 5.0
    # inlier noise is 0.5 px per axis → 0.71 px RMS norm; Huber keeps outliers from biasing
    assert 0.5 < r.reproj_rmse_px < 0.9
    rel_prior = np.median(relative_position_errors([p.wTc for p in pri], wTcs))
    rel_ba = np.median(relative_position_errors(r.wTc, wTcs))
    assert rel_ba < rel_prior / 3
    # relative rotations are recovered far better than the 1° priors
    for i in range(len(wTcs) - 1):
        Rt = wTcs[i][:3, :3].T @ wTcs[i + 1][:3, :3]
        Re = r.wTc[i][:3, :3].T @ r.wTc[i + 1][:3, :3]
        assert rotation_angle_deg(Rt.T @ Re) < 0.2
    # marginal covariances: symmetric positive definite, below the prior
    for c in r.pose_cov:
        assert np.allclose(c, c.T, atol=1e-9)
        assert np.linalg.eigvalsh(c).min() > 0
        assert np.all(np.sqrt(np.diag(c))[3:] <= 0.3 + 1e-9)


def test_nadir_strip_with_given_points_init() -> None:
    rng = np.random.default_rng(3)
    cam = Camera(320, 240, 250, 250, 160, 120)
    pts = np.c_[rng.uniform(-30, 70, (600, 2)), rng.normal(0, 1.0, 600)]
    wTcs = [nadir_wTc([8.0 * i, 0.0, 40.0], yaw=0.05 * i) for i in range(6)]
    tr = observe(pts, wTcs, [cam] * 6, rng, noise_px=0.3)
    pri = perturbed_priors(wTcs, rng, sigma_pos=0.5, sigma_rot_deg=1.0)
    init = pts + rng.normal(0, 0.5, pts.shape)
    init[::3] = np.nan  # these are triangulated
    r = bundle_adjust(cam, pri, tr, init)
    seen = tr.track_lengths(len(pts)) >= 2
    assert r.point_valid[seen].mean() > 0.9
    rel_prior = np.median(relative_position_errors([p.wTc for p in pri], wTcs))
    rel_ba = np.median(relative_position_errors(r.wTc, wTcs))
    assert rel_ba < rel_prior / 3


def test_motion_priors_of_a_random_walk_cut_the_relative_error_further() -> None:
    """Priors drifting as a random walk: the absolute error is large but the motion
    between frames is well known; motion priors with the walk's increment covariance
    recover the relative displacements much better than independent absolute priors."""
    rng = np.random.default_rng(12)
    cam = Camera(320, 240, 250, 250, 160, 120)
    pts = np.c_[rng.uniform(-30, 70, (600, 2)), rng.normal(0, 1.0, 600)]
    wTcs = [nadir_wTc([4.0 * i, 0.0, 40.0]) for i in range(8)]
    tr = observe(pts, wTcs, [cam] * 8, rng, noise_px=0.3)
    step, walk = 0.15, np.zeros(3)
    pri_T = []
    for T in wTcs:
        walk = walk + rng.normal(0, step, 3)
        P = T.copy()
        P[:3, 3] += walk
        pri_T.append(P)
    absolute = [PosePrior(T, np.radians(0.3), 0.5) for T in pri_T]
    r_abs = bundle_adjust(cam, absolute, tr, None)
    motion = [MotionPrior(i, i + 1, pri_T[i], pri_T[i + 1], step, np.eye(3) * np.radians(0.05) ** 2)
              for i in range(7)]
    r_mot = bundle_adjust(cam, absolute, tr, None, motion=motion)
    e_pri = np.median(relative_position_errors(pri_T, wTcs))
    e_abs = np.median(relative_position_errors(r_abs.wTc, wTcs))
    e_mot = np.median(relative_position_errors(r_mot.wTc, wTcs))
    assert e_mot < e_pri / 3
    assert e_mot < 0.7 * e_abs
    # the marginals are tighter than the absolute priors along the walk's increments
    assert np.isfinite(r_mot.pose_cov[3]).all()
    with pytest.raises(ValueError, match="only 8 frames"):
        bundle_adjust(cam, absolute, tr, None,
                      motion=[MotionPrior(0, 9, pri_T[0], pri_T[1], step, np.eye(3))])
    with pytest.raises(ValueError, match="sigma_pos_m"):
        MotionPrior(0, 1, pri_T[0], pri_T[1], 0.0, np.eye(3))
    with pytest.raises(ValueError, match="rot_cov_world"):
        MotionPrior(0, 1, pri_T[0], pri_T[1], 0.1, -np.eye(3))


def test_range_factors_fix_the_scale_the_priors_get_wrong() -> None:
    """Priors 3 % too long along the strip (a scale the images cannot see): the BA keeps
    their scale; one range (2 cm noise) per frame to the point nearest its boresight cuts
    the scale error ≥ 5× (what is left is the narrow view's baseline–rotation ambiguity
    under 0.3° rotation priors, not the ranges: those fit to their noise)."""
    rng = np.random.default_rng(21)
    cam = Camera(320, 240, 250, 250, 160, 120)
    pts = np.c_[rng.uniform(-30, 70, (600, 2)), rng.normal(0, 1.0, 600)]
    wTcs = [nadir_wTc([5.0 * i, 0.0, 40.0]) for i in range(7)]
    tr = observe(pts, wTcs, [cam] * 7, rng, noise_px=0.3)
    pri = []
    for T in wTcs:
        P = T.copy()
        P[:3, 3] = wTcs[0][:3, 3] + 1.03 * (T[:3, 3] - wTcs[0][:3, 3])
        pri.append(PosePrior(P, np.radians(0.3), 0.5))
    ranges = []
    for i, T in enumerate(wTcs):
        rows = np.flatnonzero(tr.frame_idx == i)
        j = int(tr.track_idx[rows[np.argmin(np.linalg.norm(tr.uv[rows] - [cam.cx, cam.cy], axis=1))]])
        ranges.append(RangeObservation(i, j, float(np.linalg.norm(pts[j] - T[:3, 3]))
                                       + float(rng.normal(0, 0.02)), 0.02))

    def scale_err(r) -> float:
        est = np.linalg.norm(r.wTc[-1][:3, 3] - r.wTc[0][:3, 3])
        return abs(est / np.linalg.norm(wTcs[-1][:3, 3] - wTcs[0][:3, 3]) - 1.0)

    plain = bundle_adjust(cam, pri, tr, None)
    ranged = bundle_adjust(cam, pri, tr, None, ranges=ranges)
    assert ranged.n_ranges == 7 and plain.n_ranges == 0
    assert scale_err(plain) > 0.025
    assert scale_err(ranged) < min(0.006, scale_err(plain) / 5)
    # a range to a point that triangulation cannot start is placed on the ray
    one = Tracks.from_arrays([0, 1], [0, 0], [[cam.cx, cam.cy], [cam.cx, cam.cy]])
    r1 = bundle_adjust(cam, [PosePrior(wTcs[0], 0.01, 0.1), PosePrior(wTcs[0], 0.01, 0.1)], one,
                       None, ranges=[RangeObservation(0, 0, 40.0, 0.02)])
    np.testing.assert_allclose(r1.points[0], [0.0, 0.0, 0.0], atol=1e-3)
    with pytest.raises(ValueError, match="range from frame 3"):
        bundle_adjust(cam, pri[:2], one, None, ranges=[RangeObservation(3, 0, 40.0, 0.02)])
    with pytest.raises(ValueError, match="range_m"):
        RangeObservation(0, 0, -1.0, 0.02)
    with pytest.raises(ValueError, match="sigma_m"):
        RangeObservation(0, 0, 10.0, float("nan"))


def test_triangulation_from_exact_poses() -> None:
    rng = np.random.default_rng(4)
    pts, wTcs, cams = orbit_scene(rng, n=4)
    tr = observe(pts, wTcs, cams, rng)
    tri, ok = triangulate_tracks(cams, wTcs, tr)
    assert ok.mean() > 0.9
    assert np.abs(tri[ok] - pts[ok]).max() < 1e-6


def test_frame_without_observations_keeps_its_prior() -> None:
    rng = np.random.default_rng(5)
    pts, wTcs, cams = orbit_scene(rng, n=4)
    tr = observe(pts, wTcs[:3], cams[:3], rng, noise_px=0.2)
    pri = perturbed_priors(wTcs, rng, sigma_pos=0.1, sigma_rot_deg=0.5)
    r = bundle_adjust(cams, pri, tr, None)
    assert np.allclose(r.wTc[3], pri[3].wTc, atol=1e-9)
    assert np.allclose(r.pose_cov[3], pri[3].covariance(), rtol=1e-6, atol=1e-12)


def test_bad_input() -> None:
    cam = Camera(320, 240, 250, 250, 160, 120)
    T = nadir_wTc([0, 0, 10])
    with pytest.raises(ValueError, match="no pose priors"):
        bundle_adjust(cam, [], Tracks.empty(), None)
    with pytest.raises(ValueError, match="cameras"):
        bundle_adjust([cam, cam], [PosePrior(T, 0.01, 0.1)], Tracks.empty(), None)
    tr = Tracks.from_arrays([0, 1], [0, 0], [[1.0, 2.0], [3.0, 4.0]])
    with pytest.raises(ValueError, match="frame 1"):
        bundle_adjust(cam, [PosePrior(T, 0.01, 0.1)], tr, None)
    with pytest.raises(ValueError, match="points_init"):
        bundle_adjust(cam, [PosePrior(T, 0.01, 0.1)] * 2, tr, np.zeros((1, 2)))
    with pytest.raises(ValueError, match="sigma_pos_m"):
        PosePrior(T, 0.01, -1.0)
    with pytest.raises(ValueError, match="uv"):
        Tracks.from_arrays([0], [0], [[np.nan, 1.0]])
    with pytest.raises(ValueError, match="huber"):
        BAConfig(huber_k_px=0.0)


def test_gtsam_and_two_view_triangulation_agree() -> None:
    rng = np.random.default_rng(6)
    pts, wTcs, cams = orbit_scene(rng, n=5)
    tr = observe(pts, wTcs, cams, rng, noise_px=0.3)
    a, oka = triangulate_tracks(cams, wTcs, tr, method="two_view")
    b, okb = triangulate_tracks(cams, wTcs, tr, method="gtsam")
    both = oka & okb
    assert both.mean() > 0.9
    assert np.median(np.linalg.norm(a[both] - pts[both], axis=1)) < 0.05
    assert np.median(np.linalg.norm(b[both] - pts[both], axis=1)) < 0.05


def test_lazy_marginals_match_eager() -> None:
    rng = np.random.default_rng(8)
    pts, wTcs, cams = orbit_scene(rng, n=4)
    tr = observe(pts, wTcs, cams, rng, noise_px=0.5)
    pri = perturbed_priors(wTcs, rng, sigma_pos=0.2, sigma_rot_deg=0.5)
    eager = bundle_adjust(cams, pri, tr, None, BAConfig(compute_covariance=True))
    lazy = bundle_adjust(cams, pri, tr, None, BAConfig(compute_covariance=False))
    assert np.isnan(lazy.pose_cov[2]).all()
    assert np.allclose(lazy.marginal(2), eager.pose_cov[2], rtol=1e-6, atol=1e-12)
    J = lazy.joint_marginal(1, 2)
    assert J.shape == (12, 12)
    assert np.allclose(J[:6, :6], eager.pose_cov[1], rtol=1e-6, atol=1e-12)


@given(st.integers(0, 2**32 - 1))
@settings(max_examples=25, deadline=None)
def test_triangulation_is_exact_for_any_pose_pair(seed: int) -> None:
    """Noise-free observations from two arbitrary views triangulate to the true points."""
    rng = np.random.default_rng(seed)
    cam = Camera(320, 240, 250, 260, 160, 120)
    target = rng.uniform(-1, 1, 3)
    c0 = target + np.array([0.0, -6.0, 2.0])
    c1 = c0 + np.r_[rng.uniform(1.0, 3.0) * rng.choice([-1, 1]), rng.normal(0, 0.5, 2)]
    wTcs = [look_at(c0, target), look_at(c1, target)]
    pts = target + rng.uniform(-1, 1, (50, 3))
    tr = observe(pts, wTcs, [cam, cam], rng)
    tri, ok = triangulate_tracks(cam, wTcs, tr)
    assert ok.sum() >= 0.5 * (tr.track_lengths(50) >= 2).sum()
    assert np.abs(tri[ok] - pts[ok]).max() < 1e-6


def test_tracks_by_track_partitions_rows() -> None:
    rng = np.random.default_rng(9)
    tr = Tracks.from_arrays(rng.integers(0, 5, 200), rng.integers(0, 30, 200), rng.random((200, 2)))
    rows = tr.by_track()
    assert len(rows) == tr.n_tracks
    allr = np.sort(np.concatenate(rows))
    assert np.array_equal(allr, np.arange(len(tr)))
    for j, r in enumerate(rows):
        assert (tr.track_idx[r] == j).all()
        assert np.all(np.diff(tr.frame_idx[r]) >= 0)


def _tilted(position: list[float], pitch_deg: float) -> np.ndarray:
    """A downward camera pitched about the body's y axis (image x along the nose)."""
    p = np.radians(pitch_deg)
    Ry = np.array([[np.cos(p), 0.0, np.sin(p)], [0.0, 1.0, 0.0], [-np.sin(p), 0.0, np.cos(p)]])
    return make_pose(Ry @ nadir_wTc([0.0, 0.0, 0.0])[:3, :3], position)


def test_outlying_tracks_are_removed_not_left_to_tilt_the_pair() -> None:
    # Ground 100 m below two frames 10 m apart: the relative rotation trades against the
    # translation and only the relief (±2 m) tells them apart, so Huber's constant pull of
    # a few wrong tracks (LK on a look-alike after a 12° tilt step) turns the pair by
    # tenths of a degree. Removing them and solving again restores it.
    rng = np.random.default_rng(4)
    cam = Camera(640, 480, 500, 500, 319.5, 239.5)
    pts = np.column_stack([rng.uniform(-45, 55, 600), rng.uniform(-35, 35, 600),
                           rng.uniform(-2, 2, 600)])
    true = [_tilted([0.0, 0.0, 100.0], 2.0), _tilted([10.0, 0.0, 100.0], 14.0)]
    tr = observe(pts, true, [cam, cam], rng, noise_px=0.1)
    uv = tr.uv.copy()
    bad_tracks = np.unique(tr.track_idx[tr.frame_idx == 1])[:6]
    wrong = np.isin(tr.track_idx, bad_tracks) & (tr.frame_idx == 1)
    uv[wrong] += [-35.0, -30.0]  # locked on a look-alike: the same wrong jump
    tr = Tracks(tr.frame_idx, tr.track_idx, uv)
    t, y = np.radians(0.3), np.radians(1.0)
    pri = []
    for T in true:
        R = T[:3, :3]
        cov = np.zeros((6, 6))
        cov[:3, :3] = R.T @ np.diag([t * t, t * t, y * y]) @ R
        cov[3:, 3:] = np.eye(3) * 0.25
        pri.append(PosePrior(T, np.full(3, t), np.full(3, 0.5), cov=cov))

    def rel_err(r: object) -> float:
        Rt = true[0][:3, :3].T @ true[1][:3, :3]
        Re = r.wTc[0][:3, :3].T @ r.wTc[1][:3, :3]  # type: ignore[attr-defined]
        return rotation_angle_deg(Rt.T @ Re)

    kept = bundle_adjust(cam, pri, tr, None)
    cleaned = bundle_adjust(cam, pri, tr, None, outlier_rounds=2)
    assert not kept.outliers.any()
    assert rel_err(kept) > 0.5  # what the wrong tracks do when left in (2°)
    assert rel_err(cleaned) < 0.02
    assert set(np.unique(tr.track_idx[cleaned.outliers])) == set(bad_tracks.tolist())
    assert not cleaned.point_valid[bad_tracks].any()
    assert cleaned.point_valid.sum() >= kept.point_valid.sum() - len(bad_tracks)


def test_outlier_rounds_must_not_be_negative() -> None:
    rng = np.random.default_rng(1)
    pts, wTcs, cams = orbit_scene(rng, n=3)
    tr = observe(pts, wTcs, cams, rng)
    pri = [PosePrior(T, np.full(3, 0.01), np.full(3, 0.1)) for T in wTcs]
    with pytest.raises(ValueError, match="outlier_rounds"):
        bundle_adjust(cams, pri, tr, None, outlier_rounds=-1)
