"""Keyframe SfM with a body-fixed camera whose attitude changes between frames.

A multicopter's camera pitches as it accelerates and turns with the vehicle. Lucas–Kanade
models each window as a pure shift, so across a turn it loses features or locks onto
look-alikes; a few such tracks tilt the bundle adjustment's relative pose (the near-planar
ground holds it loosely) and bias the dense depth by metres. Tracking on the previous
image turned by the priors' rotation, and removing tracks the solve cannot fit, keep the
depth as unbiased as with a constant attitude.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from lorna_geo.core.camera import Camera
from lorna_geo.pipeline.runner import attitude_wTc
from lorna_geo.sfm import features
from lorna_geo.sfm.config import FeatureConfig
from lorna_geo.sfm.dense import depth_errors
from lorna_geo.sfm.pipeline import KeyframeSfM
from lorna_geo.sim.render import Renderer, default_camera
from lorna_geo.sim.scenarios import build_terrain, load_scenario, make_renderer
from tests.sfm.synth import plane_texture, render_plane


def body_camera(position: tuple[float, float, float], pitch_deg: float, yaw_deg: float
                ) -> np.ndarray:
    """wTc of the body-fixed downward camera (image x along the nose) of a body pitched
    and yawed by the given angles (FLU, as the autopilot reports them)."""
    return attitude_wTc(position, 0.0, math.radians(pitch_deg), math.radians(yaw_deg))


def test_tracking_across_a_turn() -> None:
    # a textured plane 30 m below, the camera moving 3 m and turning 20° in yaw: the
    # rotation homography of the (exact) relative rotation makes the windows alike again
    rng = np.random.default_rng(3)
    tex = plane_texture(rng, 1500)
    cam = Camera(640, 480, 500.0, 500.0, 319.5, 239.5)
    A = body_camera((0.0, 0.0, 30.0), 12.0, 0.0)
    B = body_camera((3.0, 0.0, 30.0), 12.0, 20.0)
    img_a, depth_a = render_plane(tex, 0.1, cam, A)
    img_b, _ = render_plane(tex, 0.1, cam, B)
    cfg = FeatureConfig()
    pts = features.detect(img_a, cfg)
    # truth: each corner's ground point seen from B
    d = depth_a[np.rint(pts[:, 1]).astype(int), np.rint(pts[:, 0]).astype(int)]
    p_w = cam.backproject(pts, d) @ A[:3, :3].T + A[:3, 3]
    p_b = (p_w - B[:3, 3]) @ B[:3, :3]
    truth = cam.project(p_b)
    H = features.rotation_homography(cam.K, cam.K, B[:3, :3].T @ A[:3, :3])
    uv_h, ok_h = features.track(img_a, img_b, pts, cfg, homography=H)
    uv_0, ok_0 = features.track(img_a, img_b, pts, cfg)
    inside = (truth[:, 0] > 10) & (truth[:, 0] < cam.width - 10) & (truth[:, 1] > 10) \
        & (truth[:, 1] < cam.height - 10)
    err_h = np.linalg.norm(uv_h - truth, axis=1)[ok_h & inside]
    assert ok_h[inside].mean() > 0.8
    assert np.median(err_h) < 0.1
    assert np.percentile(err_h, 99) < 1.0
    # without it, LK keeps far fewer of them, or places them worse
    err_0 = np.linalg.norm(uv_0 - truth, axis=1)[ok_0 & inside]
    assert ok_0[inside].mean() < 0.5 * ok_h[inside].mean() or np.median(err_0) > 3 * np.median(err_h)


def test_rotation_homography_bad_input() -> None:
    cfg = FeatureConfig()
    img = np.zeros((48, 64), np.uint8)
    with pytest.raises(ValueError, match="homography"):
        features.track(img, img, np.array([[10.0, 10.0]]), cfg, homography=np.eye(2))
    with pytest.raises(ValueError, match="homography"):
        features.track(img, img, np.array([[10.0, 10.0]]), cfg,
                       homography=np.full((3, 3), np.nan))


CAM = default_camera().scaled(0.5)  # 320×240, f = 250 px
ALT = 30.0


@pytest.fixture(scope="module")
def renderer() -> Renderer:
    scn = load_scenario("jezero")
    return make_renderer(scn, build_terrain(scn, seed=0, size_m=60.0))


def _fly(renderer: Renderer, attitudes: list[tuple[float, float]]) -> tuple[float, float, int]:
    """Frames 3.3 m apart at ALT over the terrain with exact priors; (median, 68 % of the
    absolute deviation from it, pairs) of the dense depth error against the rendered
    truth of each pair's reference view, pooled over the pairs."""
    rng = np.random.default_rng(5)
    z = float(np.nanmedian(renderer.dem.height)) + ALT
    sfm = KeyframeSfM(CAM)
    renders, errs = [], []
    n = len(attitudes)
    for k, (pitch, yaw) in enumerate(attitudes):
        T = body_camera(((k - (n - 1) / 2) * 0.11 * ALT, 0.0, z), pitch, yaw)
        rd = renderer.render(CAM, T, rng)
        renders.append(rd)
        res = sfm.add_frame(rd.image, T, float(k))
        if res.dense is not None:
            ref = res.index if res.dense.ref == 0 else res.pair_index
            assert ref is not None
            e, _ = depth_errors(res.dense, CAM, renders[ref].depth)
            errs.append(e)
    assert errs, "no dense pair"
    e = np.concatenate(errs)
    m = float(np.median(e))
    return m, float(np.percentile(np.abs(e - m), 68)), len(errs)


def test_depth_unbiased_when_the_camera_turns_between_frames(renderer: Renderer) -> None:
    # yaw alternating 0°/20° at a 12° cruise pitch (before: median +0.33 m at full size,
    # −0.28 m here, single pairs −0.86 m; 68 % spread 0.47 m)
    m, s68, n_pairs = _fly(renderer, [(12.0, 20.0 if k % 2 else 0.0) for k in range(6)])
    assert n_pairs >= 4
    assert abs(m) < 0.1
    assert s68 < 0.25
