"""Pinhole camera with radial-tangential (Brown–Conrady, OpenCV order k1, k2, p1, p2)
distortion. Pixel coordinates: (u, v) with the origin at the centre of the top-left pixel,
as OpenCV. Points in the camera frame are OpenCV optical (x right, y down, z forward)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class StereoRig:
    """A rectified stereo pair: the right camera sits ``baseline_m`` metres along the left
    camera's +x axis (``right_dir = "+x"``) with the same intrinsics."""

    baseline_m: float
    right_dir: str = "+x"

    def __post_init__(self) -> None:
        if not (np.isfinite(self.baseline_m) and self.baseline_m > 0):
            raise ValueError(f"stereo.baseline_m must be a positive number, got {self.baseline_m}")
        if self.right_dir not in ("+x", "-x"):
            raise ValueError(f"stereo.right_dir must be '+x' or '-x', got {self.right_dir!r}")


@dataclass(frozen=True)
class Camera:
    """Intrinsics of one camera. ``dist`` = (k1, k2, p1, p2); all zero means ideal pinhole.

    Validated on construction: positive image size and focal lengths, principal point
    inside the image, finite distortion.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    stereo: StereoRig | None = field(default=None)

    def __post_init__(self) -> None:
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"camera size must be positive, got {self.width}x{self.height}")
        for name in ("fx", "fy"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"camera {name} must be a positive focal length in px, got {v}")
        if not (np.isfinite(self.cx) and -0.5 <= self.cx <= self.width - 0.5):
            raise ValueError(f"camera cx={self.cx} is outside the image width {self.width}")
        if not (np.isfinite(self.cy) and -0.5 <= self.cy <= self.height - 0.5):
            raise ValueError(f"camera cy={self.cy} is outside the image height {self.height}")
        d = tuple(float(x) for x in self.dist)
        if len(d) != 4 or not all(np.isfinite(d)):
            raise ValueError(f"camera dist must be 4 finite numbers (k1, k2, p1, p2), got {d}")
        object.__setattr__(self, "dist", d)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    @property
    def K(self) -> F64:
        """3×3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def has_distortion(self) -> bool:
        return any(x != 0.0 for x in self.dist)

    @property
    def focal_px(self) -> float:
        """Mean focal length (px), the f of the depth-uncertainty equations."""
        return 0.5 * (self.fx + self.fy)

    def scaled(self, s: float) -> Camera:
        """The same camera for an image resized by factor ``s`` (pixel-centre convention)."""
        w, h = max(1, round(self.width * s)), max(1, round(self.height * s))
        sx, sy = w / self.width, h / self.height
        return Camera(
            w, h, self.fx * sx, self.fy * sy,
            (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, self.dist, self.stereo,
        )

    # --- distortion on normalised coordinates -------------------------------------------
    def distort_normalized(self, xy: ArrayLike) -> F64:
        """Ideal normalised coordinates (N, 2) → distorted normalised coordinates."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        if not self.has_distortion:
            return xy.copy()
        k1, k2, p1, p2 = self.dist
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], axis=1)

    def undistort_normalized(self, xy_d: ArrayLike, iterations: int = 20) -> F64:
        """Distorted normalised coordinates (N, 2) → ideal ones (fixed-point, as OpenCV)."""
        xy_d = np.asarray(xy_d, dtype=float).reshape(-1, 2)
        if not self.has_distortion:
            return xy_d.copy()
        k1, k2, p1, p2 = self.dist
        x, y = xy_d[:, 0].copy(), xy_d[:, 1].copy()
        for _ in range(iterations):
            r2 = x * x + y * y
            radial = 1 + k1 * r2 + k2 * r2 * r2
            dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            x = (xy_d[:, 0] - dx) / radial
            y = (xy_d[:, 1] - dy) / radial
        return np.stack([x, y], axis=1)

    # --- projection ------------------------------------------------------------------------
    def project(self, p_c: ArrayLike) -> F64:
        """Points in the camera frame (N, 3), z > 0 → pixels (N, 2). Points with z ≤ 0
        project to NaN."""
        p = np.asarray(p_c, dtype=float).reshape(-1, 3)
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = p[:, :2] / z[:, None]
        xy[z <= 0] = np.nan
        xy = self.distort_normalized(xy)
        return np.stack([self.fx * xy[:, 0] + self.cx, self.fy * xy[:, 1] + self.cy], axis=1)

    def undistort_pixels(self, uv: ArrayLike) -> F64:
        """Distorted pixels (N, 2) → pixels of the ideal pinhole camera with the same K."""
        xy = self.pixels_to_normalized(uv)
        return np.stack([self.fx * xy[:, 0] + self.cx, self.fy * xy[:, 1] + self.cy], axis=1)

    def pixels_to_normalized(self, uv: ArrayLike) -> F64:
        """Pixels (N, 2) → ideal normalised image coordinates (N, 2) (distortion removed)."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        xy_d = np.stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy], axis=1)
        return self.undistort_normalized(xy_d)

    def backproject(self, uv: ArrayLike, depth: ArrayLike) -> F64:
        """Pixels (N, 2) with depth along the optical axis (N,) in metres → camera-frame
        points (N, 3)."""
        xy = self.pixels_to_normalized(uv)
        z = np.asarray(depth, dtype=float).reshape(-1)
        if z.shape[0] != xy.shape[0]:
            raise ValueError(f"backproject: {xy.shape[0]} pixels but {z.shape[0]} depths")
        return np.stack([xy[:, 0] * z, xy[:, 1] * z, z], axis=1)

    def rays(self) -> F64:
        """Unit-z ray directions (H, W, 3) in the camera frame for every pixel centre."""
        u, v = np.meshgrid(np.arange(self.width, dtype=float), np.arange(self.height, dtype=float))
        xy = self.pixels_to_normalized(np.stack([u.ravel(), v.ravel()], axis=1))
        d = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
        return d.reshape(self.height, self.width, 3)

    def depth_to_points(self, depth: ArrayLike) -> tuple[F64, NDArray[np.bool_]]:
        """Depth image (H, W) in metres → camera-frame points (M, 3) of the finite, positive
        pixels, and the (H, W) mask of those pixels."""
        d = np.asarray(depth, dtype=float)
        if d.shape != (self.height, self.width):
            raise ValueError(
                f"depth image is {d.shape[1]}x{d.shape[0]}, camera is {self.width}x{self.height}"
            )
        mask = np.isfinite(d) & (d > 0)
        pts = self.rays()[mask] * d[mask][:, None]
        return pts, mask

    def to_dict(self) -> dict[str, object]:
        out: dict[str, object] = {
            "model": "pinhole", "width": self.width, "height": self.height,
            "fx": float(self.fx), "fy": float(self.fy), "cx": float(self.cx), "cy": float(self.cy),
        }
        if self.has_distortion:
            out["dist"] = [float(x) for x in self.dist]
        if self.stereo is not None:
            out["stereo"] = {"baseline_m": float(self.stereo.baseline_m),
                             "right_dir": self.stereo.right_dir}
        return out

    @classmethod
    def from_dict(cls, d: dict[str, object]) -> Camera:
        """From the ``camera.yaml`` mapping; raises KeyError/ValueError naming the field."""
        known = {"model", "width", "height", "fx", "fy", "cx", "cy", "dist", "stereo"}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown field(s) {sorted(unknown)}; expected {sorted(known)}")
        model = d.get("model", "pinhole")
        if model != "pinhole":
            raise ValueError(f"field 'model': only 'pinhole' is supported, got {model!r}")
        vals: dict[str, float] = {}
        for k in ("width", "height", "fx", "fy", "cx", "cy"):
            if k not in d:
                raise KeyError(f"field '{k}' is missing")
            v = d[k]
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise ValueError(f"field '{k}' must be a number, got {v!r}")
            vals[k] = float(v)
        dist = d.get("dist", [0.0, 0.0, 0.0, 0.0])
        if not isinstance(dist, list | tuple) or len(dist) != 4:
            raise ValueError(f"field 'dist' must be a list [k1, k2, p1, p2], got {dist!r}")
        stereo = None
        if d.get("stereo") is not None:
            s = d["stereo"]
            if not isinstance(s, dict) or "baseline_m" not in s:
                raise ValueError("field 'stereo' must be a mapping with 'baseline_m'")
            stereo = StereoRig(float(s["baseline_m"]), str(s.get("right_dir", "+x")))
        return cls(int(vals["width"]), int(vals["height"]), vals["fx"], vals["fy"], vals["cx"],
                   vals["cy"], tuple(float(x) for x in dist), stereo)  # type: ignore[arg-type]
