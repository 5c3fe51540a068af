"""Public drone surveys (OpenDroneMap sample sets, ≤ 30 photos, no gimbal attitude in
EXIF): import-photos + our SfM register at least as many photos as COLMAP less one, list
every photo they do not register with the reason, and — where a COLMAP model of the set
is at hand — sit within 1 m and 1° of COLMAP's cameras after Sim(3).

The photos come from ``tools/fetch_photosets.py`` into ``$LORNA_PHOTOSETS`` (default
/work/photosets); the tests skip with the reason without them. A COLMAP model of a set
(``<set>/colmap_model``, e.g. copied from ``lorna-geo compare-colmap``'s run folder) adds
the pose check; COLMAP's registration counts below were measured that way
(pycolmap 4.2, exhaustive matching, the full-size photos). The models here are of
compare-colmap's defaults: with our SfM calibrating the EXIF camera's lens, COLMAP
calibrates it too (RADIAL; the earlier PINHOLE models at 1000 px sit beside them as
``colmap_model_pinhole1000``)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

# of 29, 30 and 17 imported photos; lewis is a kite's (tilts 7-100°): the incremental start
COLMAP_REGISTERED = {"seneca": 24, "caliterra": 30, "lewis": 17}
# median rotation from COLMAP's cameras (deg), the 1°. Measured with both lenses
# calibrated (seneca, lewis; caliterra's is held, 1.8 ± 0.9 px at the corners):
# seneca 0.52°, caliterra 0.21°, lewis 0.19° (with the pinhole held on both sides lewis
# sat 0.93-1.27° from COLMAP over matching seeds 0-3)
MAX_ROTATION_DEG = {"seneca": 1.0, "caliterra": 1.0, "lewis": 1.0}
ROOT = Path(os.environ.get("LORNA_PHOTOSETS", "/work/photosets"))


def _photos(name: str) -> Path:
    p = ROOT / name / "images"
    if not p.is_dir():
        pytest.skip(f"public photo set {p} is absent (python tools/fetch_photosets.py {name})")
    return p


@pytest.fixture(scope="module", params=sorted(COLMAP_REGISTERED))
def imported(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory):
    from lorna_geo.colmap.ours import run_ours
    from lorna_geo.colmap.photo_import import import_photos
    from lorna_geo.dataset.contract import read_dataset

    name = request.param
    src = _photos(name)
    out = tmp_path_factory.mktemp(name) / "ds"
    rep = import_photos(src, out)
    ds = read_dataset(out, check_images=False)
    return name, rep, ds, run_ours(ds)


def test_registers_as_many_as_colmap_less_one(imported) -> None:
    name, rep, ds, ours = imported
    assert all(m["attitude_source"] != "gimbal" for m in rep.metadata.values())
    assert ds.origin is not None
    assert len(ours.registered) >= COLMAP_REGISTERED[name] - 1
    assert set(ours.unregistered_reasons) == set(ours.unregistered)
    assert all(ours.unregistered_reasons.values())


def test_poses_within_a_metre_and_a_degree_of_colmap(imported) -> None:
    from lorna_geo.colmap.align import align_sim3
    from lorna_geo.colmap.metrics import pose_metrics
    from lorna_geo.colmap.model import read_colmap_model

    name, _, ds, ours = imported
    model = ROOT / name / "colmap_model"
    if not model.is_dir():
        pytest.skip(f"no COLMAP model of {name} at {model}")
    names = [f.image for f in ds.frames]
    col = read_colmap_model(model, "colmap", names, ds.camera)
    s = align_sim3(col.wTc, ours.wTc, 0.1, 0, 0.02)
    assert s is not None
    m = pose_metrics(ours.wTc, s.apply(col).wTc, names, (1.0, 5.0))
    assert m["rotation_angle_error_deg"]["median"] < MAX_ROTATION_DEG[name]
    assert m["translation_error_distance"]["median"] < 1.0
    assert np.isfinite(m["pose_auc_@5_deg"])
