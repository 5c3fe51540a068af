"""Open3D at the map boundary: tensor clouds in (with filtering), clouds/meshes out."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from lorna_geo.core.errors import LornaError
from lorna_geo.core.pointcloud import PointCloud
from lorna_geo.map import MapConfig, MultiResMap
from lorna_geo.map.open3d_io import to_open3d, write_cloud_ply, write_mesh_ply

CFG = MapConfig(n_layers=3, finest_resolution_m=0.25, size_m=8.0)


def _plane(rng: np.random.Generator, n: int = 3000) -> PointCloud:
    xy = rng.uniform(-3.5, 3.5, (n, 2))
    z = 0.2 * xy[:, 0] + rng.normal(0, 0.02, n)
    return PointCloud(np.c_[xy, z], np.full(n, 0.02), rng.choice([0.1, 0.4], n))


def test_tensor_cloud_equals_our_cloud(rng: np.random.Generator) -> None:
    cloud = _plane(rng)
    a, b = MultiResMap(CFG), MultiResMap(CFG)
    sa = a.fuse(cloud, timestamp=1.0)
    sb = b.fuse(to_open3d(cloud), timestamp=1.0)
    assert sa == sb and sa.accepted == len(cloud)
    for name in ("_S", "_mu", "_var", "_n", "_t"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_tensor_cloud_defaults_and_legacy(rng: np.random.Generator) -> None:
    cloud = _plane(rng, 200)
    bare = o3d.t.geometry.PointCloud(o3d.core.Tensor(cloud.xyz.astype(np.float32)))
    m = MultiResMap(dataclasses.replace(CFG, default_sigma_m=0.07))
    st = m.fuse(bare)
    assert st.accepted == 200 and st.per_layer[-1] == 200  # footprint = finest resolution
    d = m.layer_state(-1)
    assert np.isclose(d["S"].max() / d["n"][d["S"] == d["S"].max()][0], 1 / 0.07 ** 2)
    legacy = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.xyz))
    assert MultiResMap(CFG).fuse(legacy).accepted == 200
    with pytest.raises(LornaError, match="cannot fuse a ndarray"):
        MultiResMap(CFG).fuse(cloud.xyz)
    wrong = to_open3d(cloud)
    wrong.point["sigma"] = o3d.core.Tensor(np.ones((200, 2)))
    with pytest.raises(LornaError, match="'sigma'"):
        MultiResMap(CFG).fuse(wrong)


def test_voxel_and_outlier_filtering(rng: np.random.Generator) -> None:
    cloud = _plane(rng)
    xyz = np.vstack([cloud.xyz, [[0.0, 0.0, 25.0]], [[np.nan, 0.0, 0.0]]])
    sig = np.r_[cloud.sigma, 0.02, 0.02]
    fp = np.r_[cloud.footprint, 0.1, 0.1]
    pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor(xyz))
    pcd.point["sigma"] = o3d.core.Tensor(sig.reshape(-1, 1))
    pcd.point["footprint"] = o3d.core.Tensor(fp.reshape(-1, 1))
    m = MultiResMap(dataclasses.replace(CFG, outlier_nb_neighbors=20, outlier_std_ratio=3.0))
    st = m.fuse(pcd)
    assert st.rejected_invalid == 1  # the NaN point is passed on, rejected and counted
    assert st.filtered_open3d >= 1
    assert np.nanmax(m.layer_dem(-1).height) < 2.0  # the 25 m outlier never reached a cell
    v = MultiResMap(dataclasses.replace(CFG, voxel_size_m=0.5))
    sv = v.fuse(cloud)
    assert sv.filtered_open3d > 2000 and sv.accepted + sv.filtered_open3d == len(cloud)
    ref = MultiResMap(CFG)
    ref.fuse(cloud)
    # Voxel centroids move points by up to half a voxel: on the 0.2 slope ≤ 0.05 m.
    np.testing.assert_allclose(v.layer_dem(0).height, ref.layer_dem(0).height, atol=0.1)


def test_export_cloud_and_mesh(tmp_path: Path, rng: np.random.Generator) -> None:
    m = MultiResMap(CFG)
    m.fuse(_plane(rng))
    d = m.layer_dem(-1)
    pcd = m.export_cloud(-1)
    n_obs = int(d.observed.sum())
    assert len(pcd.point["positions"]) == n_obs
    assert pcd.point["colors"].shape == o3d.core.SizeVector([n_obs, 3])
    assert pcd.point["sigma"].shape == o3d.core.SizeVector([n_obs, 1])
    mesh = m.export_mesh(-1)
    n_known = int(np.isfinite(d.height).sum())
    assert len(mesh.vertex.positions) == n_known and len(mesh.triangle.indices) > 0
    tri = mesh.triangle.indices.numpy()
    v = mesh.vertex.positions.numpy()
    nz = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])[:, 2]
    assert np.all(nz > 0)  # counter-clockwise seen from above
    write_cloud_ply(tmp_path / "c.ply", pcd)
    write_mesh_ply(tmp_path / "m.ply", mesh)
    back = o3d.t.io.read_point_cloud(str(tmp_path / "c.ply"))
    np.testing.assert_allclose(back.point["positions"].numpy(), pcd.point["positions"].numpy())
    assert len(o3d.t.io.read_triangle_mesh(str(tmp_path / "m.ply")).triangle.indices) == len(tri)
    assert not list(tmp_path.glob(".*tmp*"))  # atomic writes leave no temporaries
