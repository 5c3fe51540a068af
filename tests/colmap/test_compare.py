"""compare-colmap end to end on real images (fountain-P11 subset at 512 px): pycolmap and
our priors + BA, both measured against the true poses; an unregistrable image is reported,
not fatal."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from lorna_geo.cli.main import main
from lorna_geo.colmap.compare import Comparison, compare_colmap
from lorna_geo.colmap.config import CompareConfig
from lorna_geo.colmap.model import read_colmap_model
from tests.colmap.conftest import NOISE


@pytest.fixture(scope="module")
def comparison(fountain_with_noise: Path, tmp_path_factory: pytest.TempPathFactory) -> Comparison:
    out = tmp_path_factory.mktemp("cmp") / "run"
    return compare_colmap(fountain_with_noise, out, CompareConfig())


def test_report_keys_and_accuracy(comparison: Comparison) -> None:
    rep = comparison.report
    for k in ("ours", "colmap"):
        r = rep[k]
        assert r["seconds"] > 0
        assert set(r["pose_auc"]) == {"1", "2.5", "5", "10", "20"}
        assert r["registered_images"] >= 4
        assert NOISE in r["unregistered_images"]
    o, c = rep["ours"], rep["colmap"]
    # Priors were 0.5 m / 2° off; the BA brings them to the image-geometry level. Five
    # cameras on a short arc leave the Sim(3) roll about the arc weakly determined, which
    # dominates the rotation error of both (the full 11-image set: tools/bench_colmap.py).
    assert rep["priors_vs_ground_truth"]["rotation_error_deg"] > 1.0
    assert o["rotation_error_deg"] < 0.6
    assert o["position_error_pct_of_depth"] < 1.0
    assert c["rotation_error_deg"] < 0.6
    assert o["rotation_error_deg"] < 1.5 * c["rotation_error_deg"] + 0.15
    # the noise image fails 5 of the 15 pairs: AUC ≤ 10/15
    assert 0.6 < o["pose_auc"]["5"] <= 10 / 15 + 1e-9
    assert any(NOISE in n for n in rep["notes"])
    assert rep["ours_vs_colmap"]["translation_error_distance"]["median"] < 0.05
    # GTSfM's fit takes the roll the short arc leaves loose from the orientations
    pf, cf = rep["ours_vs_colmap_pose_fit"], rep["ours_vs_colmap"]
    assert pf["translation_error_distance"]["median"] < 0.05
    assert (pf["rotation_angle_error_deg"]["median"]
            <= cf["rotation_angle_error_deg"]["median"] + 0.05)


def test_models_open_in_colmap(comparison: Comparison) -> None:
    out = _out(comparison)
    for sub, run in (("ours_model", comparison.ours), ("colmap_model", comparison.colmap),
                     ("colmap_model_aligned", comparison.colmap_in_ours)):
        rec = pycolmap.Reconstruction(str(out / sub))
        assert rec.num_reg_images() == len(run.registered)
        back = read_colmap_model(out / sub, "x", run.images, run.camera)
        for n in run.registered:
            np.testing.assert_allclose(back.wTc[n], run.wTc[n], atol=1e-9)
        e0, e1 = run.reprojection_errors_px(), back.reprojection_errors_px()
        assert np.nanmedian(e1) == pytest.approx(np.nanmedian(e0), rel=0.05, abs=1e-3)
    rep = json.loads((out / "report.json").read_text())
    md = (out / "report.md").read_text()
    for f in rep["plots"].values():
        assert (out / f).is_file() and f in md
    assert "rotation_angle_error_deg" in md and "pose_auc_@1_deg" in md


def test_cli_ours_only(fountain_with_noise: Path, tmp_path: Path) -> None:
    assert main(["compare-colmap", str(fountain_with_noise), "--out", str(tmp_path / "r"),
                 "--no-colmap"]) == 0
    rep = json.loads((tmp_path / "r" / "report.json").read_text())
    assert "colmap" not in rep and rep["ours"]["registered_images"] >= 4
    assert (tmp_path / "r" / "refined_dataset" / "frames.csv").is_file()


def _out(comp: Comparison) -> Path:
    return Path(comp.report["out_dir"])
