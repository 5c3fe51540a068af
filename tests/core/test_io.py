import os

import numpy as np
import pytest

from lorna_geo.core.io import atomic_path, atomic_save_npz, atomic_write_json, atomic_write_text


def test_atomic_write_replaces_only_on_success(tmp_path):
    p = tmp_path / "out" / "report.json"
    atomic_write_json(p, {"a": np.float32(1.5), "b": np.arange(3)})
    assert p.read_text().startswith("{")
    with pytest.raises(RuntimeError), atomic_path(p) as tmp:
        tmp.write_text("half-written")
        raise RuntimeError("interrupted")
    assert '"a": 1.5' in p.read_text()  # the old complete file survives
    assert sorted(os.listdir(p.parent)) == ["report.json"]  # no temp file left behind


def test_atomic_path_keeps_suffix(tmp_path):
    with atomic_path(tmp_path / "cloud.ply") as tmp:
        assert tmp.suffix == ".ply" and tmp.parent == tmp_path
        tmp.write_text("x")
    atomic_save_npz(tmp_path / "a.npz", x=np.ones(3))
    assert np.load(tmp_path / "a.npz")["x"].sum() == 3
    atomic_write_text(tmp_path / "t.txt", "é")
    assert (tmp_path / "t.txt").read_text() == "é"
