"""One sparse reconstruction, from either pipeline, in our conventions — and its COLMAP
model form (cameras / images / points3D, text and binary) so both open in the COLMAP GUI.

COLMAP stores ``cam_from_world`` (= our ``cTw``); we store ``wTc``. The camera model is
PINHOLE (fx, fy, cx, cy), or OPENCV (the same and k1, k2, p1, p2) for a camera with a
lens; pixel coordinates in COLMAP's convention (origin at the corner of the top-left
pixel) = ours + 0.5 — converted on the way in and out.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from lorna_geo.core.camera import Camera
from lorna_geo.core.extras import lazy
from lorna_geo.core.poses import inverse

# imported at first use: pycolmap is the optional extra 'colmap' (no aarch64 Linux wheel)
pycolmap = lazy("pycolmap", "a COLMAP model (pycolmap)", "colmap")

F64 = NDArray[np.float64]
COLMAP_PIXEL_OFFSET = 0.5


@dataclass(eq=False)
class SfmRun:
    """A reconstruction of a list of images.

    images: all input image names, in dataset order. wTc: name → (4, 4) for the
    registered ones. points: (J, 3) world; colors (J, 3) uint8. obs_image/obs_point/obs_uv:
    (M,) image index (into ``images``), (M,) point index, (M, 2) pixel (our convention).
    seconds: wall time of the whole run; stages: per stage. notes: what went wrong or was
    skipped (unregistered images, failed stages), for the report.
    """

    name: str
    camera: Camera
    images: list[str]
    wTc: dict[str, F64]
    points: F64 = field(default_factory=lambda: np.zeros((0, 3)))
    colors: NDArray[np.uint8] | None = None
    obs_image: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    obs_point: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    obs_uv: F64 = field(default_factory=lambda: np.zeros((0, 2)))
    seconds: float = 0.0
    stages: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    prior_wTc: list[F64] | None = None
    yaw_check: dict[str, object] = field(default_factory=dict)  # gauge of the prior-yaw check
    unregistered_reasons: dict[str, str] = field(default_factory=dict)  # image → why not
    incremental: dict[str, object] = field(default_factory=dict)  # the incremental start
    # the lens the BA calibrated (OursConfig.lens): f, k1, k2, nominal f, corner shift px
    lens: dict[str, float] = field(default_factory=dict)

    @property
    def registered(self) -> list[str]:
        return [n for n in self.images if n in self.wTc]

    @property
    def unregistered(self) -> list[str]:
        return [n for n in self.images if n not in self.wTc]

    def track_lengths(self) -> NDArray[np.int64]:
        return np.bincount(self.obs_point, minlength=len(self.points)).astype(np.int64)

    def reprojection_errors_px(self) -> F64:
        """(M,) per-observation reprojection error (px) of the camera (its lens included)."""
        err = np.full(len(self.obs_image), np.nan)
        for k, name in enumerate(self.images):
            if name not in self.wTc:
                continue
            m = np.flatnonzero(self.obs_image == k)
            if not m.size:
                continue
            T = self.wTc[name]
            p = (self.points[self.obs_point[m]] - T[:3, 3]) @ T[:3, :3]
            if self.camera.has_distortion:
                uv = self.camera.project(p)
            else:
                with np.errstate(divide="ignore", invalid="ignore"):
                    uv = np.stack([self.camera.fx * p[:, 0] / p[:, 2] + self.camera.cx,
                                   self.camera.fy * p[:, 1] / p[:, 2] + self.camera.cy], axis=1)
            e = np.linalg.norm(uv - self.obs_uv[m], axis=1)
            e[p[:, 2] <= 0] = np.inf
            err[m] = e
        return err

    def transformed(self, s: float, R: F64, t: F64) -> SfmRun:
        """A copy mapped by the similarity x ↦ s·R·x + t (poses keep unit scale)."""
        wTc = {}
        for n, T in self.wTc.items():
            U = np.eye(4)
            U[:3, :3] = R @ T[:3, :3]
            U[:3, 3] = s * R @ T[:3, 3] + t
            wTc[n] = U
        pts = s * self.points @ R.T + t if len(self.points) else self.points.copy()
        return SfmRun(self.name, self.camera, list(self.images), wTc, pts, self.colors,
                      self.obs_image, self.obs_point, self.obs_uv, self.seconds,
                      dict(self.stages), list(self.notes))


def to_reconstruction(run: SfmRun) -> pycolmap.Reconstruction:
    """The run as a pycolmap Reconstruction (one PINHOLE camera, OPENCV with a lens;
    trivial rigs/frames)."""
    rec = pycolmap.Reconstruction()
    c = run.camera
    pp = [c.fx, c.fy, c.cx + COLMAP_PIXEL_OFFSET, c.cy + COLMAP_PIXEL_OFFSET]
    cam = pycolmap.Camera(model="OPENCV", width=c.width, height=c.height,
                          params=[*pp, *c.dist], camera_id=1) if c.has_distortion else \
        pycolmap.Camera(model="PINHOLE", width=c.width, height=c.height, params=pp, camera_id=1)
    rec.add_camera_with_trivial_rig(cam)
    obs_rows: dict[int, NDArray[np.int64]] = {}
    for k, name in enumerate(run.images):
        if name not in run.wTc:
            continue
        m = np.flatnonzero(run.obs_image == k)
        obs_rows[k] = m
        img = pycolmap.Image(name=name, keypoints=run.obs_uv[m] + COLMAP_PIXEL_OFFSET,
                             camera_id=1, image_id=k + 1)
        cTw = inverse(run.wTc[name])
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(cTw[:3, :4]))
    valid = np.isfinite(run.points).all(axis=1)
    colors = run.colors if run.colors is not None else np.full((len(run.points), 3), 200, np.uint8)
    elems: dict[int, list[tuple[int, int]]] = {}
    for k, m in obs_rows.items():
        for idx2d, r in enumerate(m):
            j = int(run.obs_point[r])
            if valid[j]:
                elems.setdefault(j, []).append((k + 1, idx2d))
    for j, el in elems.items():
        if len(el) < 2:
            continue
        track = pycolmap.Track()
        for image_id, idx2d in el:
            track.add_element(image_id, idx2d)
        rec.add_point3D(run.points[j], track, colors[j].astype(np.uint8))
    return rec


def write_colmap_model(run: SfmRun, folder: str | Path, binary: bool = True) -> Path:
    """Write ``cameras/images/points3D`` (+ rigs/frames) as text, and as binary too."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rec = to_reconstruction(run)
    rec.write_text(str(folder))
    if binary:
        rec.write_binary(str(folder))
    return folder


def from_reconstruction(rec: pycolmap.Reconstruction, name: str, images: list[str],
                        camera: Camera) -> SfmRun:
    """A pycolmap Reconstruction → SfmRun over the dataset's ``images`` (unregistered
    images stay absent from ``wTc``)."""
    index = {n: k for k, n in enumerate(images)}
    wTc: dict[str, F64] = {}
    pid_to_j: dict[int, int] = {}
    pts, cols = [], []
    for pid, p in rec.points3D.items():
        pid_to_j[int(pid)] = len(pts)
        pts.append(np.asarray(p.xyz, float))
        cols.append(np.asarray(p.color, np.uint8))
    oi, op, ouv = [], [], []
    for _, img in rec.images.items():
        if img.name not in index or not img.has_pose:
            continue
        cTw = np.eye(4)
        cTw[:3, :4] = np.asarray(img.cam_from_world().matrix())
        wTc[img.name] = inverse(cTw)
        k = index[img.name]
        for p2 in img.points2D:
            if p2.has_point3D():
                oi.append(k)
                op.append(pid_to_j[int(p2.point3D_id)])
                ouv.append(np.asarray(p2.xy, float) - COLMAP_PIXEL_OFFSET)
    return SfmRun(
        name=name, camera=camera, images=list(images), wTc=wTc,
        points=np.array(pts).reshape(-1, 3),
        colors=np.array(cols, np.uint8).reshape(-1, 3),
        obs_image=np.array(oi, np.int64), obs_point=np.array(op, np.int64),
        obs_uv=np.array(ouv).reshape(-1, 2),
    )


def camera_from_colmap(cam: pycolmap.Camera, like: Camera) -> Camera:
    """A COLMAP camera (PINHOLE, SIMPLE_RADIAL, RADIAL or OPENCV) in our conventions;
    ``like``'s for any other model (its size and stereo rig are kept)."""
    p = [float(x) for x in cam.params]
    o = COLMAP_PIXEL_OFFSET
    model = cam.model.name
    if model == "PINHOLE":
        return Camera(like.width, like.height, p[0], p[1], p[2] - o, p[3] - o, stereo=like.stereo)
    if model in ("SIMPLE_RADIAL", "RADIAL"):
        k = (p[3], p[4] if model == "RADIAL" else 0.0, 0.0, 0.0)
        return Camera(like.width, like.height, p[0], p[0], p[1] - o, p[2] - o, k, like.stereo)
    if model == "OPENCV":
        return Camera(like.width, like.height, p[0], p[1], p[2] - o, p[3] - o,
                      (p[4], p[5], p[6], p[7]), like.stereo)
    return like


def read_colmap_model(folder: str | Path, name: str, images: list[str], camera: Camera) -> SfmRun:
    """Read a COLMAP model folder (text or binary) back into an SfmRun; its camera is the
    model's own where that is of the same size (:func:`camera_from_colmap`), else
    ``camera``."""
    rec = pycolmap.Reconstruction(str(folder))
    run = from_reconstruction(rec, name, images, camera)
    cams = list(rec.cameras.values())
    if len(cams) == 1 and (cams[0].width, cams[0].height) == (camera.width, camera.height):
        run.camera = camera_from_colmap(cams[0], camera)
    return run
