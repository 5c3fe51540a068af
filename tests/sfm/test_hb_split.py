"""The keyframe SfM split into records, priors and the global pass: the old names still
come from ``lorna_geo.sfm.pipeline``, the new modules stay inside sfm's layer, and the
prior model they carry gives the covariances its docstring promises."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from lorna_geo.core.poses import nadir_wTc
from lorna_geo.sfm import global_pass, pipeline, priors, records
from lorna_geo.sfm.config import KeyframeConfig
from lorna_geo.sfm.priors import WindowPriors, range_observations
from lorna_geo.sfm.records import Keyframe
from tests.test_import_layout import import_graph

SPLIT = ("lorna_geo.sfm.records", "lorna_geo.sfm.priors", "lorna_geo.sfm.global_pass",
         "lorna_geo.sfm.pipeline")


def test_pipeline_still_exports_every_public_name_it_had() -> None:
    for name in ("FrameResult", "GlobalResult", "KeyframeSfM", "PairPlan", "SfmStats"):
        assert hasattr(pipeline, name) and name in pipeline.__all__
    assert pipeline.FrameResult is records.FrameResult
    assert pipeline.GlobalResult is records.GlobalResult
    assert pipeline.PairPlan is records.PairPlan
    assert pipeline.Keyframe is records.Keyframe
    assert pipeline.KeyframeSfM.finalize.__module__ == "lorna_geo.sfm.pipeline"
    assert global_pass.global_pass.__module__ == "lorna_geo.sfm.global_pass"


def test_the_split_modules_import_only_core_and_sfm() -> None:
    graph = import_graph()
    for mod in SPLIT:
        outside = {d for d in graph[mod]
                   if not d.startswith(("lorna_geo.core", "lorna_geo.sfm"))}
        assert not outside, (mod, outside)
        # and nothing of the SfM's own layer imports the pipeline back
    for mod in SPLIT[:-1]:
        assert "lorna_geo.sfm.pipeline" not in graph[mod], mod


def _drift(**kw: float) -> KeyframeConfig:
    return dataclasses.replace(KeyframeConfig(), prior_model="drift", prior_sigma_pos_m=0.2,
                               prior_sigma_tilt_deg=0.3, prior_sigma_yaw_deg=1.0,
                               drift_sigma_pos_m=0.05, drift_sigma_tilt_deg=0.1,
                               drift_sigma_yaw_deg=0.2, **kw)


def test_drift_priors_grow_with_the_walk_and_free_the_later_frames() -> None:
    kc = _drift()
    wp = WindowPriors(kc)
    T = np.eye(4)  # camera axes = world axes: the body covariance is the world one
    k = 9
    first = wp.prior(T, k, first=True)
    assert np.allclose(np.diag(first.cov[3:, 3:]), 0.2**2 + k * 0.05**2)
    t0, y0 = np.radians(0.3), np.radians(1.0)
    ts, ys = np.radians(0.1), np.radians(0.2)
    assert np.allclose(np.diag(first.cov[:3, :3]),
                       [t0**2 + k * ts**2, t0**2 + k * ts**2, y0**2 + k * ys**2])
    later = wp.prior(T, k, first=False)
    # position and heading free (only the motion priors tie them); the tilt stays
    assert np.allclose(np.diag(later.cov[3:, 3:]), priors._FREE_POS_VAR)
    assert later.cov[2, 2] == pytest.approx(priors._FREE_ROT_VAR)
    assert np.allclose(np.diag(later.cov[:2, :2]), t0**2)
    # a nadir camera: the world's yaw is about the camera's z axis (flipped), tilt stays tilt
    N = nadir_wTc([0.0, 0.0, 30.0])
    nad = wp.prior(N, k, first=True)
    assert np.allclose(np.diag(nad.cov[:3, :3]), np.diag(first.cov[:3, :3]))
    # absolute model: the configured sigmas for every frame, no motion priors
    wa = WindowPriors(dataclasses.replace(kc, prior_model="absolute"))
    a = wa.prior(T, k, first=False)
    assert np.allclose(np.diag(a.cov[3:, 3:]), 0.2**2)
    assert wa.motion([(0, T), (1, T)]) is None


def test_motion_priors_scale_with_the_frame_gap() -> None:
    wp = WindowPriors(_drift())
    T = [nadir_wTc([x, 0.0, 30.0]) for x in (0.0, 1.0, 2.5)]
    m = wp.motion([(3, T[0]), (4, T[1]), (8, T[2])])
    assert [(p.i, p.j) for p in m] == [(0, 1), (1, 2)]
    assert m[0].sigma_pos_m == pytest.approx(0.05)
    assert m[1].sigma_pos_m == pytest.approx(0.05 * 2.0)  # four steps: ×√4
    assert np.allclose(m[1].rot_cov_world, 4 * m[0].rot_cov_world)


def _kf(index: int, ids: list[int], laser: tuple[int, float, float] | None = None) -> Keyframe:
    T = nadir_wTc([float(index), 0.0, 30.0])
    return Keyframe(index, float(index), np.zeros((4, 4), np.uint8), T, T,
                    np.array(ids, np.int64), np.zeros((len(ids), 2), np.float32), laser=laser)


def test_the_next_keyframe_inherits_the_refined_pose_only_from_a_full_buffer() -> None:
    wp = WindowPriors(_drift())
    C = np.diag([1e-4, 2e-4, 3e-4, 0.01, 0.02, 0.03])
    T1 = nadir_wTc([1.02, 0.01, 30.1])
    ba = SimpleNamespace(marginal=lambda i: C if i == 1 else None, wTc=[np.eye(4), T1])
    kfs = [_kf(0, [1]), _kf(1, [1])]
    wp.anchor_next(ba, kfs, buffer_full=False)
    assert kfs[1].anchor is None
    wp.anchor_next(ba, kfs, buffer_full=True)
    a = kfs[1].anchor
    assert a is not None and np.array_equal(a.wTc, T1) and np.array_equal(a.cov, C)
    assert np.allclose(a.sigma_pos_m, np.sqrt([0.01, 0.02, 0.03]))
    # the anchor replaces the input prior as the window's oldest, and only there
    assert wp.window_prior(kfs[1], first=True) is a
    assert wp.window_prior(kfs[1], first=False) is not a
    # a marginal that is not positive definite leaves no anchor
    kfs2 = [_kf(0, [1]), _kf(1, [1])]
    bad = SimpleNamespace(marginal=lambda i: -C, wTc=[np.eye(4), T1])
    wp.anchor_next(bad, kfs2, buffer_full=True)
    assert kfs2[1].anchor is None


def test_range_observations_follow_the_graphs_track_order() -> None:
    kfs = [_kf(0, [5, 7], laser=(7, 30.2, 0.05)), _kf(1, [5]), _kf(2, [9], laser=(9, 29.8, 0.04)),
           _kf(3, [11], laser=(11, 30.0, 0.05))]
    kept = np.array([5, 7, 9], np.int64)  # 11 did not make it into the graph
    obs = range_observations(kfs, kept)
    assert [(o.i, o.j, o.range_m, o.sigma_m) for o in obs] == [(0, 1, 30.2, 0.05),
                                                               (2, 2, 29.8, 0.04)]
    assert range_observations(kfs, np.zeros(0, np.int64)) == []
