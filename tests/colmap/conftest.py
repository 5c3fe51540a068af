"""A small real fixture: 5 fountain-P11 images at 512 px with noisy priors, plus one image
of pure noise that no pipeline can register."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lorna_geo.dataset.contract import Frame, read_dataset, write_dataset
from lorna_geo.dataset.photos import PriorSigma, write_prior_sigmas
from lorna_geo.dataset.strecha import import_strecha
from tests.conftest import shared_data

NAMES = ["0003.jpg", "0004.jpg", "0005.jpg", "0006.jpg", "0007.jpg"]
NOISE = "9999.jpg"


@pytest.fixture(scope="module")
def fountain_small(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = shared_data("strecha_fountain_p11")
    out = tmp_path_factory.mktemp("fountain") / "ds"
    import_strecha(root, out, width=512, noise_pos_m=0.5, noise_rot_deg=2.0,
                   rng=np.random.default_rng(0), images=NAMES)
    return out


@pytest.fixture(scope="module")
def fountain_with_noise(fountain_small: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    ds = read_dataset(fountain_small)
    rng = np.random.default_rng(3)
    out = tmp_path_factory.mktemp("fountain_noise") / "ds"
    images = {f.image: (fountain_small / "images" / f.image).read_bytes() for f in ds.frames}
    images[NOISE] = rng.integers(0, 256, (ds.camera.height, ds.camera.width, 3), dtype=np.uint8)
    last = ds.frames[-1]
    T = last.wTc.copy()
    T[:3, 3] += [0.3, 0.0, 0.0]
    frames = [*ds.frames, Frame(NOISE, last.timestamp + 1.0, T)]
    true = [*ds.true_frames, Frame(NOISE, last.timestamp + 1.0, T)]
    write_dataset(out, ds.camera, frames, images, true_frames=true)
    write_prior_sigmas(out, {f.image: PriorSigma(np.full(3, np.radians(2.0)), np.full(3, 0.5))
                             for f in frames})
    return out
