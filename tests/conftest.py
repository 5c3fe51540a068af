"""Shared fixtures: seeded generators and the location of ../shared/data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


def shared_data(name: str) -> Path:
    """Path of a folder of ../shared/data; skips the test with a reason when absent."""
    p = SHARED_DATA / name
    if not p.is_dir():
        pytest.skip(f"real data folder {p} is absent (see ../shared/data/README.md)")
    return p


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
