"""Run folders: the report carries the versions its numbers depend on."""

from __future__ import annotations

import json

import numpy as np

from lorna_geo.core.run import package_versions, write_report


def test_report_records_the_library_versions(tmp_path):
    write_report(tmp_path, {"x": 1}, "# x\n")
    meta = json.loads((tmp_path / "report.json").read_text())["meta"]
    assert meta["packages"]["numpy"] == np.__version__
    assert set(meta["packages"]) == set(package_versions())
    assert (tmp_path / "report.md").read_text() == "# x\n"
