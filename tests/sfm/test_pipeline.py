"""Keyframe SfM on rendered flights (lorna_geo.sim), with drifting pose priors."""

from __future__ import annotations

import numpy as np
import pytest

from lorna_geo.core.poses import nadir_wTc
from lorna_geo.sfm.dense import depth_errors, true_depth_at
from lorna_geo.sfm.pipeline import KeyframeSfM
from lorna_geo.sim.render import Renderer, default_camera
from lorna_geo.sim.scenarios import build_terrain, load_scenario, make_renderer
from lorna_geo.sim.trajectory import cruise, drift_priors

CAM = default_camera().scaled(0.5)  # 320×240, f = 250 px: fast and still textured
ALT = 20.0
N = 16


@pytest.fixture(scope="module")
def renderer() -> Renderer:
    scn = load_scenario("jezero")
    return make_renderer(scn, build_terrain(scn, seed=3, size_m=70.0))


@pytest.fixture(scope="module")
def flight(renderer: Renderer) -> dict:
    rng = np.random.default_rng(11)
    z0 = float(np.nanmedian(renderer.dem.height))
    traj = cruise((-12.0, 0.0), 0.0, z0 + ALT, 3.0, N, 2.0)
    true = [T for _, T in traj]
    priors = drift_priors(true, rng, 0.5 / np.sqrt(N - 1), 1.0 / np.sqrt(N - 1))
    renders = [renderer.render(CAM, T, rng) for T in true]
    return {"t": [t for t, _ in traj], "true": true, "priors": priors, "renders": renders}


def _disp_err(A: np.ndarray, B: np.ndarray, TA: np.ndarray, TB: np.ndarray) -> float:
    return float(np.linalg.norm((B[:3, 3] - A[:3, 3]) - (TB[:3, 3] - TA[:3, 3])))


def test_flight_ba_and_dense_accuracy(flight: dict, renderer: Renderer) -> None:
    sfm = KeyframeSfM(CAM, dense_online=False)
    results = [sfm.add_frame(r.image, P, t) for r, P, t in
               zip(flight["renders"], flight["priors"], flight["t"], strict=True)]
    assert sfm.stats.n_skipped == 0
    assert sfm.stats.n_keyframes >= 4
    assert all(r.ba is not None and r.ba.reproj_rmse_px < 0.5 for r in results[1:])
    seen: list[tuple] = []  # each cloud as it is done: plan order, its shared error set
    g = sfm.finalize(on_cloud=lambda i, d: seen.append((i, d, d.cloud)))
    assert [(i, id(d), id(d.cloud)) for i, d, _ in seen] == [(i, id(d), id(d.cloud)) for i, d in g.clouds]
    assert all(c is d.cloud and c.sigma_common is not None for _, d, c in seen)
    true, pri = flight["true"], flight["priors"]
    ks = sorted(g.wTc)
    e_prior = [_disp_err(pri[i], pri[j], true[i], true[j]) for i, j in zip(ks[:-1], ks[1:], strict=True)]
    e_ba = [_disp_err(g.wTc[i], g.wTc[j], true[i], true[j]) for i, j in zip(ks[:-1], ks[1:], strict=True)]
    assert np.median(e_ba) * 3 <= np.median(e_prior)
    # dense depth against the true depth of the reference keyframe
    assert len(g.clouds) >= 3
    errs, sigs = [], []
    for idx, d in g.clouds:
        plan = next(p for p in sfm.pair_plans if p.index == idx)
        ref = idx if d.ref == 0 else plan.pair_index
        e, s = depth_errors(d, CAM, flight["renders"][ref].depth)
        errs.append(e)
        sigs.append(s)
        assert len(d.cloud) > 0.3 * CAM.width * CAM.height
    e, s = np.concatenate(errs), np.concatenate(sigs)
    assert np.median(np.abs(e)) <= 1.5 * np.median(s)
    # marginal covariances came out and are sane
    assert np.isfinite(g.ba.marginal(0)).all()


def test_drift_prior_model_window_and_global(flight: dict) -> None:
    """prior_model "drift" (the fixture's priors are a random walk): the sliding-window
    estimate of consecutive keyframes and the global solve both cut the relative
    displacement error ≥ 3× against the priors; anchored window keyframes carry a prior
    from the marginal of an earlier solve."""
    import dataclasses

    from lorna_geo.sfm.config import SfmConfig

    base = SfmConfig()
    kc = dataclasses.replace(base.keyframes, prior_model="drift", prior_sigma_pos_m=0.1,
                             prior_sigma_yaw_deg=0.1,
                             drift_sigma_pos_m=float(0.5 / np.sqrt(N - 1)),
                             drift_sigma_yaw_deg=float(1.0 / np.sqrt(N - 1)))
    sfm = KeyframeSfM(CAM, dataclasses.replace(base, keyframes=kc), dense_online=False)
    for r, P, t in zip(flight["renders"], flight["priors"], flight["t"], strict=True):
        sfm.add_frame(r.image, P, t)
    g = sfm.finalize(dense=False)
    true, pri = flight["true"], flight["priors"]
    ks = sorted(g.wTc)
    pairs = list(zip(ks[:-1], ks[1:], strict=True))
    e_prior = np.median([_disp_err(pri[i], pri[j], true[i], true[j]) for i, j in pairs])
    e_glob = np.median([_disp_err(g.wTc[i], g.wTc[j], true[i], true[j]) for i, j in pairs])
    e_win = np.median([_disp_err(*sfm.pair_poses[(i, j)], true[i], true[j]) for i, j in pairs
                       if (i, j) in sfm.pair_poses])
    assert e_glob * 3 <= e_prior
    assert e_win * 3 <= e_prior
    assert any(k.anchor is not None for k in sfm.history)


def test_rangefinder_pins_the_scale_of_pairs_and_depth(flight: dict, renderer: Renderer) -> None:
    """The fixture's drifting priors leave the scale between keyframes off by about 0.5 %,
    which puts the dense depth error far beyond eq. 5.3's σ_z; a range-finder return per
    frame (3 cm noise, the true depth at the principal point) pins that scale to under
    0.1 % and the depth error within 1.5 × σ_z of eq. 5.3 alone."""
    import dataclasses

    from lorna_geo.sfm.config import SfmConfig
    base = SfmConfig()
    kc = dataclasses.replace(base.keyframes, prior_model="drift", prior_sigma_pos_m=0.1,
                             prior_sigma_yaw_deg=0.1,
                             drift_sigma_pos_m=float(0.5 / np.sqrt(N - 1)),
                             drift_sigma_yaw_deg=float(1.0 / np.sqrt(N - 1)))
    true = flight["true"]
    out = {}
    for use in (False, True):
        sfm = KeyframeSfM(CAM, dataclasses.replace(base, keyframes=kc), dense_online=False)
        rng = np.random.default_rng(5)
        for r, P, t, T in zip(flight["renders"], flight["priors"], flight["t"], true, strict=True):
            z = renderer.boresight_range(T) + rng.normal(0, 0.03)
            sfm.add_frame(r.image, P, t, (z, 0.03) if use else None)
        g = sfm.finalize()
        ks = sorted(g.wTc)
        scale = np.median([abs(np.linalg.norm(g.wTc[j][:3, 3] - g.wTc[i][:3, 3])
                               / np.linalg.norm(true[j][:3, 3] - true[i][:3, 3]) - 1.0)
                           for i, j in zip(ks[:-2], ks[2:], strict=True)])
        e, s_d = [], []
        for idx, d in g.clouds:
            plan = next(p for p in sfm.pair_plans if p.index == idx)
            ref = idx if d.ref == 0 else plan.pair_index
            tz, ok = true_depth_at(d, CAM, flight["renders"][ref].depth)
            e.append(d.points_cam[ok, 2] - tz[ok])
            s_d.append(d.sigma_z_disparity[ok])
        ratio = np.median(np.abs(np.concatenate(e))) / np.median(np.concatenate(s_d))
        out[use] = (scale, ratio, sfm.stats.n_ranges, len(ks))
    (sc0, r0, n0, _), (sc1, r1, n1, nk) = out[False], out[True]
    assert n0 == 0 and n1 >= nk - 2  # the newest keyframe's spot may be seen by no other
    assert sc1 < 0.001 and sc1 < sc0 / 5
    assert r1 <= 1.5 < r0


def test_online_dense_clouds_and_refined_poses(flight: dict) -> None:
    sfm = KeyframeSfM(CAM)
    clouds = []
    for r, P, t in list(zip(flight["renders"], flight["priors"], flight["t"], strict=True))[:10]:
        res = sfm.add_frame(r.image, P, t)
        if res.cloud is not None:
            clouds.append(res)
            assert res.is_keyframe and res.pair_index is not None
            assert res.pose_cov is not None and np.isfinite(res.pose_cov).all()
            assert res.cloud.timestamp == t
            assert res.dense is not None and (res.dense.sigma_z >= res.dense.sigma_z_disparity).all()
    assert len(clouds) >= 2
    assert sfm.stats.n_clouds == len(clouds)


def test_hover_gives_no_cloud_and_a_reason(renderer: Renderer) -> None:
    rng = np.random.default_rng(5)
    sfm = KeyframeSfM(CAM)
    T = nadir_wTc([0.0, 0.0, ALT])
    out = [sfm.add_frame(renderer.render(CAM, T, rng).image, T, 0.5 * k) for k in range(6)]
    assert all(r.cloud is None for r in out)
    assert all("hover" in r.reason or "first keyframe" in r.reason for r in out)
    assert sfm.stats.n_clouds == 0 and sfm.stats.n_skipped == 0


def test_blank_frame_is_skipped_and_counted(flight: dict) -> None:
    sfm = KeyframeSfM(CAM)
    frames = list(zip(flight["renders"], flight["priors"], flight["t"], strict=True))[:8]
    out = []
    for k, (r, P, t) in enumerate(frames):
        img = np.full_like(r.image, 90) if k == 3 else r.image
        out.append(sfm.add_frame(img, P, t))
    assert out[3].skipped and "too few features" in out[3].reason
    assert np.allclose(out[3].wTc, frames[3][1])
    assert sfm.stats.n_skipped == 1
    assert all(not r.skipped for k, r in enumerate(out) if k != 3)
    assert sfm.stats.n_clouds >= 1  # the pipeline kept running past the blank frame
    # a blank first frame is skipped too
    sfm2 = KeyframeSfM(CAM)
    r0 = sfm2.add_frame(np.zeros((CAM.height, CAM.width), np.uint8), frames[0][1], 0.0)
    assert r0.skipped and sfm2.stats.n_skipped == 1


def test_bad_input(flight: dict) -> None:
    sfm = KeyframeSfM(CAM)
    with pytest.raises(ValueError, match="image is"):
        sfm.add_frame(np.zeros((10, 10), np.uint8), np.eye(4), 0.0)
    with pytest.raises(ValueError, match="wTc_prior"):
        sfm.add_frame(flight["renders"][0].image, np.full((4, 4), np.nan), 0.0)
    for r, sg in ((-3.0, 0.03), (np.nan, 0.03), (20.0, None), (20.0, 0.0)):
        with pytest.raises(ValueError, match="range_m must be a positive distance"):
            sfm.add_frame(flight["renders"][0].image, flight["priors"][0], 0.0, (r, sg))


def test_big_steps_are_bridged_by_prediction_or_matching(flight: dict) -> None:
    """Every fifth frame only (7.5 m steps at 20 m, a third of the image): tracking from
    the priors' prediction or the SIFT fallback keeps the segment together."""
    idx = [0, 5, 10, 15]
    sfm = KeyframeSfM(CAM)
    out = [sfm.add_frame(flight["renders"][k].image, flight["priors"][k], flight["t"][k])
           for k in idx]
    assert sfm.stats.n_restarts == 0 and sfm.stats.n_skipped == 0
    assert all(r.n_tracked >= 15 for r in out)
    assert sfm.stats.n_clouds >= 1


def test_match_pair_finds_verified_correspondences(flight: dict) -> None:
    from lorna_geo.sfm.config import FeatureConfig
    from lorna_geo.sfm.features import match_pair

    a, b = flight["renders"][0], flight["renders"][5]
    pa, pb = match_pair(a.image, b.image, FeatureConfig())
    assert len(pa) >= 30
    # true correspondence: back-project a's pixels with its true depth, project into b
    Ta, Tb = flight["true"][0], flight["true"][5]
    z = a.depth[np.rint(pa[:, 1]).astype(int), np.rint(pa[:, 0]).astype(int)]
    p_w = CAM.backproject(pa, z) @ Ta[:3, :3].T + Ta[:3, 3]
    p_b = (p_w - Tb[:3, 3]) @ Tb[:3, :3]
    err = np.linalg.norm(CAM.project(p_b) - pb, axis=1)
    assert np.median(err) < 1.0


@pytest.mark.parametrize("dist", [(0.0, 0.0, 0.0, 0.0), (-0.25, 0.08, 0.001, -0.0005),
                                  (0.15, 0.0, 0.0, 0.0)])
def test_keyframe_overlap_goes_back_through_the_lens(dist: tuple) -> None:
    """The image overlap behind the keyframe decision is a round trip: the image's grid is
    back-projected through the lens and projected into the keyframe through it again. At
    no motion it is 1 for any lens (with the ideal pinhole on the way back a barrel lens
    read 0.5 and made every frame a keyframe); a move by half the footprint halves it."""
    from lorna_geo.core.camera import Camera
    from lorna_geo.sfm.records import Keyframe

    cam = Camera(640, 480, 500.0, 500.0, 319.5, 239.5, dist=dist)
    sfm = KeyframeSfM(cam)
    A = nadir_wTc([0.0, 0.0, 30.0])
    kf = Keyframe(0, 0.0, np.zeros((480, 640), np.uint8), A, A, np.zeros(0, np.int64),
                  np.zeros((0, 2), np.float32))
    assert sfm._geometry(kf, A, np.zeros(0, np.int64), 30.0)[2] == 1.0
    # half the ideal footprint east (the lens may see a little more or less of it)
    B = nadir_wTc([0.5 * 640 / 500.0 * 30.0, 0.0, 30.0])
    ratio, _, overlap = sfm._geometry(kf, B, np.zeros(0, np.int64), 30.0)
    assert ratio == pytest.approx(0.64)
    assert 0.3 <= overlap <= 0.7
