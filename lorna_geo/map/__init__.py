"""map stage (DESIGN §6): rolling multi-resolution elevation map of OMG cells."""

from lorna_geo.map.config import MapConfig
from lorna_geo.map.multires import FuseStats, MultiResMap

__all__ = ["FuseStats", "MapConfig", "MultiResMap"]
