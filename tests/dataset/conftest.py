from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lorna_geo.core.camera import Camera
from lorna_geo.core.dem import Dem
from lorna_geo.core.poses import make_pose, so3_exp
from lorna_geo.dataset.contract import Frame, write_dataset

CAM = Camera(64, 48, 50.0, 51.0, 31.5, 23.5, (0.01, 0.0, 0.0, 0.0))


def make_frames(rng: np.random.Generator, n: int = 4) -> list[Frame]:
    return [
        Frame(f"img_{k:03d}.png", 0.1 * k + 1e-7,
              make_pose(so3_exp(rng.normal(size=3)), rng.normal(size=3) * 50))
        for k in range(n)
    ]


@pytest.fixture
def small_dataset(tmp_path: Path, rng: np.random.Generator) -> Path:
    frames = make_frames(rng)
    images = {f.image: rng.integers(0, 256, (48, 64), dtype=np.uint8) for f in frames}
    dem = Dem(rng.normal(size=(10, 12)).astype(np.float32), -5, -6, 1.0,
              safe=rng.random((10, 12)) > 0.5)
    return write_dataset(tmp_path / "ds", CAM, frames, images, true_frames=frames,
                         true_depth={f.image: np.full((48, 64), 30, np.float32) for f in frames},
                         true_dem=dem)
