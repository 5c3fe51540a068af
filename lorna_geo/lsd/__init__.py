"""lsd stage (DESIGN §7): hazard maps, landing map, ranked landing sites.

Public API: :func:`detect_sites` → :class:`Detection`; :func:`compute_hazards` →
:class:`Hazards`; :func:`release_work_arrays` (frees the per-thread work arrays hazard
computation keeps between calls); :func:`write_detection`; scoring in :mod:`lorna_geo.lsd.scoring`;
the JPL 2015 challenge formats in :mod:`lorna_geo.lsd.challenge`.
"""

from lorna_geo.lsd.config import LsdConfig
from lorna_geo.lsd.detect import Detection, choose_layer, detect_sites
from lorna_geo.lsd.hazards import Hazards, compute_hazards, release_work_arrays

__all__ = ["Detection", "Hazards", "LsdConfig", "choose_layer", "compute_hazards", "detect_sites",
           "release_work_arrays", "write_detection"]


def write_detection(run_dir, detection, dem=None):  # noqa: ANN001, ANN201 - thin re-export
    """See :func:`lorna_geo.lsd.output.write_detection` (imported lazily: matplotlib)."""
    from lorna_geo.lsd.output import write_detection as _w

    return _w(run_dir, detection, dem)
