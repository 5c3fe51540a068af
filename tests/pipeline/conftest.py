from __future__ import annotations

import dataclasses

import pytest

from lorna_geo.config import LornaConfig
from lorna_geo.pipeline.runner import quick_runner_config


@pytest.fixture(scope="session")
def quick_cfg() -> LornaConfig:
    return dataclasses.replace(LornaConfig(), runner=quick_runner_config())
