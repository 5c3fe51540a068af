"""GTSfM-named metrics: pose AUC, pose errors, cloud distances, DEM gridding/differences."""

from __future__ import annotations

import numpy as np
import pytest

from lorna_geo.colmap.metrics import (
    cloud_distances,
    dem_difference,
    grid_dem,
    pose_auc,
    pose_metrics,
    summary,
)
from lorna_geo.core.poses import make_pose, so3_exp


def _poses(rng: np.random.Generator, n: int = 6) -> dict[str, np.ndarray]:
    return {f"{k}.jpg": make_pose(so3_exp(rng.normal(size=3)), rng.normal(size=3) * 5)
            for k in range(n)}


def test_pose_auc_bounds_and_known_value() -> None:
    assert pose_auc(np.zeros(10), (1.0, 5.0)) == pytest.approx([1.0, 1.0])
    assert pose_auc(np.full(4, 30.0), (1.0, 20.0)) == pytest.approx([0.0, 0.0])
    # one error at 0, one at inf: recall 0.5 at every threshold
    assert pose_auc(np.array([0.0, np.inf]), (2.0,))[0] == pytest.approx(0.5)
    # uniform errors 0..t: recall grows linearly → AUC ≈ 0.5
    e = np.linspace(0, 10, 10001)[1:]
    assert pose_auc(e, (10.0,))[0] == pytest.approx(0.5, abs=1e-3)


def test_pose_metrics_identity_and_perturbed(rng: np.random.Generator) -> None:
    ref = _poses(rng)
    names = list(ref)
    m = pose_metrics(ref, ref, names)
    assert m["rotation_angle_error_deg"]["max"] == pytest.approx(0.0, abs=1e-4)
    assert m["translation_error_distance"]["max"] == pytest.approx(0.0, abs=1e-9)
    assert m["pose_auc_@1_deg"] == pytest.approx(1.0)
    est = {n: T.copy() for n, T in ref.items()}
    est[names[0]][:3, 3] += [0.3, 0.0, 0.4]
    est[names[1]][:3, :3] = est[names[1]][:3, :3] @ so3_exp([0.0, 0.0, np.radians(2.0)])
    del est[names[2]]  # unregistered
    m = pose_metrics(est, ref, names)
    assert m["number_cameras"] == 5 and m["number_reference_cameras"] == 6
    assert m["translation_error_distance"]["max"] == pytest.approx(0.5)
    assert m["rotation_angle_error_deg"]["max"] == pytest.approx(2.0)
    assert m["per_camera"]["rotation_angle_error_deg"][2] is None
    # the 5 pairs with the missing camera count as failures
    assert m["pose_auc_@20_deg"] <= 10 / 15 + 1e-9


def test_cloud_distance_of_shifted_copy(rng: np.random.Generator) -> None:
    a = rng.uniform(0, 10, (5000, 3)) * [1, 1, 0]
    b = a + [0, 0, 0.2]
    d = cloud_distances(a, b)
    assert d["a_to_b_m"]["median"] == pytest.approx(0.2, abs=1e-6)
    assert d["chamfer_m"] == pytest.approx(0.2, abs=1e-6)
    assert cloud_distances(a[:0], b)["a_to_b_m"] == {"len": 0}


def test_grid_dem_and_difference(rng: np.random.Generator) -> None:
    xy = rng.uniform(0, 20, (20000, 2))
    z = 0.1 * xy[:, 0] + 2.0
    a = grid_dem(np.column_stack([xy, z]), 1.0)
    assert a.height.shape == (21, 21)
    xc, _ = a.cell_centers()
    ok = np.isfinite(a.height).any(axis=0)
    col = np.full(a.height.shape[1], np.nan)
    col[ok] = np.nanmedian(a.height[:, ok], axis=0)
    np.testing.assert_allclose(col[ok][:-1], 0.1 * xc[ok][:-1] + 2.0, atol=0.03)
    b = grid_dem(np.column_stack([xy, z - 0.5]), 1.0, a.x0, a.y0, a.shape)
    d, s = dem_difference(a, b)
    assert s["bias_median_m"] == pytest.approx(0.5, abs=1e-5)
    assert s["rmse_debiased_m"] < 1e-4
    assert np.isnan(d).sum() == np.isnan(a.height).sum()


def test_summary_ignores_non_finite() -> None:
    s = summary([1.0, np.nan, 3.0, np.inf])
    assert s["len"] == 2 and s["median"] == 2.0
    assert summary([]) == {"len": 0}
