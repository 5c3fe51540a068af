"""Camera trajectories for the simulator and the pose-prior drift model (DESIGN §9).

Every trajectory is a list of ``(timestamp s, wTc (4, 4))`` of a nadir camera
(``core.poses.nadir_wTc``), positions ENU in metres, ``yaw`` in radians about world +z
(0 = image x towards east). Altitudes are world z.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lorna_geo.core.poses import nadir_wTc, rot_z

F64 = NDArray[np.float64]
Trajectory = list[tuple[float, F64]]


def _check(n_frames: int, fps: float) -> None:
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")


def cruise(start_xy: ArrayLike, heading_deg: float, altitude_m: float, speed_mps: float,
           n_frames: int, fps: float, yaw: float | None = None, t0: float = 0.0) -> Trajectory:
    """Straight line from ``start_xy`` along ``heading_deg`` (from east, counter-clockwise)
    at constant altitude and speed; camera yaw = heading unless ``yaw`` is given."""
    _check(n_frames, fps)
    h = math.radians(heading_deg)
    direction = np.array([math.cos(h), math.sin(h)])
    p0 = np.asarray(start_xy, dtype=float).reshape(2)
    yw = h if yaw is None else yaw
    out: Trajectory = []
    for k in range(n_frames):
        t = k / fps
        xy = p0 + direction * speed_mps * t
        out.append((t0 + t, nadir_wTc([xy[0], xy[1], altitude_m], yw)))
    return out


def _path_poses(waypoints: Sequence[ArrayLike], speed_mps: float, fps: float,
                n_frames: int | None, t0: float, yaw: float | None) -> Trajectory:
    """Frames at constant speed along a polyline of 3-D waypoints; yaw follows the segment
    heading unless fixed; ``n_frames`` caps the count (None = whole path)."""
    wp = np.asarray(waypoints, dtype=float).reshape(-1, 3)
    seg = np.diff(wp, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    step = speed_mps / fps
    n_total = int(math.floor(cum[-1] / step + 1e-9)) + 1
    n = n_total if n_frames is None else min(n_frames, n_total)
    out: Trajectory = []
    for k in range(n):
        s = k * step
        i = min(int(np.searchsorted(cum, s, side="right")) - 1, len(seg) - 1)
        a = (s - cum[i]) / seg_len[i] if seg_len[i] > 0 else 0.0
        p = wp[i] + a * seg[i]
        yw = math.atan2(seg[i, 1], seg[i, 0]) if yaw is None else yaw
        out.append((t0 + k / fps, nadir_wTc(p, yw)))
    return out


def lawnmower(center_xy: ArrayLike, width_m: float, height_m: float, spacing_m: float,
              altitude_m: float, speed_mps: float, fps: float, n_frames: int | None = None,
              yaw: float | None = 0.0, t0: float = 0.0) -> Trajectory:
    """Boustrophedon survey of a ``width_m`` × ``height_m`` rectangle centred on
    ``center_xy``: lanes along x, ``spacing_m`` apart in y. Yaw fixed (default 0, so the
    image axes stay aligned with the lanes); None = follow the path."""
    _check(n_frames or 1, fps)
    if spacing_m <= 0:
        raise ValueError(f"spacing_m must be positive, got {spacing_m}")
    cx, cy = np.asarray(center_xy, dtype=float).reshape(2)
    n_lanes = max(1, int(math.floor(height_m / spacing_m + 1e-9)) + 1)
    ys = cy - height_m / 2 + np.arange(n_lanes) * spacing_m
    wps = []
    for i, y in enumerate(ys):
        xa, xb = cx - width_m / 2, cx + width_m / 2
        if i % 2:
            xa, xb = xb, xa
        wps += [(xa, y, altitude_m), (xb, y, altitude_m)]
    return _path_poses(wps, speed_mps, fps, n_frames, t0, yaw)


def descent(xy: ArrayLike, start_alt_m: float, end_alt_m: float, n_frames: int, fps: float,
            yaw: float = 0.0, lateral_drift_mps: ArrayLike = (0.0, 0.0), t0: float = 0.0) -> Trajectory:
    """Vertical descent over ``xy`` from ``start_alt_m`` to ``end_alt_m`` (n_frames evenly
    spaced in altitude, i.e. constant rate), with an optional constant lateral drift."""
    _check(n_frames, fps)
    p = np.asarray(xy, dtype=float).reshape(2)
    v = np.asarray(lateral_drift_mps, dtype=float).reshape(2)
    zs = np.linspace(start_alt_m, end_alt_m, n_frames)
    out: Trajectory = []
    for k, z in enumerate(zs):
        t = k / fps
        q = p + v * t
        out.append((t0 + t, nadir_wTc([q[0], q[1], z], yaw)))
    return out


def hover(position: ArrayLike, n_frames: int, fps: float, yaw: float = 0.0,
          jitter_m: float = 0.0, rng: np.random.Generator | None = None, t0: float = 0.0) -> Trajectory:
    """Hover at ``position`` (x, y, z); with ``jitter_m`` > 0 and a generator, each frame
    is displaced by N(0, jitter_m²) per axis (station-keeping error)."""
    _check(n_frames, fps)
    p = np.asarray(position, dtype=float).reshape(3)
    out: Trajectory = []
    for k in range(n_frames):
        q = p + (rng.normal(0.0, jitter_m, 3) if (rng is not None and jitter_m > 0) else 0.0)
        out.append((t0 + k / fps, nadir_wTc(q, yaw)))
    return out


def drift_priors(true_wTcs: Sequence[F64], rng: np.random.Generator, pos_walk_m: float,
                 yaw_walk_deg: float, initial_pos_m: float = 0.0,
                 initial_yaw_deg: float = 0.0) -> list[F64]:
    """Pose priors with the drift of a dead-reckoning estimator: a random walk in position
    (per-frame step N(0, pos_walk_m²) per axis) and in yaw (per-frame step
    N(0, yaw_walk_deg²)), starting from an initial error N(0, initial_*²). The yaw error
    rotates the camera about world +z; roll and pitch stay true (gravity-aligned IMU)."""
    e_p = rng.normal(0.0, initial_pos_m, 3) if initial_pos_m > 0 else np.zeros(3)
    e_y = math.radians(rng.normal(0.0, initial_yaw_deg)) if initial_yaw_deg > 0 else 0.0
    out: list[F64] = []
    for k, T in enumerate(true_wTcs):
        if k > 0:
            if pos_walk_m > 0:
                e_p = e_p + rng.normal(0.0, pos_walk_m, 3)
            if yaw_walk_deg > 0:
                e_y += math.radians(rng.normal(0.0, yaw_walk_deg))
        P = np.array(T, dtype=float, copy=True)
        P[:3, :3] = rot_z(e_y) @ P[:3, :3]
        P[:3, 3] = P[:3, 3] + e_p
        out.append(P)
    return out
