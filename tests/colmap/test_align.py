"""Robust Sim(3) alignment on camera centres."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lorna_geo.colmap.align import align_sim3
from lorna_geo.colmap.model import SfmRun
from lorna_geo.core.camera import Camera
from lorna_geo.core.poses import make_pose, rotation_angle_deg, so3_exp

CAM = Camera(64, 48, 50.0, 50.0, 31.5, 23.5)


def _scene(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    return {f"{k}.png": make_pose(so3_exp(rng.normal(size=3)), rng.normal(size=3) * 10)
            for k in range(n)}


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.05, 20.0))
def test_recovers_random_similarity(seed: int, scale: float) -> None:
    rng = np.random.default_rng(seed)
    ref = _scene(rng, 8)
    R = so3_exp(rng.normal(size=3))
    t = rng.normal(size=3) * 100
    # src = the inverse similarity of ref, so align(src → ref) must find (1/scale·…)
    run = SfmRun("x", CAM, list(ref), ref).transformed(scale, R, t)
    s = align_sim3(run.wTc, ref)
    assert s is not None
    back = s.apply(run)
    for n in ref:
        np.testing.assert_allclose(back.wTc[n][:3, 3], ref[n][:3, 3], atol=1e-6 * max(1, scale))
        assert rotation_angle_deg(back.wTc[n][:3, :3].T @ ref[n][:3, :3]) < 1e-5
    assert s.s == pytest.approx(1 / scale, rel=1e-6)


def test_robust_to_outlier_cameras(rng: np.random.Generator) -> None:
    ref = _scene(rng, 12)
    src = {n: T.copy() for n, T in ref.items()}
    for n in list(src)[:3]:
        src[n][:3, 3] += rng.normal(size=3) * 30  # three badly wrong cameras
    s = align_sim3(src, ref, max_error_ratio=0.05)
    assert s is not None and s.n_inliers >= 9
    assert s.s == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(s.t, 0.0, atol=1e-5)


def test_too_few_common_cameras(rng: np.random.Generator) -> None:
    ref = _scene(rng, 3)
    assert align_sim3({"zzz": np.eye(4)}, ref) is None
    two = {n: ref[n] for n in list(ref)[:2]}
    s = align_sim3(two, ref)  # 2 cameras: a pose hypothesis still aligns them
    assert s is not None and s.s == pytest.approx(1.0)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.05, 20.0))
def test_the_pose_fit_recovers_a_random_similarity(seed: int, scale: float) -> None:
    from lorna_geo.colmap.align import align_sim3_poses

    rng = np.random.default_rng(seed)
    ref = _scene(rng, 6)
    run = SfmRun("x", CAM, list(ref), ref).transformed(scale, so3_exp(rng.normal(size=3)),
                                                        rng.normal(size=3) * 100)
    s = align_sim3_poses(run.wTc, ref)
    assert s is not None and s.s == pytest.approx(1 / scale, rel=1e-6)
    back = s.apply(run)
    for n in ref:
        np.testing.assert_allclose(back.wTc[n][:3, 3], ref[n][:3, 3], atol=1e-6 * max(1, scale))
        assert rotation_angle_deg(back.wTc[n][:3, :3].T @ ref[n][:3, :3]) < 1e-5
    assert align_sim3_poses({"zzz": np.eye(4)}, ref) is None


def test_collinear_centres_leave_the_centre_fit_loose_not_the_pose_fit(
        rng: np.random.Generator) -> None:
    """Cameras along one line, 0.3 m of noise on the centres, orientations exact: the
    centre fit turns about the line by what the noise allows; the pose fit takes the
    rotation from the orientations (GTSfM's align_poses_sim3)."""
    from lorna_geo.colmap.align import align_sim3_poses

    ref = {f"{k}.png": make_pose(so3_exp(rng.normal(size=3) * 0.2),
                                 [2.0 * k, 0.0, 30.0]) for k in range(10)}
    src = {n: T.copy() for n, T in ref.items()}
    for T in src.values():
        T[:3, 3] += rng.normal(size=3) * 0.3
    rot = [rotation_angle_deg(s.apply(SfmRun("x", CAM, list(src), src)).wTc[n][:3, :3].T
                              @ ref[n][:3, :3])
           for s in (align_sim3(src, ref), align_sim3_poses(src, ref)) for n in ref]
    centre, pose = np.median(rot[:10]), np.median(rot[10:])
    assert pose < 1e-6 < 0.5 < centre, (centre, pose)
