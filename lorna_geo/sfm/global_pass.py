"""The keyframe SfM's global pass (:meth:`lorna_geo.sfm.pipeline.KeyframeSfM.finalize`): a
bundle adjustment over every keyframe of the run, then the dense cloud of every planned
pair from those poses, two pairs at a time. Also the shared error every pair's cloud
carries (the online pairs' too)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from numpy.typing import NDArray

from lorna_geo.core.camera import Camera
from lorna_geo.core.progress import ProgressFn, null_progress
from lorna_geo.sfm.ba import bundle_adjust, relative_pose_sigmas
from lorna_geo.sfm.config import BAConfig, DenseConfig, SfmConfig
from lorna_geo.sfm.dense import DegeneratePairError, DenseResult, DenseScratch, dense_pair
from lorna_geo.sfm.priors import WindowPriors, range_observations
from lorna_geo.sfm.records import GlobalResult, Keyframe, PairPlan
from lorna_geo.sfm.shared_error import pair_shared_sigma
from lorna_geo.sfm.tracks import Tracks

F64 = NDArray[np.float64]


def share_error(d: DenseResult, joint_cov: F64, wTc_a: F64, wTc_b: F64,
                cfg: DenseConfig) -> None:
    """Give ``d``'s cloud the error its points share (the pair's poses: the map keeps
    it apart from the per-point noise, ``PointCloud.sigma_common``)."""
    shared = pair_shared_sigma(d, joint_cov, wTc_a, wTc_b,
                               relative=cfg.sigma_model == "disparity")
    if shared is not None:
        d.cloud = d.cloud.with_sigma_common(shared)


def global_pass(camera: Camera, cfg: SfmConfig, ba_cfg: BAConfig, kfs: list[Keyframe],
                pair_plans: list[PairPlan], priors: WindowPriors, outlier_rounds: int,
                dense: bool = True, progress: ProgressFn = null_progress,
                on_cloud: Callable[[int, DenseResult], None] | None = None) -> GlobalResult:
    """Bundle-adjust the keyframes ``kfs`` (the run's, in order) together and, with
    ``dense``, make the dense cloud of every plan of ``pair_plans`` whose keyframes are
    among them. ``outlier_rounds``: the solve's rounds of removing observations.
    ``on_cloud(index, result)``: called with each cloud as it is done (in plan order, on
    the calling thread, the shared error set), while the workers make the next ones."""
    t0 = time.perf_counter()
    out = GlobalResult({k.index: k.wTc for k in kfs}, None)
    if len(kfs) < 2:
        out.reasons.append(f"global BA needs two keyframes, have {len(kfs)}")
        return out
    pos = {k.index: i for i, k in enumerate(kfs)}
    obs_f = np.concatenate([np.full(k.ids.size, i) for i, k in enumerate(kfs)])
    obs_id = np.concatenate([k.ids for k in kfs])
    obs_uv = np.concatenate([k.uv for k in kfs]).astype(float)
    _, tidx, counts = np.unique(obs_id, return_inverse=True, return_counts=True)
    keep = counts[tidx] >= 2
    kept_ids, tidx = np.unique(obs_id[keep], return_inverse=True)
    tracks = Tracks(obs_f[keep], tidx, obs_uv[keep])
    plans = [p for p in pair_plans if p.index in pos and p.pair_index in pos]
    pairs = [(pos[p.index], pos[p.pair_index]) for p in plans] if dense else []
    ba = bundle_adjust(camera, [priors.prior(k.prior, k.index, i == 0) for i, k in enumerate(kfs)],
                       tracks, None, ba_cfg, wTc_init=[k.wTc for k in kfs],
                       motion=priors.motion([(k.index, k.prior) for k in kfs]),
                       ranges=range_observations(kfs, kept_ids), outlier_rounds=outlier_rounds)
    out.ba = ba
    out.wTc = {k.index: T for k, T in zip(kfs, ba.wTc, strict=True)}
    out.seconds["ba"] = time.perf_counter() - t0
    if not dense:
        return out
    td = time.perf_counter()
    jobs = []
    for p, (i, j) in zip(plans, pairs, strict=True):
        C = ba.joint_marginal(i, j)
        sig = relative_pose_sigmas(C, ba.wTc[i], ba.wTc[j]) if np.isfinite(C).all() else None
        jobs.append((p, i, j, C, sig))

    # each worker reuses its own working arrays from pair to pair (freed with the pool)
    local = threading.local()

    def one(job: tuple) -> DenseResult | DegeneratePairError:
        p, i, j, _, sig = job
        sc = getattr(local, "scratch", None)
        if sc is None:
            sc = local.scratch = DenseScratch()
        try:
            return dense_pair(kfs[i].image, kfs[j].image, camera, camera, ba.wTc[i],
                              ba.wTc[j], cfg.dense, depth_range_m=p.depth_range_m,
                              timestamp=p.timestamp, pose_sigmas=sig, scratch=sc)
        except DegeneratePairError as e:
            return e

    # two pairs at a time: SGBM and the numpy work round it release the GIL; the
    # results are taken in plan order, so the clouds are the same, in the same order
    with ThreadPoolExecutor(max_workers=2, thread_name_prefix="dense") as ex:
        for n, (job, d) in enumerate(zip(jobs, ex.map(one, jobs), strict=True)):
            p, i, j, C, _ = job
            if isinstance(d, DegeneratePairError):
                out.reasons.append(f"keyframe {p.index}: pair degenerate: {d}")
            else:
                share_error(d, C, ba.wTc[i], ba.wTc[j], cfg.dense)
                out.clouds.append((p.index, d))
                if on_cloud is not None:
                    on_cloud(p.index, d)
            progress(n + 1, len(plans), f"dense {p.index}-{p.pair_index}")
    out.seconds["dense"] = time.perf_counter() - td
    return out
