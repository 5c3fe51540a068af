"""Landing sites on true simulator DEMs, scored against the exact ground truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lorna_geo.core.dem import Dem
from lorna_geo.core.lander import load_lander
from lorna_geo.lsd.config import LsdConfig
from lorna_geo.lsd.detect import choose_layer, detect_sites
from lorna_geo.lsd.scoring import safe_area_recall, site_precision
from lorna_geo.sim.ground_truth import hazard_maps
from lorna_geo.sim.scenarios import build_terrain, load_scenario

SCENARIOS = ["jezero", "rocky", "cratered", "slope"]


@pytest.fixture(scope="module")
def cases() -> list[tuple[str, int, Dem, np.ndarray]]:
    lander = load_lander("default")
    out = []
    for name in SCENARIOS:
        for seed in (0, 1):
            dem = build_terrain(load_scenario(name), seed=seed, size_m=25.0).dem
            out.append((name, seed, dem, hazard_maps(dem, lander).safe))
    return out


def test_precision_and_recall_on_true_dems(cases):
    lander = load_lander("default")
    for name, seed, dem, truth in cases:
        det = detect_sites(dem, lander, LsdConfig())
        assert det.sites, f"{name}/{seed}: {det.reason}"
        assert site_precision(det.sites, dem, truth) == 1.0, (name, seed)
        assert safe_area_recall(det.safe_map.safe, dem, truth) >= 0.9, (name, seed)


def test_site_fields_and_ranking(cases):
    lander = load_lander("default")
    name, seed, dem, truth = cases[0]
    det = detect_sites(dem, lander, LsdConfig(max_sites=6), altitude_m=30.0, timestamp=12.5)
    assert 0 < len(det.sites) <= 6
    keys = [s.p_safe * s.size_m for s in det.sites]
    assert keys == sorted(keys, reverse=True)
    for s in det.sites:
        i, j = dem.world_to_cell(s.position[0], s.position[1])
        assert det.safe_map.safe[i, j]
        assert s.size_m == pytest.approx(float(det.distance_m[i, j]))
        assert s.size_m >= dem.resolution
        assert 0 <= s.roughness_m <= lander.max_roughness_m
        assert 0 <= s.slope_deg <= lander.max_slope_deg
        assert s.obstacle_altitude_m >= 0
        assert s.p_safe == 1.0  # no σ on a true DEM
        assert s.layer == 0 and s.timestamp == 12.5
        assert s.detection_altitude_m == pytest.approx(30.0 - s.position[2])
        assert s.position[2] == pytest.approx(float(dem.sample(s.position[0], s.position[1])), abs=0.15)
    # Sites are separated by the NMS radius.
    pts = np.array([s.position[:2] for s in det.sites])
    d = np.hypot(*(pts[:, None, :] - pts[None, :, :]).transpose(2, 0, 1))
    assert np.all(d[np.triu_indices(len(pts), 1)] > 0.5 * lander.envelope_radius_m)


def test_p_safe_falls_with_uncertainty(cases):
    lander = load_lander("default")
    _, _, dem, _ = cases[1]
    det0 = detect_sites(dem, lander, LsdConfig())
    noisy = Dem(dem.height, dem.x0, dem.y0, dem.resolution, sigma=np.full(dem.shape, 0.05, np.float32))
    det1 = detect_sites(noisy, lander, LsdConfig())
    assert det1.sites
    assert all(0.0 <= s.p_safe < 1.0 for s in det1.sites)
    assert np.mean([s.p_safe for s in det1.sites]) < np.mean([s.p_safe for s in det0.sites])
    assert all(s.uncertainty_m == pytest.approx(0.05) for s in det1.sites)


def test_no_observed_cells_gives_no_sites_and_a_reason():
    lander = load_lander("default")
    dem = Dem(np.full((100, 100), np.nan, np.float32), 0, 0, 0.1)
    det = detect_sites(dem, lander)
    assert det.sites == [] and "no observed cells" in det.reason
    obs = Dem(np.zeros((100, 100), np.float32), 0, 0, 0.1, observed=np.zeros((100, 100), bool))
    det = detect_sites([obs, obs], lander)
    assert det.sites == [] and "no observed cells" in det.reason and det.layer == -1


def test_all_hazard_says_why():
    lander = load_lander("default")
    x = np.arange(100) * 0.1
    steep = Dem(np.tile(x * 0.5, (100, 1)).astype(np.float32), 0, 0, 0.1)  # 26.6 deg
    det = detect_sites(steep, lander)
    assert det.sites == [] and "steeper" in det.reason


def test_a_flat_map_too_noisy_to_certify_says_so():
    """Flat ground whose heights carry 5 cm of noise (σ says so) reads rougher than the
    0.10 m limit from the noise alone: the reason names the quietest tenth's σ and what it
    reads over a footprint (σ·Φ⁻¹(n/(n+1)) ≈ 2.7 σ for the default lander's ~316 cells at
    0.1 m)."""
    lander = load_lander("default")
    rng = np.random.default_rng(1)
    h = rng.normal(0.0, 0.05, (120, 120)).astype(np.float32)
    noisy = Dem(h, 0, 0, 0.1, sigma=np.full(h.shape, 0.05, np.float32))
    det = detect_sites(noisy, lander)
    assert det.sites == [] and "rougher than" in det.reason
    assert "too noisy to certify" in det.reason and "σ ≤ 0.050 m" in det.reason
    got = float(det.reason.split(" a cell) reads ")[1].split(" m")[0])
    assert 0.125 < got < 0.150
    # rough for real (a 0.3 m bump field, 1 mm noise): no word about noise
    bumps = (0.3 * (rng.random(h.shape) > 0.97)).astype(np.float32)
    rough = Dem(bumps, 0, 0, 0.1, sigma=np.full(h.shape, 0.001, np.float32))
    det = detect_sites(rough, lander)
    assert det.sites == [] and "rougher than" in det.reason and "noisy" not in det.reason


def test_a_layer_coarser_than_the_footprint_is_never_chosen():
    """A cell wider than the envelope radius leaves the footprint one cell: no plane to fit
    (it divided by zero). Alone it gives no sites and a reason; beside a finer layer the
    finer one is taken."""
    lander = load_lander("default")  # envelope radius 1 m
    coarse = Dem(np.zeros((40, 40), np.float32), 0, 0, 1.5)
    det = detect_sites([coarse], lander)
    assert det.layer == -1 and det.sites == [] and "over more than one cell" in det.reason
    fine = Dem(np.zeros((60, 60), np.float32), 0, 0, 0.75)
    det = detect_sites([coarse, fine], lander)
    assert det.layer == 1 and len(det.sites) >= 1


def test_layer_choice_by_hazard_size_and_altitude():
    lander = load_lander("default")
    cfg = LsdConfig()
    layers = [Dem(np.zeros((n, n), np.float32), -10, -10, 20.0 / n) for n in (10, 80, 320)]
    assert choose_layer(layers, lander, cfg)[0] == 2          # finest: 0.0625 m
    # From 60 m the camera resolves ~0.23 m: the 0.0625 m layer is too fine.
    assert choose_layer(layers, lander, cfg, altitude_m=60.0)[0] == 1
    # A layer without enough known cells is skipped.
    sparse = [layers[0], layers[1], Dem(np.full((320, 320), np.nan, np.float32), -10, -10, 0.0625)]
    assert choose_layer(sparse, lander, cfg)[0] == 1
    # The 2 m layer cannot resolve a 1 m footprint: not chosen while another can.
    assert choose_layer(layers[:2], lander, cfg)[0] == 1


def test_multilayer_detection_uses_finest_for_obstacles(cases):
    lander = load_lander("default")
    _, _, dem, _ = cases[2]
    H, W = dem.shape
    coarse = Dem(dem.height[: H // 2 * 2, : W // 2 * 2].reshape(H // 2, 2, W // 2, 2).mean((1, 3)),
                 dem.x0, dem.y0, dem.resolution * 2)
    det = detect_sites([coarse, dem], lander, LsdConfig())
    assert det.layer == 1 and det.sites
    assert all(math.isfinite(s.obstacle_altitude_m) for s in det.sites)


def test_ransac_recheck_rejects_a_site_the_points_contradict(cases):
    """Points (e.g. the latest cloud) showing a rock the map does not hold: the RANSAC
    re-check discards that candidate and the next one takes its place."""
    lander = load_lander("default")
    _, _, dem, _ = cases[4]
    cfg = LsdConfig(max_sites=5)
    first = detect_sites(dem, lander, cfg)
    top = first.sites[0]
    xs, ys = dem.cell_centers()
    X, Y = np.meshgrid(xs, ys)
    pts = np.c_[X.ravel(), Y.ravel(), np.asarray(dem.height, np.float64).ravel()]
    rock = np.hypot(pts[:, 0] - top.position[0], pts[:, 1] - top.position[1]) < 0.15
    pts[rock, 2] += 0.5
    det = detect_sites(dem, lander, cfg, points=pts)
    assert det.rejected_ransac == 1
    assert all(s.distance_xy(top.position[0], top.position[1]) > 0.1 for s in det.sites)
    assert len(det.sites) == len(first.sites)


def test_verify_hook_drops_candidates_and_the_next_take_their_place(cases):
    """A caller's check (e.g. the multi-view one) sees candidates in rank order with the
    layer they were found on; a rejected one is replaced by the next, counted, and the
    check is not asked again once max_sites have passed."""
    lander = load_lander("default")
    _, _, dem, _ = cases[0]
    cfg = LsdConfig(max_sites=4)
    first = detect_sites(dem, lander, cfg)
    seen = []

    def verify(site, layer):
        assert layer is dem
        seen.append(site.position)
        return len(seen) != 2  # reject the second candidate

    det = detect_sites(dem, lander, cfg, verify=verify)
    assert det.rejected_verify == 1 and len(seen) == len(det.sites) + 1 == 5
    assert det.sites[0].position == first.sites[0].position
    assert all(s.position != seen[1] for s in det.sites)
    assert [s.position for s in det.sites[1:]] == seen[2:]
    none = detect_sites(dem, lander, cfg, verify=lambda s, d: False)
    assert not none.sites and none.reason == "no candidate site passed the checks"


def test_detection_is_reproducible_bit_for_bit(cases):
    # OpenCV's precise distance transform rounds its last bit by the output's address;
    # detect_sites pins that, so a map gives the same distances and sites every time
    # (here between calls with other allocations in between).
    lander = load_lander("default")
    _, _, dem, _ = cases[0]
    first = detect_sites(dem, lander, LsdConfig())
    junk = []
    for k in range(4):
        junk.append(np.empty(1 + 4099 * k, np.uint8))
        again = detect_sites(dem, lander, LsdConfig())
        assert np.array_equal(again.distance_m.view(np.uint32), first.distance_m.view(np.uint32))
        assert [s.to_dict() for s in again.sites] == [s.to_dict() for s in first.sites]


@pytest.mark.parametrize("seed", [0, 1])
def test_mean_shift_weight_tiles_equal_the_numpy_expression(seed):
    # _weights_tile (numba) is bit for bit the whole-map numpy expression, NaN / inf too.
    from lorna_geo.lsd.peaks import _weights_tile

    rng = np.random.default_rng(seed)
    rough = rng.uniform(-0.05, 0.2, (64, 64)).astype(np.float32)
    rough[rng.random(rough.shape) < 0.05] = np.nan
    rough[0, :3] = (np.inf, -np.inf, 0.1)
    dist = rng.uniform(0, 3, (64, 64)).astype(np.float32)
    unc = rng.uniform(0, 0.2, (64, 64)).astype(np.float32)
    unc[1, :2] = (np.inf, 0.0)
    rlim, dmax, umax = 0.1, float(dist.max()), 0.1
    r = np.clip(np.nan_to_num(rough, nan=rlim), 0, None)
    for use_unc in (False, True):
        with np.errstate(over="ignore"):  # (the largest float32 / 0.1)
            want = (dist / dmax) * np.clip(1.0 - r / rlim, 0.0, 1.0)
        if use_unc:
            want *= np.clip(1.0 - unc / umax, 0.0, 1.0)
        got = np.empty_like(want)
        _weights_tile(rough, dist, unc, np.float32(rlim), np.float32(dmax), np.float32(umax), use_unc, got)
        assert np.array_equal(got, want, equal_nan=True)


def test_sites_under_min_p_safe_are_candidates(cases, tmp_path):
    """A site under lsd.min_p_safe is listed as a candidate to verify, not reported; the
    sub-resolution prior (ground pixel given) multiplies every site's p_safe."""
    import json

    from lorna_geo.lsd.output import write_detection

    lander = load_lander("default")
    _, _, dem, _ = cases[0]
    noisy = Dem(dem.height, dem.x0, dem.y0, dem.resolution, sigma=np.full(dem.shape, 0.03, np.float32))
    base = detect_sites(noisy, lander, LsdConfig(min_p_safe=0.0))
    assert base.sites and not base.candidates and base.p_subres == 1.0
    cut = float(np.median([s.p_safe for s in base.sites]))
    det = detect_sites(noisy, lander, LsdConfig(min_p_safe=cut))
    assert all(s.p_safe >= cut for s in det.sites) and all(c.p_safe < cut for c in det.candidates)
    assert det.candidates and det.sites
    with_prior = detect_sites(noisy, lander, LsdConfig(min_p_safe=0.0, rock_abundance_k=0.15),
                              ground_pixel_m=0.075)
    assert 0 < with_prior.p_subres < 1
    assert with_prior.sites[0].p_safe == pytest.approx(base.sites[0].p_safe * with_prior.p_subres)
    none = detect_sites(noisy, lander, LsdConfig(min_p_safe=0.999))
    assert none.sites == [] and none.candidates and "min_p_safe" in none.reason
    write_detection(tmp_path, none, noisy)
    assert json.loads((tmp_path / "sites.json").read_text())["sites"] == []
    cands = json.loads((tmp_path / "candidates.json").read_text())["sites"]
    assert [c["p_safe"] for c in cands] == [c.p_safe for c in none.candidates]


def test_p_safe_tests_the_physical_limits_not_the_margins(cases):
    """A roughness margin shrinks the landing map (the detector's limit), but p_safe is the
    probability of being within the lander's physical limits: a site read just under the
    detector's limit keeps the p_safe it has without the margin."""
    import dataclasses

    lander = load_lander("default")
    _, _, dem, _ = cases[0]
    noisy = Dem(dem.height, dem.x0, dem.y0, dem.resolution, sigma=np.full(dem.shape, 0.02, np.float32))
    plain = detect_sites(noisy, lander, LsdConfig(min_p_safe=0.0))
    margin = detect_sites(noisy, dataclasses.replace(lander, roughness_margin_m=0.06),
                          LsdConfig(min_p_safe=0.0))
    assert margin.sites and np.mean(margin.safe_map.safe) < np.mean(plain.safe_map.safe)
    assert all(s.roughness_m <= 0.04 + 1e-6 for s in margin.sites)
    # σ 0.02 m: a site at 0.04 m against 0.10 m is ~3σ inside the physical limit
    assert min(s.p_safe for s in margin.sites) > 0.9


def test_first_call_on_a_size_gives_the_steady_state_sites(cases):
    # bench lsd times a first call after cold_start (work arrays, per-size caches and the
    # distance transform's buffers dropped): it must compute the same detection.
    from lorna_geo.bench.lsd import cold_start

    lander = load_lander("default")
    _, _, dem, _ = cases[2]
    steady = detect_sites(dem, lander, LsdConfig())
    cold_start()
    first = detect_sites(dem, lander, LsdConfig())
    assert np.array_equal(first.distance_m.view(np.uint32), steady.distance_m.view(np.uint32))
    assert np.array_equal(first.safe_map.safe, steady.safe_map.safe)
    assert [s.to_dict() for s in first.sites] == [s.to_dict() for s in steady.sites]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_nms_peaks_are_those_of_a_box_dilation(seed):
    # _nms finds its local maxima without a (2w+1)² dilation: the same peaks, in the same
    # order, as dist >= cv2.dilate(dist, box) & dist > 0 & dist >= min size (ties included).
    import cv2

    from lorna_geo.lsd.peaks import _nms

    rng = np.random.default_rng(seed)
    for _ in range(10):
        h, w = (int(x) for x in rng.integers(3, 70, 2))
        dist = np.round(rng.random((h, w)) * 3, 1).astype(np.float32)
        dist[rng.random((h, w)) < 0.3] = 0.0
        for radius, min_size in ((0.1, 0.0), (0.35, 0.0), (1.0, 1.0), (2.6, 0.5)):
            k = max(1, round(radius / 0.1))
            dil = cv2.dilate(dist, np.ones((2 * k + 1, 2 * k + 1), np.uint8))
            peak = (dist >= dil) & (dist > 0) & (dist >= min_size)
            assert _nms(dist, 0.1, radius, min_size, 7) == _greedy_from_mask(dist, peak, radius / 0.1, 7)


def _greedy_from_mask(dist: np.ndarray, peak: np.ndarray, r: float, n_keep: int) -> list[tuple[int, int]]:
    # the suppression from a peak mask, as _nms had it with cv2.dilate
    ii, jj = np.nonzero(peak)
    order = np.argsort(-dist[ii, jj], kind="stable")[: max(50 * n_keep, 2000)]
    kept: list[tuple[int, int]] = []
    for i, j in zip(ii[order], jj[order], strict=True):
        if any((ki - i) ** 2 + (kj - j) ** 2 < r * r for ki, kj in kept):
            continue
        kept.append((int(i), int(j)))
        if len(kept) >= n_keep:
            break
    return kept


def _mean_shift_numpy(i, j, safe, dist, rough, unc, rlim, dmax, umax, use_unc, res, factor, iters):
    # the numpy formulation _mean_shift_all replaced (window weights + 1e-6, np.sum)
    from lorna_geo.lsd.peaks import _weights_tile

    H, W = safe.shape
    wmap = np.empty(dist.shape, np.float32)
    _weights_tile(rough, dist, unc, np.float32(rlim), np.float32(dmax), np.float32(umax), use_unc, wmap)
    for _ in range(iters):
        w = max(1, int(round(max(dist[i, j], res) * factor / res)))
        i0, i1, j0, j1 = max(0, i - w), min(H, i + w + 1), max(0, j - w), min(W, j + w + 1)
        yy = np.arange(i0, i1).reshape(-1, 1)
        xx = np.arange(j0, j1).reshape(1, -1)
        a = np.arange(-w, w + 1)
        circle = a[:, None] ** 2 + a[None, :] ** 2 <= w * w
        inside = safe[i0:i1, j0:j1] & circle[i0 - i + w:i1 - i + w, j0 - j + w:j1 - j + w]
        if not inside.any():
            break
        wt = np.where(inside, wmap[i0:i1, j0:j1] + 1e-6, 0.0)
        tot = float(wt.sum())
        ni = int(round(float((wt * yy).sum()) / tot))
        nj = int(round(float((wt * xx).sum()) / tot))
        if not safe[ni, nj] or (ni == i and nj == j):
            break
        i, j = ni, nj
    return i, j


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_compiled_mean_shift_is_the_numpy_one(seed):
    # _mean_shift_all reproduces the numpy formulation's arithmetic (float32 radius and
    # weight sum, float64 moments, numpy's pairwise sums, Python's rounding): the same
    # cells from the same candidates, with and without σ, radii under a cell too.
    import cv2

    from lorna_geo.lsd.peaks import _distance_m, _mean_shift_all

    rng = np.random.default_rng(seed)
    H, W = (int(x) for x in rng.integers(40, 160, 2))
    safe = rng.random((H, W)) > 0.15
    safe = cv2.erode(safe.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    res = float(rng.choice([0.05, 0.1, 0.2]))
    dist = _distance_m(safe, res)
    rough = rng.uniform(-0.02, 0.12, (H, W)).astype(np.float32)
    rough[rng.random((H, W)) < 0.02] = np.nan
    unc = rng.uniform(0, 0.15, (H, W)).astype(np.float32)
    cands = np.argwhere(safe)[rng.choice(int(safe.sum()), 40)] if safe.any() else np.zeros((0, 2), np.int64)
    for use_unc, factor in ((False, 1.0), (True, 1.0), (True, 0.37)):
        dmax = float(dist.max()) or 1.0
        out = np.empty((len(cands), 2), np.int64)
        _mean_shift_all(cands.astype(np.int64), safe, dist, rough, unc, np.float32(0.1), np.float32(dmax),
                        np.float32(0.1), use_unc, res, factor, 10, out)
        want = [_mean_shift_numpy(int(i), int(j), safe, dist, rough, unc, 0.1, dmax, 0.1, use_unc, res,
                                  factor, 10) for i, j in cands]
        assert [tuple(r) for r in out.tolist()] == want
