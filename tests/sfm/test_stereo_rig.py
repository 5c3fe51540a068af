"""Stereo rig node: eq. 5.4 and depth within the eq. 5.3 σ_z on a rendered rig pair."""

from __future__ import annotations

import numpy as np
import pytest

from lorna_geo.core.camera import Camera, StereoRig
from lorna_geo.core.poses import make_pose, nadir_wTc, so3_exp
from lorna_geo.sfm.config import DenseConfig, StereoRigConfig
from lorna_geo.sfm.dense import depth_errors
from lorna_geo.sfm.stereo_rig import StereoRigNode, max_useful_altitude_m
from tests.sfm.synth import plane_texture, render_plane

RIG = Camera(320, 240, 256.0, 256.0, 159.5, 119.5, stereo=StereoRig(0.10))


def test_eq_5_4_thesis_rig() -> None:
    # b = 0.10 m, f = 256 px, Δd = 0.25 px, Δz_max = 0.1 m → z_max = sqrt(10.24) = 3.2 m
    assert max_useful_altitude_m(0.10, 256.0, 0.1, 0.25) == pytest.approx(3.2)
    node = StereoRigNode(RIG, rig=StereoRigConfig(max_depth_error_m=0.1))
    assert node.max_useful_altitude_m() == pytest.approx(3.2)
    # at z_max, eq. 5.3 gives exactly Δz_max
    z = node.max_useful_altitude_m()
    assert z * z / (256.0 * 0.10) * 0.25 == pytest.approx(0.1)


def test_rig_over_tilted_ground_within_sigma() -> None:
    tex = plane_texture(np.random.default_rng(3), 800)
    # a view tilted 8° so that depth (and disparity) varies across the image
    wTl = make_pose(nadir_wTc([0.0, 0.0, 3.0])[:3, :3] @ so3_exp([0.14, 0.05, 0.0]), [0, 0, 3.0])
    wTr = wTl @ make_pose(np.eye(3), [0.10, 0.0, 0.0])
    left, depth = render_plane(tex, 0.01, RIG, wTl)
    right, _ = render_plane(tex, 0.01, RIG, wTr)
    node = StereoRigNode(RIG, DenseConfig(num_disparities=32))
    cloud = node.process(left, right, wTl, timestamp=1.0)
    assert node.last.n_points == len(cloud) > 0.5 * RIG.width * RIG.height
    assert node.last_result is not None and node.last_result.ref == 0
    err, sig = depth_errors(node.last_result, RIG, depth)
    assert np.mean(np.abs(err) <= sig) >= 0.9
    assert cloud.timestamp == 1.0 and cloud.baseline_m == pytest.approx(0.10)


def test_rig_beyond_zmax_gives_empty_cloud_with_reason() -> None:
    tex = plane_texture(np.random.default_rng(4), 800)
    wTl = nadir_wTc([0.0, 0.0, 7.0])
    left, _ = render_plane(tex, 0.02, RIG, wTl)
    right, _ = render_plane(tex, 0.02, RIG, wTl @ make_pose(np.eye(3), [0.10, 0.0, 0.0]))
    node = StereoRigNode(RIG, rig=StereoRigConfig(max_depth_error_m=0.1))
    cloud = node.process(left, right, wTl)
    assert len(cloud) == 0
    assert "z_max" in node.last.reason


def test_rig_needs_a_stereo_camera() -> None:
    with pytest.raises(ValueError, match="stereo"):
        StereoRigNode(Camera(320, 240, 256.0, 256.0, 159.5, 119.5))


def test_refined_rig_is_more_accurate_than_sgbm_over_tilted_ground() -> None:
    """The variational refinement (refine=True) removes SGBM's pixel locking: on a tilted
    plane (disparity sweeping through sub-pixel values) the median |depth error| falls by
    at least a third, and the refined depths stay within eq. 5.3's σ_z."""
    tex = plane_texture(np.random.default_rng(5), 800)
    wTl = make_pose(nadir_wTc([0.0, 0.0, 2.5])[:3, :3] @ so3_exp([0.14, 0.05, 0.0]), [0, 0, 2.5])
    wTr = wTl @ make_pose(np.eye(3), [0.10, 0.0, 0.0])
    left, depth = render_plane(tex, 0.01, RIG, wTl)
    right, _ = render_plane(tex, 0.01, RIG, wTr)
    med = {}
    for refine in (False, True):
        node = StereoRigNode(RIG, DenseConfig(num_disparities=32), refine=refine)
        cloud = node.process(left, right, wTl, timestamp=2.0)
        assert node.last.n_points == len(cloud) > 0.5 * RIG.width * RIG.height
        assert node.last_result is not None
        err, sig = depth_errors(node.last_result, RIG, depth)
        assert np.mean(np.abs(err) <= sig) >= 0.9
        med[refine] = float(np.median(np.abs(err)))
        assert cloud.timestamp == 2.0
    assert med[True] < 0.67 * med[False]


def test_refined_rig_rejects_what_it_cannot_refine() -> None:
    cam = Camera(320, 240, 256.0, 256.0, 159.5, 119.5, dist=(0.1, 0.0, 0.0, 0.0),
                 stereo=StereoRig(0.10))
    with pytest.raises(ValueError, match="undistorted"):
        StereoRigNode(cam, refine=True)
    with pytest.raises(ValueError, match="full-size"):
        StereoRigNode(RIG, DenseConfig(downscale=0.5), refine=True)
