"""Synthetic scenes with known truth for the sfm tests (no renderer needed)."""

from __future__ import annotations

import numpy as np

from lorna_geo.core.camera import Camera
from lorna_geo.core.poses import make_pose, so3_exp
from lorna_geo.sfm.ba import PosePrior
from lorna_geo.sfm.tracks import Tracks


def look_at(c: np.ndarray, target: np.ndarray, up: np.ndarray | None = None) -> np.ndarray:
    """wTc of an OpenCV camera at ``c`` looking at ``target``."""
    up = np.array([0.0, 0.0, 1.0]) if up is None else up
    z = target - c
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_pose(np.stack([x, y, z], 1), c)


def observe(points: np.ndarray, wTcs: list[np.ndarray], cams: list[Camera],
            rng: np.random.Generator, noise_px: float = 0.0, outlier_frac: float = 0.0) -> Tracks:
    fi, ti, uv = [], [], []
    for i, (T, cm) in enumerate(zip(wTcs, cams, strict=True)):
        pc = (points - T[:3, 3]) @ T[:3, :3]
        px = cm.project(pc)
        m = (pc[:, 2] > 0) & (px[:, 0] >= 0) & (px[:, 0] < cm.width) & (px[:, 1] >= 0) \
            & (px[:, 1] < cm.height)
        idx = np.flatnonzero(m)
        fi.append(np.full(idx.size, i))
        ti.append(idx)
        uv.append(px[idx] + rng.normal(0, noise_px, (idx.size, 2)) if noise_px else px[idx])
    uv_all = np.concatenate(uv)
    if outlier_frac:
        o = rng.random(len(uv_all)) < outlier_frac
        uv_all[o] += rng.uniform(-40, 40, (int(o.sum()), 2))
    return Tracks.from_arrays(np.concatenate(fi), np.concatenate(ti), uv_all)


def perturbed_priors(wTcs: list[np.ndarray], rng: np.random.Generator, sigma_pos: float,
                     sigma_rot_deg: float) -> list[PosePrior]:
    out = []
    for T in wTcs:
        dR = so3_exp(rng.normal(0, np.radians(sigma_rot_deg), 3))
        dt = rng.normal(0, sigma_pos, 3)
        out.append(PosePrior(make_pose(T[:3, :3] @ dR, T[:3, 3] + dt),
                             np.full(3, np.radians(sigma_rot_deg)), np.full(3, sigma_pos)))
    return out


def orbit_scene(rng: np.random.Generator, n: int = 8) -> tuple[np.ndarray, list[np.ndarray], list[Camera]]:
    """Points in a 4 m box seen from an arc of oblique cameras with two intrinsics."""
    pts = rng.uniform([-2, -2, -1], [2, 2, 1], (400, 3))
    cams = [Camera(640, 480, 500, 510, 320, 240),
            Camera(800, 600, 700, 700, 400, 300, (0.05, -0.01, 0.001, 0.0))]
    wTcs, cl = [], []
    for i in range(n):
        a = np.radians(-40 + 80 * i / (n - 1))
        c = np.array([8 * np.sin(a), -8 * np.cos(a), 2.0])
        wTcs.append(look_at(c, np.zeros(3)))
        cl.append(cams[i % 2])
    return pts, wTcs, cl


def relative_position_errors(est: list[np.ndarray], true: list[np.ndarray]) -> np.ndarray:
    """|Δc_est − Δc_true| between consecutive frames (m)."""
    d_e = np.array([est[i + 1][:3, 3] - est[i][:3, 3] for i in range(len(est) - 1)])
    d_t = np.array([true[i + 1][:3, 3] - true[i][:3, 3] for i in range(len(true) - 1)])
    return np.linalg.norm(d_e - d_t, axis=1)


def plane_texture(rng: np.random.Generator, size_px: int = 1200) -> np.ndarray:
    """Random multi-scale texture (uint8) for a ground plane."""
    import cv2

    acc = np.zeros((size_px, size_px), np.float32)
    for s in (1, 3, 9, 27):
        n = rng.random((size_px // s + 1, size_px // s + 1)).astype(np.float32)
        acc += cv2.resize(n, (size_px, size_px), interpolation=cv2.INTER_CUBIC)[:size_px, :size_px]
    acc = cv2.GaussianBlur(acc, (0, 0), 0.8)
    acc = (acc - acc.min()) / (acc.max() - acc.min())
    return (acc * 255).astype(np.uint8)


def render_plane(texture: np.ndarray, res_m: float, cam: Camera, wTc: np.ndarray,
                 plane_z: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Image (H, W) uint8 and depth (H, W) of the textured plane z = plane_z, the texture
    centred on the world origin with ``res_m`` metres per texel (ideal pinhole)."""
    import cv2

    n = texture.shape[0]
    x0 = -0.5 * n * res_m
    R, C = wTc[:3, :3], wTc[:3, 3] - np.array([0.0, 0.0, plane_z])
    M = np.array([[res_m, 0.0, x0], [0.0, res_m, x0], [0.0, 0.0, 1.0]])
    H = cam.K @ np.stack([R.T[:, 0], R.T[:, 1], -R.T @ C], axis=1) @ M
    img = cv2.warpPerspective(texture, H, (cam.width, cam.height), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT)
    rays = cam.rays().reshape(-1, 3) @ R.T
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -C[2] / rays[:, 2]
    depth = np.where(t > 0, t, np.nan).reshape(cam.height, cam.width)
    return img, depth
