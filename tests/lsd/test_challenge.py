"""The 2015 JPL/UIUC challenge sets: our detector beside pydem's published scores."""

from __future__ import annotations

import numpy as np
import pytest

from lorna_geo.bench.lsd import PYDEM, challenge_safe
from lorna_geo.lsd import challenge as ch
from lorna_geo.lsd.scoring import challenge_scores
from tests.conftest import shared_data


@pytest.mark.realdata
@pytest.mark.parametrize("name", sorted(PYDEM))
def test_beats_pydem_and_reaches_096(name):
    folder = shared_data("jpl_hazard_2015") / name
    raw = next(folder.glob("*.raw"))
    truth = ch.read_truth(ch.find_truth(raw))
    assert truth.shape == (1000, 1000) and not truth[:21].any() and not truth[:, -21:].any()
    safe = challenge_safe(raw)
    s = challenge_scores(safe, truth)
    p = PYDEM[name]
    f1_pydem = 2 * p["safe_precision"] * p["safe_recall"] / (p["safe_precision"] + p["safe_recall"])
    assert s["accuracy"] >= 0.96
    assert s["accuracy"] > p["accuracy"]
    assert s["safe_f1"] > f1_pydem


def test_pgm_round_trip_and_imagej_header(tmp_path):
    img = (np.arange(12).reshape(3, 4) * 20).astype(np.uint8)
    ch.write_pgm(tmp_path / "a.pgm", img)
    assert np.array_equal(ch.read_pgm(tmp_path / "a.pgm"), img)
    (tmp_path / "b.pgm").write_bytes(b"P5\n# Written by ImageJ PNM Writer\n4 3\n255\n" + img.tobytes())
    assert np.array_equal(ch.read_pgm(tmp_path / "b.pgm"), img)


def test_raw_orientation(tmp_path):
    a = np.zeros((6, 6), ">f4")
    a[0, 5] = 1.0  # image row 0 = north, column 5 = east
    (tmp_path / "x_dem.raw").write_bytes(a.tobytes())
    dem = ch.load_challenge_dem(tmp_path / "x_dem.raw", 0.2)
    i, j = np.unravel_index(np.argmax(dem.height), dem.shape)
    x, y = dem.x0 + (j + 0.5) * 0.2, dem.y0 + (i + 0.5) * 0.2
    assert x > 0 and y > 0


def test_non_square_raw_is_an_error(tmp_path):
    from lorna_geo.core.errors import DatasetError

    (tmp_path / "bad.raw").write_bytes(np.zeros(10, ">f4").tobytes())
    with pytest.raises(DatasetError, match="square"):
        ch.load_challenge_dem(tmp_path / "bad.raw")
