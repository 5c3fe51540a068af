"""Trajectories and the pose-prior drift model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lorna_geo.core.poses import R_NADIR, is_rotation, rot_z
from lorna_geo.sim.trajectory import cruise, descent, drift_priors, hover, lawnmower


def test_cruise_constant_speed_and_heading():
    tr = cruise((0, 0), 90.0, 30.0, 4.0, 5, 2.0)
    ts = [t for t, _ in tr]
    P = np.array([T[:3, 3] for _, T in tr])
    assert ts == pytest.approx([0, 0.5, 1, 1.5, 2])
    assert np.allclose(np.diff(P, axis=0), [0, 2.0, 0], atol=1e-12)
    assert np.allclose(P[:, 2], 30.0)
    # Camera looks down; yaw = heading (image x towards north here).
    R = tr[0][1][:3, :3]
    assert np.allclose(R @ [0, 0, 1], [0, 0, -1]) and np.allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_lawnmower_covers_lanes_at_constant_speed():
    tr = lawnmower((0, 0), 40.0, 20.0, 10.0, 50.0, 5.0, 1.0)
    P = np.array([T[:3, 3] for _, T in tr])
    on_lane = np.isin(np.round(P[:, 1], 6), [-10.0, 0.0, 10.0])
    assert on_lane.mean() > 0.8 and set(np.round(P[on_lane, 1], 6)) == {-10.0, 0.0, 10.0}
    steps = np.linalg.norm(np.diff(P, axis=0), axis=1)
    assert np.all(steps <= 5.0 + 1e-9) and np.median(steps) == pytest.approx(5.0)
    assert P[:, 0].min() == pytest.approx(-20) and P[:, 0].max() == pytest.approx(20)
    assert len(lawnmower((0, 0), 40.0, 20.0, 10.0, 50.0, 5.0, 1.0, n_frames=4)) == 4
    with pytest.raises(ValueError, match="spacing"):
        lawnmower((0, 0), 40.0, 20.0, 0.0, 50.0, 5.0, 1.0)


def test_descent_and_hover():
    d = descent((1, 2), 40.0, 5.0, 8, 4.0)
    z = [T[2, 3] for _, T in d]
    assert z[0] == 40.0 and z[-1] == 5.0 and np.all(np.diff(z) < 0)
    assert all(np.allclose(T[:2, 3], [1, 2]) for _, T in d)
    h = hover((0, 0, 10), 20, 5.0, jitter_m=0.05, rng=np.random.default_rng(0))
    P = np.array([T[:3, 3] for _, T in h])
    assert np.std(P - [0, 0, 10]) == pytest.approx(0.05, rel=0.4)
    with pytest.raises(ValueError, match="n_frames"):
        hover((0, 0, 10), 0, 5.0)


def test_drift_priors_random_walk():
    true = [T for _, T in cruise((0, 0), 0.0, 30.0, 2.0, 50, 1.0)]
    rng = np.random.default_rng(3)
    runs = [drift_priors(true, rng, 0.1, 0.5) for _ in range(200)]
    assert all(np.allclose(r[0], true[0]) for r in runs[:5])  # no initial error by default
    err_last = np.array([r[-1][:3, 3] - true[-1][:3, 3] for r in runs])
    # Position error after 49 steps has σ = 0.1·√49 per axis.
    assert np.std(err_last, axis=0) == pytest.approx([0.7] * 3, rel=0.2)
    yaw_err = []
    for r in runs:
        R = r[-1][:3, :3] @ true[-1][:3, :3].T  # a pure rotation about z
        assert is_rotation(r[-1][:3, :3])
        assert np.allclose(R[2], [0, 0, 1], atol=1e-9)
        yaw_err.append(math.degrees(math.atan2(R[1, 0], R[0, 0])))
    assert np.std(yaw_err) == pytest.approx(0.5 * 7, rel=0.2)
    # Still nadir: roll and pitch stay true.
    assert np.allclose(runs[0][-1][:3, :3] @ [0, 0, 1], [0, 0, -1])
    assert np.allclose(rot_z(0) @ R_NADIR, true[0][:3, :3])
