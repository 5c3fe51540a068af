"""Feature tracks: which frame saw which track where."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


@dataclass(frozen=True, eq=False)
class Tracks:
    """Observations of tracks (3-D points) in frames, one row per observation.

    frame_idx: (M,) int, index of the frame (into the poses/cameras of a bundle adjustment).
    track_idx: (M,) int, index of the track (into the points, 0 … J-1).
    uv: (M, 2) float64, pixel coordinates (OpenCV convention, distorted as measured).
    """

    frame_idx: I64
    track_idx: I64
    uv: F64

    def __post_init__(self) -> None:
        f = np.ascontiguousarray(self.frame_idx, dtype=np.int64).reshape(-1)
        t = np.ascontiguousarray(self.track_idx, dtype=np.int64).reshape(-1)
        uv = np.ascontiguousarray(self.uv, dtype=np.float64)
        m = f.shape[0]
        if t.shape != (m,):
            raise ValueError(f"Tracks.track_idx must have shape ({m},), got {t.shape}")
        if uv.shape != (m, 2):
            raise ValueError(f"Tracks.uv must have shape ({m}, 2), got {uv.shape}")
        if m and (f.min() < 0 or t.min() < 0):
            raise ValueError("Tracks.frame_idx and track_idx must be >= 0")
        if not np.isfinite(uv).all():
            raise ValueError("Tracks.uv must be finite")
        object.__setattr__(self, "frame_idx", f)
        object.__setattr__(self, "track_idx", t)
        object.__setattr__(self, "uv", uv)

    def __len__(self) -> int:
        return int(self.frame_idx.shape[0])

    @classmethod
    def from_arrays(cls, frame_idx: ArrayLike, track_idx: ArrayLike, uv: ArrayLike) -> Tracks:
        return cls(np.asarray(frame_idx), np.asarray(track_idx), np.asarray(uv, dtype=float))

    @classmethod
    def empty(cls) -> Tracks:
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)))

    @property
    def n_tracks(self) -> int:
        """J = 1 + the largest track index (0 when empty)."""
        return int(self.track_idx.max()) + 1 if len(self) else 0

    @property
    def n_frames(self) -> int:
        """1 + the largest frame index (0 when empty)."""
        return int(self.frame_idx.max()) + 1 if len(self) else 0

    def track_lengths(self, n_tracks: int | None = None) -> I64:
        """(J,) number of observations of each track."""
        n = self.n_tracks if n_tracks is None else n_tracks
        return np.bincount(self.track_idx, minlength=n).astype(np.int64)

    def select(self, mask: ArrayLike) -> Tracks:
        """Subset of the observations by boolean mask or index array."""
        m = np.asarray(mask)
        return Tracks(self.frame_idx[m], self.track_idx[m], self.uv[m])

    def by_track(self) -> list[I64]:
        """For each track j, the row indices of its observations (sorted by frame)."""
        order = np.lexsort((self.frame_idx, self.track_idx))
        counts = self.track_lengths()
        return list(np.split(order, np.cumsum(counts)[:-1])) if len(self) else []

    @staticmethod
    def concatenate(parts: list[Tracks]) -> Tracks:
        if not parts:
            return Tracks.empty()
        return Tracks(np.concatenate([p.frame_idx for p in parts]),
                      np.concatenate([p.track_idx for p in parts]),
                      np.concatenate([p.uv for p in parts]))
