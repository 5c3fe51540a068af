"""The dataset contract of DESIGN §4: reader, writer and importers."""

from lorna_geo.dataset.contract import (
    Dataset,
    Frame,
    read_camera_yaml,
    read_dataset,
    read_frames_csv,
    write_camera_yaml,
    write_dataset,
    write_frames_csv,
)

__all__ = [
    "Dataset", "Frame", "read_camera_yaml", "read_dataset", "read_frames_csv",
    "write_camera_yaml", "write_dataset", "write_frames_csv",
]
