"""Plain-numpy core types shared by every stage: poses, cameras, point clouds with sigma,
DEMs, landing sites, strict config and atomic output."""

from lorna_geo.core.camera import Camera, StereoRig
from lorna_geo.core.dem import Dem
from lorna_geo.core.errors import ConfigError, DatasetError, LornaError
from lorna_geo.core.landing_site import LandingSite, load_sites, save_sites
from lorna_geo.core.pointcloud import PointCloud

__all__ = [
    "Camera", "StereoRig", "Dem", "ConfigError", "DatasetError", "LornaError",
    "LandingSite", "load_sites", "save_sites", "PointCloud",
]
