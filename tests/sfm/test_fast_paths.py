"""The auto profile's hot paths were rewritten for speed (whole-image masks in the dense
step, all views of a sweep offset at once in the multi-view check, one copy per median in
reconstruct's depth figures). Each must give what the straightforward formulation gave,
bit for bit, so the map, its σ and the sites do not move: the references below are that
formulation (the code before the rewrite)."""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from lorna_geo.core.camera import Camera
from lorna_geo.pipeline.depth_figures import median_of_parts
from lorna_geo.pipeline.reconstruct import _depth_stats
from lorna_geo.sfm.dense import _valid_points, true_depth_at
from lorna_geo.sfm.multiview import _sweep_costs


# --- dense: valid pixels → points --------------------------------------------------------
def _valid_points_ref(disp, L, in_l, in_r, Q, is_vert, min_disp, num, min_valid, depth_range):  # noqa: ANN001, ANN202
    disp = disp.copy()
    bad = (disp < min_valid) | ~in_l
    rows, cols = np.nonzero(~bad)
    xr = np.rint(cols - disp[rows, cols]).astype(np.int64)
    out = (xr < 0) | ~in_r[rows, np.clip(xr, 0, in_r.shape[1] - 1)]
    bad[rows[out], cols[out]] = True
    n_cand = int(in_l[:, min_disp + num:].sum())
    disp[bad] = np.nan
    if is_vert:
        disp = np.ascontiguousarray(disp.T)
    valid = np.isfinite(disp)
    xyz = cv2.reprojectImageTo3D(np.where(valid, disp, 0.0).astype(np.float32), Q)
    p = xyz[valid].astype(np.float64)
    z = p[:, 2]
    keep = np.isfinite(p).all(axis=1) & (z > 0)
    if depth_range is not None:
        keep &= (z > 0.5 * depth_range[0]) & (z < 2.0 * depth_range[1])
    grey = L.T[valid][keep] if is_vert else L[valid][keep]
    return disp, p[keep], grey, n_cand


@pytest.mark.parametrize("is_vert", [False, True])
@pytest.mark.parametrize("depth_range", [None, (6.0, 9.0)])
def test_valid_points_equal_the_gather_formulation(is_vert: bool, depth_range: tuple | None) -> None:
    rng = np.random.default_rng(3)
    H, W, min_disp, num = 70, 110, 20, 32
    # SGBM's output: 1/16 px steps, invalid (min_disp − 1) on a fifth, a few below the floor
    disp = (rng.integers((min_disp - 1) * 16, (min_disp + num) * 16, (H, W)) / 16.0).astype(np.float32)
    disp[rng.random((H, W)) < 0.2] = min_disp - 1
    disp[:, :8] = 2.0  # near the left edge: the match falls off the right image (xr < 0)
    in_l = np.ones((H, W), bool)
    in_l[:5] = False
    in_l[:, -4:] = False
    in_r = rng.random((H, W)) > 0.1
    L = rng.integers(0, 255, (H, W), dtype=np.uint8)
    # a Q whose w crosses zero over the rows: points behind, at infinity and in front
    f, cx, cy, b = 100.0, W / 2, H / 2, 2.0
    Q = np.array([[1, 0, 0, -cx], [0, 1, 0, -cy], [0, 0, 0, f], [0, 0.002, 1 / b, -0.06]])
    got = _valid_points(disp.copy(), L, in_l, in_r, Q, is_vert, min_disp, num, 2.0, depth_range)
    ref = _valid_points_ref(disp, L, in_l, in_r, Q, is_vert, min_disp, num, 2.0, depth_range)
    assert np.array_equal(got[0], ref[0], equal_nan=True)
    assert got[1].dtype == np.float64 and np.array_equal(got[1], ref[1])
    assert np.array_equal(got[2], ref[2]) and got[3] == ref[3]
    # the case is not trivial: points were dropped for each reason
    assert 0 < len(got[1]) < np.isfinite(got[0]).sum() or depth_range is None
    assert np.isfinite(got[0]).sum() < (disp >= 2.0).sum()


# --- multi-view sweep ---------------------------------------------------------------------
def _sweep_ref(imgs, camera, pc0, rz, offsets, shape, win):  # noqa: ANN001, ANN202
    H, W = shape
    nv = len(imgs)
    fx, fy = np.float32(camera.fx), np.float32(camera.fy)
    cx, cy = np.float32(camera.cx), np.float32(camera.cy)

    def sample(k, pc):  # noqa: ANN001, ANN202
        if camera.has_distortion:
            uv = camera.project(pc).astype(np.float32)
            mu, mv = uv[:, 0], uv[:, 1]
        else:
            pc = pc.astype(np.float32, copy=False)
            iz = np.float32(1.0) / pc[:, 2]
            mu = (pc[:, 0] * iz) * fx + cx
            mv = (pc[:, 1] * iz) * fy + cy
        s = cv2.remap(imgs[k], mu.reshape(H, W), mv.reshape(H, W), cv2.INTER_LINEAR)
        m, sd = cv2.meanStdDev(s)
        return (s - np.float32(m[0, 0])) * np.float32(1.0 / max(float(sd[0, 0]), 1e-6))

    cost = np.empty((len(offsets), H, W), np.float32)
    for d, h in enumerate(offsets):
        s1 = np.zeros((H, W), np.float32)
        s2 = np.zeros((H, W), np.float32)
        for k in range(nv):
            sk = sample(k, pc0[k] + np.float32(h) * rz[k])
            s1 += sk
            s2 += sk * sk
        var = (s2 - s1 * s1 / nv) / nv
        cost[d] = cv2.boxFilter(var, -1, win, borderType=cv2.BORDER_REFLECT)
    return cost


@pytest.mark.parametrize("dist", [(0.0, 0.0, 0.0, 0.0), (-0.08, 0.01, 0.001, -0.0005)])
def test_sweep_costs_equal_one_view_at_a_time(dist: tuple) -> None:
    rng = np.random.default_rng(5)
    cam = Camera(160, 120, 100.0, 102.0, 79.5, 59.5, dist)
    nv, H, W = 7, 21, 23
    imgs = [cv2.GaussianBlur(rng.random((120, 160), dtype=np.float32) * 255, (0, 0), 1.5)
            for _ in range(nv)]
    # cells 10 m below each view, inside its image; each view tilted a little
    u = rng.uniform(30, 130, (nv, H * W))
    v = rng.uniform(25, 95, (nv, H * W))
    z = rng.uniform(9.5, 10.5, (nv, H * W))
    pc0 = np.stack([(u - 79.5) / 100.0 * z, (v - 59.5) / 102.0 * z, z], axis=-1).astype(np.float32)
    rz = np.column_stack([rng.normal(0, 0.05, nv), rng.normal(0, 0.05, nv),
                          -np.ones(nv)]).astype(np.float32)
    offsets = np.arange(-0.15, 0.3, 0.0075)
    got = _sweep_costs(imgs, cam, pc0, rz, offsets, (H, W), (3, 3))
    ref = _sweep_ref(imgs, cam, pc0, rz, offsets, (H, W), (3, 3))
    assert got.shape == (len(offsets), H, W) and np.array_equal(got, ref)
    assert np.ptp(got) > 0  # the views disagree somewhere: a real cost volume


# --- reconstruct's depth figures ---------------------------------------------------------
def _depth_stats_ref(errs, sig, sig_d, true_z):  # noqa: ANN001, ANN202
    e, s, sd = np.concatenate(errs), np.concatenate(sig), np.concatenate(sig_d)
    a = np.abs(e)
    out = {"n_points": int(e.size), "median_abs_error_m": float(np.median(a)),
           "mean_error_m": float(e.mean()),
           "median_sigma_z_m": float(np.median(s)),
           "median_sigma_z_disparity_m": float(np.median(sd)),
           "ratio_median_error_to_sigma": float(np.median(a) / np.median(s)),
           "ratio_median_error_to_sigma_disparity": float(np.median(a) / np.median(sd)),
           "share_within_sigma": float(np.mean(a <= s)),
           "share_within_sigma_disparity": float(np.mean(a <= sd))}
    pairs = [(ei, tz) for ei, tz in zip(errs, true_z, strict=True) if len(tz)]
    scales = [float(np.median((ei + tz) / tz)) for ei, tz in pairs]
    a2 = np.abs(np.concatenate([(ei + tz) / sc - tz for (ei, tz), sc in zip(pairs, scales, strict=True)]))
    out["pair_scale_error_median_abs"] = float(np.median(np.abs(np.array(scales) - 1.0)))
    out["diagnostic_ratio_to_sigma_disparity_pair_scale_removed"] = float(np.median(a2) / np.median(sd))
    return out


@pytest.mark.parametrize("sizes", [[1001, 2000, 0, 777], [4, 5], [1], [300_001, 0, 250_000]])
def test_depth_stats_equal_the_direct_figures(sizes: list[int]) -> None:
    rng = np.random.default_rng(11)
    tz = [rng.uniform(28, 32, n) for n in sizes]
    # a pair's scale error (common-mode) plus per-point noise; σ from the depth
    errs = [t * rng.normal(0, 0.01) + rng.normal(0, 0.05, len(t)) for t in tz]
    sig_d = [t * t / (400.0 * 12.0) * 0.5 for t in tz]
    sig = [np.hypot(sd, 0.03) for sd in sig_d]
    copies = [[x.copy() for x in v] for v in (errs, sig, sig_d, tz)]
    ref = _depth_stats_ref(errs, sig, sig_d, tz)
    got = _depth_stats(errs, sig, sig_d, tz)
    assert got == ref and list(got) == list(ref)
    # the caller's arrays are left as they were
    for v, c in zip((errs, sig, sig_d, tz), copies, strict=True):
        assert all(np.array_equal(x, y) for x, y in zip(v, c, strict=True))
    # the σ medians from the caller (the sfm summary's, over the same points)
    known = (ref["median_sigma_z_m"], ref["median_sigma_z_disparity_m"])
    assert _depth_stats(errs, sig, sig_d, tz, known) == ref
    assert _depth_stats([], [], [], []) == {}


def _parts(rng: np.random.Generator, kind: str) -> list[np.ndarray]:
    if kind == "normal-odd":
        return [rng.normal(0.1, 0.05, 400_001), np.empty(0), rng.normal(0.3, 0.1, 150_000)]
    if kind == "normal-even":
        return [np.abs(rng.normal(0, 1, 300_000)), np.sort(rng.normal(0, 1, 300_000))]
    if kind == "ties":  # few distinct values: the bracket is one value wide
        return [rng.integers(0, 7, 500_000).astype(float), rng.integers(3, 5, 100_001).astype(float)]
    if kind == "infinite":
        a = rng.normal(0, 1, 600_000)
        a[::5] = np.inf
        a[1::7] = -np.inf
        return [a]
    if kind == "nan":
        a = rng.normal(0, 1, 600_000)
        a[12345] = np.nan
        return [a[:300_000], a[300_000:]]
    # "misleading": every value the strided sample reads is far above the rest
    a = rng.normal(0, 1, 800_000)
    a[:: 800_000 // (1 << 16)] = 1e9
    return [a]


@pytest.mark.parametrize("kind", ["normal-odd", "normal-even", "ties", "infinite", "nan",
                                  "misleading"])
def test_median_of_parts_is_np_median_of_the_concatenation(kind: str) -> None:
    rng = np.random.default_rng(7)
    parts = _parts(rng, kind)
    copies = [p.copy() for p in parts]
    with np.errstate(invalid="ignore"):
        want = float(np.median(np.concatenate(parts)))
    got = median_of_parts(parts)
    assert got == want or (np.isnan(want) and np.isnan(got))
    assert all(np.array_equal(p, c, equal_nan=True) for p, c in zip(parts, copies, strict=True))
    # small inputs (np.median's own path) and a single value
    assert median_of_parts([parts[0][:1001], parts[-1][:10]]) == float(
        np.median(np.concatenate([parts[0][:1001], parts[-1][:10]]))) or kind == "nan"
    assert median_of_parts([np.array([2.5])]) == 2.5


# --- the truth at each dense point ---------------------------------------------------------
def test_true_depth_at_reads_the_nearest_pixel_and_refuses_the_rest() -> None:
    rng = np.random.default_rng(2)
    cam = Camera(64, 48, 50.0, 50.0, 31.5, 23.5)
    td = rng.uniform(20, 30, (48, 64))
    td[10, 20] = np.nan
    n = 500
    uv = np.column_stack([rng.integers(0, 64, n), rng.integers(0, 48, n)]).astype(float)
    jitter = rng.uniform(-0.49, 0.49, (n, 2))
    z = rng.uniform(5, 40, n)
    p = np.column_stack([(uv + jitter - [31.5, 23.5]) / 50.0 * z[:, None], z])
    extra = np.array([[0.0, 0.0, -3.0],                     # behind the camera
                      [40.0, 0.0, 10.0],                    # right of the image
                      [(20 - 31.5) / 50 * 25, (10 - 23.5) / 50 * 25, 25.0]])  # on NaN truth
    res = SimpleNamespace(points_cam=np.vstack([p, extra]))
    tz, ok = true_depth_at(res, cam, td)
    want = td[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    fin = np.isfinite(want)
    assert np.array_equal(ok[:n], fin) and np.array_equal(tz[:n][fin], want[fin])
    assert not ok[n:].any() and np.isnan(tz[n:]).all()


def _true_depth_at_ref(res, camera_ref, true_depth):  # noqa: ANN001, ANN202
    td = np.asarray(true_depth, dtype=float)
    uv = camera_ref.project(res.points_cam)
    fin = np.isfinite(uv).all(axis=1)
    uvr = np.rint(np.where(fin[:, None], uv, -1.0)).astype(np.int64)
    u, v = uvr[:, 0], uvr[:, 1]
    ok = fin & (u >= 0) & (v >= 0) & (u < td.shape[1]) & (v < td.shape[0])
    tz = np.full(len(uv), np.nan)
    tz[ok] = td[v[ok], u[ok]]
    return tz, ok & np.isfinite(tz)


@pytest.mark.parametrize("dist", [(0.0, 0.0, 0.0, 0.0), (-0.1, 0.02, 0.001, 0.002)])
def test_true_depth_at_equals_the_projection_formulation(dist: tuple) -> None:
    rng = np.random.default_rng(4)
    cam = Camera(64, 48, 50.0, 52.0, 31.5, 23.5, dist)
    td = rng.uniform(20, 30, (48, 64))
    td[rng.random((48, 64)) < 0.05] = np.nan
    p = np.column_stack([rng.normal(0, 15, 3000), rng.normal(0, 12, 3000), rng.uniform(-5, 40, 3000)])
    p[:5, 2] = 0.0  # on the camera plane
    res = SimpleNamespace(points_cam=p)
    tz, ok = true_depth_at(res, cam, td)
    tz_r, ok_r = _true_depth_at_ref(res, cam, td)
    assert np.array_equal(ok, ok_r) and np.array_equal(tz, tz_r, equal_nan=True)
    assert 0 < ok.sum() < len(p)


# --- the shared error of a pair's points ---------------------------------------------------
def _shared_ref(res, C, wTc_a, wTc_b, relative):  # noqa: ANN001, ANN202
    k = 6 * int(res.ref)
    T = np.asarray(wTc_b if res.ref else wTc_a, dtype=float)
    R = T[:3, :3]
    A = np.zeros((6, 3))
    A[:3, 0] = -R[1, :]
    A[:3, 1] = R[0, :]
    A[3:, 2] = R[2, :]
    M = A.T @ C[k:k + 6, k:k + 6] @ A
    X = res.cloud.xyz
    dx, dy = X[:, 0] - T[0, 3], X[:, 1] - T[1, 3]
    var = ((M[0, 0] * dx + 2.0 * M[0, 1] * dy + 2.0 * M[0, 2]) * dx
           + (M[1, 1] * dy + 2.0 * M[1, 2]) * dy + M[2, 2])
    cam = np.sqrt(np.maximum(var, 0.0))
    z = res.depth
    rel2 = np.maximum(np.square(res.sigma_z) - np.square(res.sigma_z_disparity), 0.0) \
        if relative else np.zeros_like(z)
    up = np.abs(res.points_cam @ T[2, :3]) / z
    return np.sqrt(rel2 * up * up + cam * cam)


@pytest.mark.parametrize("relative", [True, False])
@pytest.mark.parametrize("ref", [0, 1])
def test_pair_shared_sigma_equals_the_direct_formulas(relative: bool, ref: int) -> None:
    from lorna_geo.core.poses import nadir_wTc
    from lorna_geo.sfm.shared_error import pair_shared_sigma

    rng = np.random.default_rng(8 + ref)
    n = 5000
    wTc_a, wTc_b = nadir_wTc((0.0, 0.0, 30.0), 0.2), nadir_wTc((12.0, 1.0, 30.5), 0.25)
    T = wTc_b if ref else wTc_a
    p_cam = np.column_stack([rng.uniform(-20, 20, n), rng.uniform(-15, 15, n), rng.uniform(27, 33, n)])
    xyz = p_cam @ T[:3, :3].T + T[:3, 3]
    sd = p_cam[:, 2] ** 2 / (400.0 * 12.0) * 0.5
    sz = np.hypot(sd, rng.uniform(0.0, 0.5, n))
    sz[:50] = sd[:50] * 0.5  # σ_z under σ_zd: the relative part clips at 0
    B = rng.normal(size=(12, 12))
    C = B @ B.T * 1e-4
    res = SimpleNamespace(ref=ref, depth=p_cam[:, 2].copy(), sigma_z=sz, sigma_z_disparity=sd,
                          points_cam=p_cam, cloud=SimpleNamespace(xyz=xyz))
    copies = [a.copy() for a in (sz, sd, p_cam, xyz)]
    got = pair_shared_sigma(res, C, wTc_a, wTc_b, relative=relative)
    assert np.array_equal(got, _shared_ref(res, C, wTc_a, wTc_b, relative))
    assert all(np.array_equal(a, c) for a, c in zip((sz, sd, p_cam, xyz), copies, strict=True))
    assert got.min() > 0 and np.ptp(got) > 0
