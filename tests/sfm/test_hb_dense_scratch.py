"""dense_pair with reused working arrays (DenseScratch, one per worker of the global pass)
gives what it gives without them, bit for bit, pair after pair of different sizes: the
results never live in the scratch."""

from __future__ import annotations

import numpy as np

from lorna_geo.core.camera import Camera
from lorna_geo.core.poses import make_pose, nadir_wTc, so3_exp
from lorna_geo.sfm.config import DenseConfig
from lorna_geo.sfm.dense import DenseScratch, dense_pair, depth_errors
from tests.sfm.synth import plane_texture, render_plane

CAM = Camera(320, 240, 260.0, 260.0, 159.5, 119.5)
FIELDS = ("points_cam", "depth", "sigma_z", "sigma_z_disparity", "disparity")


def _same(a, b) -> bool:  # noqa: ANN001 - two DenseResults
    arrays = [(getattr(a, f), getattr(b, f)) for f in FIELDS]
    arrays += [(getattr(a.cloud, f), getattr(b.cloud, f)) for f in ("xyz", "sigma", "footprint", "colour")]
    return all(x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()
               for x, y in arrays) and (a.ref, a.baseline_m, a.focal_px, a.n_candidates) == \
        (b.ref, b.baseline_m, b.focal_px, b.n_candidates)


def test_a_reused_scratch_gives_the_same_pairs() -> None:
    tex = plane_texture(np.random.default_rng(7))
    A = nadir_wTc([0.0, 0.0, 10.0], yaw=0.1)
    sc = DenseScratch()
    pairs = [((1.0, 0.0, 0.0), DenseConfig(num_disparities=64), None),
             ((0.0, -0.9, 0.1), DenseConfig(num_disparities=64), (0.004, 2e-4)),  # vertical
             ((0.7, 0.7, 0.0), DenseConfig(num_disparities=64, downscale=2.0,
                                            band_prepass_margin_px=8.0), (0.002, 1e-4)),
             ((1.2, 0.1, 0.0), DenseConfig(num_disparities=64), None)]  # smaller after larger
    held = []
    for offset, cfg, sig in pairs:
        B = make_pose(A[:3, :3] @ so3_exp([0.01, -0.02, 0.03]), A[:3, 3] + np.array(offset))
        ia, da = render_plane(tex, 0.05, CAM, A)
        ib, db = render_plane(tex, 0.05, CAM, B)
        fresh = dense_pair(ia, ib, CAM, CAM, A, B, cfg, depth_range_m=(8.0, 12.0),
                           pose_sigmas=sig)
        reused = dense_pair(ia, ib, CAM, CAM, A, B, cfg, depth_range_m=(8.0, 12.0),
                            pose_sigmas=sig, scratch=sc)
        assert _same(fresh, reused)
        # and it is a real pair: depth within its σ of the truth
        err, s = depth_errors(reused, CAM, da if reused.ref == 0 else db)
        assert len(err) > 0.3 * CAM.width * CAM.height
        assert np.median(np.abs(err)) < 1.5 * np.median(s)
        held.append((fresh, reused))
    # the earlier results are untouched by the later pairs' use of the scratch
    for fresh, reused in held:
        assert _same(fresh, reused)
    # a buffer too small for the next request is replaced, one big enough is reused
    a = sc.get("probe", (4, 3), np.float64)
    assert sc.get("probe", (2, 3), np.float64).base is a.base
    assert sc.get("probe", (5, 3), np.float64).shape == (5, 3)
